"""One error form and one exit-code table for every verb (issue 20, items 8 and 9).

The form is ``drivecast VERB: message``, one line on stderr; exit 2 for a user's mistake
(argparse's refusals too), 1 for a failure of the run, 130 for an interrupt.
"""

import re

import pytest

from drivecast.cli import main
from drivecast.errors import RunFailed


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(
    "verb, argv",
    [
        ("sql", ["sql", "SELECT 1", "--store", "{missing}"]),
        ("inspect", ["inspect", "{missing}/nothing-*.tar"]),
        ("visualize", ["visualize", "--segment", "s", "--store", "{missing}", "--out", "x.mp4"]),
        ("dataset", ["dataset", "build", "--store", "{missing}"]),
        ("dataset", ["dataset", "list", "--store", "{missing}"]),
        ("runs", ["runs", "list", "--store", "{missing}"]),
        ("runs", ["runs", "show", "last", "--store", "{missing}"]),
        ("models", ["models", "list", "--models", "{missing}"]),
        ("models", ["models", "show", "idm", "--models", "{missing}"]),
        ("train", ["train", "--store", "{missing}"]),
        ("etl", ["etl", "--input", "{missing}/*.tar", "--store", "{missing}"]),
        ("simulate", ["simulate", "--model", "idm", "--store", "{missing}"]),
        ("simulate", ["simulate", "--model", "idm", "--store", ".", "--models", "{missing}"]),
        ("finetune", ["finetune", "--model", "lstm_12", "--store", "{missing}"]),
        ("finetune", ["finetune", "--model", "lstm_12", "--store", ".", "--models", "{missing}"]),
    ],
)
def test_a_users_mistake_is_one_line_in_the_one_form_and_exit_2(verb, argv, tmp_path, capsys):
    """sql, inspect, visualize and dataset build printed ``error: ...``; runs list and models
    list on a path that does not exist exited 0."""
    missing = str(tmp_path / "no-such")
    code, out, err = run([a.format(missing=missing) for a in argv], capsys)
    assert code == 2 and out == "", err
    assert err.count("\n") == 1 and err.startswith(f"drivecast {verb}: "), err
    assert missing in err


@pytest.mark.parametrize(
    "verb, argv",
    [
        ("dataset", ["dataset", "build", "--past", "0"]),  # exited 1
        ("dataset", ["dataset", "build", "--future", "-3"]),
        ("train", ["train", "--epochs", "0"]),
        ("sql", ["sql", "--max-rows", "-1"]),
        ("inspect", ["inspect", "x.tar", "--limit", "0"]),
        ("synth", ["synth", "--out", "x", "--tars", "0"]),
        ("runs", ["runs", "list", "--last", "0"]),  # item 9: showed every run
        ("runs", ["runs", "list", "--last", "-1"]),  # item 9: showed all but the oldest
        ("runs", ["runs", "list", "--last", "x"]),
        ("finetune", ["finetune", "--model", "lstm_12", "--epochs", "0"]),
    ],
)
def test_a_bad_number_is_one_line_of_one_wording_and_exit_2(verb, argv, capsys):
    """argparse's refusal was a usage block and ``drivecast VERB: error: ...``; the three
    integer helpers said ``must be 0 or more``, ``must be at least 1`` and ``must be a
    positive integer``."""
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"drivecast {verb}: argument "), err
    assert "must be a whole number, " in err and f"(see drivecast {verb}" in err


@pytest.mark.parametrize(
    "argv, wording",
    [
        (["finetune", "--model", "m", "--lr", "0"], "a number above 0"),
        (["finetune", "--model", "m", "--horizon-s", "x"], "a number above 0"),
        (["finetune", "--model", "m", "--perturb-gap-m", "-1"], "a number 0 or more"),
        (["finetune", "--model", "m", "--speed-weight", "nan"], "a number 0 or more"),
    ],
)
def test_a_bad_real_number_is_one_line_and_exit_2(argv, wording, capsys):
    code, out, err = run(argv, capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("drivecast finetune: argument "), err
    assert f"must be {wording}, not " in err


def test_no_verb_is_one_line(capsys):
    code, _, err = run([], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("drivecast: "), err


def test_the_exit_codes_of_a_failure_and_an_interrupt(monkeypatch, tmp_path, capsys):
    from feature_store import sql_cli

    def failed(args):
        raise RunFailed("the disk is full")

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(sql_cli, "run", failed)
    assert run(["sql", "SELECT 1"], capsys)[::2] == (1, "drivecast sql: the disk is full\n")
    monkeypatch.setattr(sql_cli, "run", interrupted)
    assert run(["sql", "SELECT 1"], capsys)[::2] == (130, "drivecast sql: interrupted\n")


def test_runs_list_last_n_shows_the_last_n(tmp_path, capsys):
    """Item 9: ``--last N`` for N >= 1 is the last N runs (0 and negatives are refused)."""
    from retraining.runs import Run, write_run

    store = tmp_path / "store"
    store.mkdir()
    for k in range(3):
        write_run(str(store), Run(f"r{k}", "manual", f"2026-01-0{k + 1}T00:00:00Z", "{}", "c"))
    code, out, _ = run(["runs", "list", "--store", str(store), "--last", "2"], capsys)
    assert code == 0 and [line.split()[0] for line in out.splitlines()] == ["RUN", "r1", "r2"]


def test_retrain_on_inputs_that_match_nothing_is_a_users_mistake_with_no_run(tmp_path, capsys):
    """Item 11: it was exit 1 and a ``failed`` row in ``runs`` (``etl: FileNotFoundError``)."""
    from retraining.runs import read_runs

    store = tmp_path / "store"
    argv = ["retrain", "--input", str(tmp_path / "nosuch" / "*.tar"), "--store", str(store),
            "--models", str(tmp_path / "models")]  # fmt: skip
    code, out, err = run(argv, capsys)
    assert code == 2 and out == "", err
    assert err.count("\n") == 1 and err.startswith("drivecast retrain: --input "), err
    assert "no files match" in err
    assert not store.exists() or read_runs(str(store)) == []


REGISTRY_VERBS = [
    ["train", "--model", "persist"],
    ["evaluate"],
    ["report"],
    ["models", "list"],
    ["models", "promote", "persist"],
    ["models", "show", "persist"],
    ["serve"],
    ["visualize", "--segment", "s", "--out", "x.mp4"],
    ["retrain", "--input", "x/*.tar"],
    ["simulate", "--model", "persist"],
    ["sumo", "--model", "persist"],
    ["finetune", "--model", "lstm_12"],
]


# Why each URL cannot be a registry here: no credentials (none set: no S3 server is named), or
# where some are, no bucket or no access; no bucket on the GCS emulator; a filesystem whose
# package (adlfs) is not installed; a scheme fsspec does not know.
UNREACHABLE = {
    "s3://nobucket/reg": r"(no credentials for|no bucket|no access to) s3://nobucket",
    "gs://nobucket/reg": "no bucket gs://nobucket",
    "az://b/reg": "az:// needs",
    "foo://b/reg": "foo:// is no filesystem fsspec knows",
}


@pytest.fixture(scope="module")
def gs(tmp_path_factory):
    from object_storage import bucket_server

    yield from bucket_server("gs", str(tmp_path_factory.mktemp("gs") / "server.log"))


# gs:// asks a GCS emulator (its own process): make test-fast skips it.
URLS = [pytest.param(u, marks=pytest.mark.slow) if u.startswith("gs:") else u for u in UNREACHABLE]


@pytest.mark.parametrize("argv", REGISTRY_VERBS, ids=lambda a: " ".join(a[:2]))
@pytest.mark.parametrize("url", URLS)
def test_a_registry_that_cannot_be_reached_is_one_line_not_a_local_folder(
    argv, url, tmp_path, capsys, monkeypatch, request
):
    """``train --models s3://nobucket/reg`` exited 0 with a local folder ./s3:/nobucket/reg. A
    registry may live on object storage now, but one that cannot be reached as named (a missing
    bucket, a missing filesystem package, an unknown scheme) is one line and exit 2 for every
    verb, before anything is written, and a URL is never taken for a local folder."""
    if url.startswith("gs:"):
        request.getfixturevalue("gs")
    monkeypatch.chdir(tmp_path)
    code, out, err = run([*argv, "--store", str(tmp_path / "store"), "--models", url], capsys)
    assert code == 2 and err.count("\n") == 1 and re.search(UNREACHABLE[url], err), err
    assert "--models" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_registry_that_cannot_be_reached_in_a_config_file_is_refused(tmp_path, capsys):
    config = tmp_path / "train.yaml"
    config.write_text("models_dir: s3://nobucket/reg\nmodel: persist\n")
    code, _, err = run(["train", "--config", str(config)], capsys)
    assert code == 2 and re.search(UNREACHABLE["s3://nobucket/reg"], err), err
    assert "the model registry s3://nobucket/reg" in err
    assert err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.yaml"]


LOCAL_OUTPUT_VERBS = [
    ["report", "--out", "{url}"],
    ["visualize", "--segment", "s", "--out", "{url}/x.mp4"],
    ["visualize", "--segment", "s", "--png", "{url}/x.png"],
    ["simulate", "--model", "persist", "--out", "{url}"],
    ["sumo", "--model", "persist", "--out", "{url}"],
    ["synth", "--out", "{url}"],
]


@pytest.mark.parametrize("argv", LOCAL_OUTPUT_VERBS, ids=lambda a: " ".join(a[:1] + a[-2:-1]))
def test_a_url_for_local_output_is_refused_not_made_a_local_folder(argv, tmp_path, capsys,
                                                                    monkeypatch):  # fmt: skip
    """``report --out s3://b/rep`` wrote its figures into a local folder ./s3:/b/rep, and
    ``synth --out s3://b/w`` made ./s3:/b/w before failing: what writes local files refuses a
    URL (one line, exit 2) and never takes it for a folder."""
    monkeypatch.chdir(tmp_path)
    url = "s3://bucket/out"
    code, out, err = run([a.format(url=url) for a in argv], capsys)
    assert code == 2 and err.count("\n") == 1 and "names object storage" in err, err
    assert list(tmp_path.iterdir()) == []
