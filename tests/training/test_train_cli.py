"""The training verbs end to end through their argument parsers."""

import pytest

from drivecast.cli import main

from .conftest import tiny_store  # noqa: F401 (fixture)

pytestmark = pytest.mark.slow


def run(argv: list[str]) -> int:
    """The verb through the dispatcher, as a user runs it (it prints a verb's error and turns
    it into the exit status)."""
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own refusals
        return exc.code


def test_train_evaluate_report_and_list(tiny_store, tmp_path, capsys):  # noqa: F811
    models = str(tmp_path / "models")
    assert run(["train", "--store", tiny_store, "--model", "lstm_12", "--quick",
                "--models-dir", models, "--threads", "1"]) == 0  # fmt: skip
    assert run(["models", "list", "--models-dir", models]) == 0
    assert any(line.split()[:2] == ["lstm_12", "v0001"]
               for line in capsys.readouterr().out.splitlines())  # fmt: skip
    assert run(["evaluate", "--store", tiny_store, "--models-dir", models]) == 0
    assert "lstm_12:v0001 on corrected-" in capsys.readouterr().out
    out = tmp_path / "reports"
    assert run(["report", "--models-dir", models, "--out", str(out)]) == 0
    assert (out / "report.md").exists() and (out / "mae.csv").exists()


def test_paper_recipe_with_gru(tiny_store, tmp_path):  # noqa: F811
    models = str(tmp_path / "models")
    assert run(["train", "--store", tiny_store, "--recipe", "paper", "--model", "lstm_12",
                "--cell", "gru", "--quick", "--models-dir", models]) == 0  # fmt: skip
    from training.registry import Registry

    entry = Registry(models).latest("lstm_12")
    meta = entry.meta()
    assert meta["recipe"] == "paper" and len(meta["feature_names"]) == 15
    assert meta["options"]["cell"] == "gru"
    # A validation part carved from the training tars' segments: real validation losses.
    assert meta["val_segments"] and meta["history"]["validation"]
    assert all(isinstance(v, float) for v in meta["history"]["val_loss"])
    assert meta["target_names"] == ["ax", "ay", "az"] and "mae_z" in entry.metrics()
    from training.report import write_report

    text = open(write_report(Registry(models), str(tmp_path / "r"))).read()
    assert "MAE z [95 % CI]" in text and "z (az)" in text


def test_promote_refuses_what_serve_refuses(tiny_store, tmp_path, capsys):  # noqa: F811
    """``models promote`` checked nothing: a paper-recipe model that serve refuses, and a
    --quick smoke model, both became the champion without a word."""
    from training.registry import Registry

    models = str(tmp_path / "models")
    assert run(["train", "--store", tiny_store, "--model", "lstm_12", "--quick",
                "--models", models, "--threads", "1"]) == 0  # fmt: skip
    assert run(["train", "--store", tiny_store, "--recipe", "paper", "--model", "persist",
                "--models", models, "--threads", "1"]) == 0  # fmt: skip
    capsys.readouterr()
    reg = Registry(models)
    assert run(["models", "promote", "persist", "--models", models]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot be served online: its recipe 'paper'" in err
    assert run(["models", "promote", "lstm_12", "--models", models]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--quick smoke model" in err and "--force" in err
    assert reg.alias() is None
    assert run(["models", "promote", "lstm_12", "--force", "--models", models]) == 0
    assert "champion -> lstm_12:v0001" in capsys.readouterr().out
    assert run(["models", "list", "--models", models]) == 0
    row = next(r for r in capsys.readouterr().out.splitlines() if r.startswith("lstm_12"))
    assert " yes " in row and row.endswith("champion")


def _front_only(store: str, dest) -> str:
    """A copy of ``store`` as an ETL with ``--cameras FRONT --no-previews`` leaves it: images
    (and vectors) of FRONT only."""
    import shutil

    front = "camera=FRONT"

    def ignore(folder, names):
        return [n for n in names if n == "datasets" or n.startswith("camera=") and n != front]

    shutil.copytree(store, dest, ignore=ignore)
    return str(dest)


def test_all_trains_what_the_store_feeds(tiny_store, tmp_path, capsys, caplog, monkeypatch):  # noqa: F811
    """Issue 20: on a FRONT-only store ``train --model all`` stopped at lstm_all (exit 2, "no
    usable training window"): the models after it never ran and no report was written."""
    import training.config
    from training.registry import Registry
    from training.specs import MODELS

    store = _front_only(tiny_store, tmp_path / "store")
    models, reports = str(tmp_path / "models"), tmp_path / "reports"
    # "all" is the model table; a short one keeps the test fast, lstm_front after lstm_all.
    table = {n: MODELS[n] for n in ("persist", "lstm_all", "lstm_front")}
    monkeypatch.setattr(training.config, "MODELS", table)
    common = ["--store", store, "--models", models, "--quick", "--threads", "1",
              "--embedding-model", "resnet18", "--weights", "random"]  # fmt: skip
    assert run(["train", "--model", "all", *common, "--report-dir", str(reports)]) == 0
    assert Registry(models).names() == ["lstm_front", "persist"]
    assert (reports / "report.md").exists()
    skipped = [r.getMessage() for r in caplog.records if r.getMessage().startswith("skipped")]
    assert len(skipped) == 1 and skipped[0].startswith("skipped lstm_all: the store has no")
    assert "FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT" in skipped[0]
    capsys.readouterr()
    assert run(["train", "--model", "lstm_all,lstm_front,persist", *common]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("drivecast train: could not train lstm_all:")
    assert "SIDE_RIGHT" in err
    assert [e.version for e in Registry(models).versions("lstm_front")] == ["v0001", "v0002"]
