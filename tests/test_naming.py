"""One name for a store, its datasets and its registry, one flag for the registry, one reading
of ``NAME[:VERSION]`` (issue 19): every verb that names a store and a registry answers the same
from another working directory, and through a symbolic link (either way round), as it does in
the folder where the models were trained with relative names.

The place: ``W/`` holds the tars, the store and the registry, trained in ``W`` as
``--store store --models models``; ``link`` is a symbolic link to ``W``; the verbs run in
``elsewhere/``. Each name a user may give the same folders: absolute, through the link, and
relative to ``elsewhere``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import httpx
import pytest
from serving_server import running

from drivecast.cli import build_parser, main
from training.registry import Registry

slow = pytest.mark.slow  # every test but the last runs the ETL and trains (the fixture)


class Place:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.real, self.link, self.elsewhere = root / "W", root / "link", root / "elsewhere"

    def names(self) -> dict[str, str]:
        """Every way to name ``W`` from ``elsewhere``."""
        return {"absolute": str(self.real), "link": str(self.link), "relative": "../W",
                "relative link": "../link"}  # fmt: skip


@pytest.fixture(scope="module")
def place(tmp_path_factory) -> Place:
    from pipelines.synthetic.writer import write_world

    p = Place(tmp_path_factory.mktemp("naming"))
    write_world(p.real / "world", tars=1, segments_per_tar=2, frames=40, seed=3, image_width=160)
    p.link.symlink_to(p.real, target_is_directory=True)
    p.elsewhere.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(p.real)
        etl = ["etl", "--input", "world/*.tar", "--store", "store", "--cameras", "none",
               "--preview-width", "160"]  # fmt: skip
        assert main(etl) == 0
        train = ["train", "--store", "store", "--models", "models", "--model", "persist",
                 "--quick", "--threads", "1"]  # fmt: skip
        assert main(train) == 0
        assert main(["models", "promote", "persist", "--models", "models"]) == 0
    return p


@pytest.fixture
def elsewhere(place, monkeypatch) -> Place:
    monkeypatch.chdir(place.elsewhere)
    return place


def _copy_registry(place: Place, name: str) -> str:
    """A copy of the registry for a test that adds versions (the others read ``models``)."""
    shutil.copytree(place.real / "models", place.real / name)
    return name


NAMES = ["absolute", "link", "relative", "relative link"]


@slow
@pytest.mark.parametrize("name", NAMES)
def test_report_finds_the_models_of_the_store_named_any_way(elsewhere, name, tmp_path, capsys):
    w = elsewhere.names()[name]
    out = tmp_path / "report"
    argv = ["report", "--store", f"{w}/store", "--models", f"{w}/models", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    assert (out / "report.md").exists() and "persist" in (out / "mae.csv").read_text()
    # The store through the link, the registry by its real path: the same store still.
    mixed = ["report", "--store", f"{elsewhere.link}/store", "--models-dir",
             f"{elsewhere.real}/models", "--out", str(out)]  # fmt: skip
    assert main(mixed) == 0, capsys.readouterr().err


@slow
@pytest.mark.parametrize("name", NAMES)
def test_evaluate_and_models_list_from_elsewhere(elsewhere, name, capsys):
    w = elsewhere.names()[name]
    argv = ["evaluate", "--store", f"{w}/store", "--models", f"{w}/models", "--model", "persist:1"]
    assert main(argv) == 0, capsys.readouterr().err
    assert "persist:v0001 on corrected-" in capsys.readouterr().out
    assert main(["models", "list", "--models", f"{w}/models"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("persist"))
    assert row.split()[:2] == ["persist", "v0001"] and row.split()[-1] == "champion"


def _test_segment(store: str) -> str:
    from feature_store.catalog import connect

    with connect(store) as con:
        return con.execute("SELECT min(segment) FROM predictions").fetchone()[0]


@slow
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("model", ["persist:1", "champion", "persist"])
def test_visualize_finds_the_model_in_the_registry(elsewhere, name, model, tmp_path, capsys):
    w = elsewhere.names()[name]
    seg = _test_segment(f"{w}/store")
    png = tmp_path / "sheet.png"
    argv = ["visualize", "--store", f"{w}/store", "--models", f"{w}/models", "--segment", seg,
            "--model", model, "--png", str(png)]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "note:" not in err and png.exists(), err


@slow
@pytest.mark.parametrize(
    "model, message",
    [("persist12", "no model 'persist12' in "), ("persist:v0009", "no version v0009 of 'persist'"),
     ("persist:", "--model must be NAME or NAME:VERSION or champion, got 'persist:'")],
)  # fmt: skip
def test_a_model_visualize_cannot_find_is_one_line_and_exit_2(elsewhere, model, message, tmp_path,
                                                              capsys):  # fmt: skip
    """It was a note ("no predictions of persist12 for this segment: true values only") and
    exit 0, a video of the true values written."""
    w = elsewhere.names()["link"]
    seg = _test_segment(f"{w}/store")
    argv = ["visualize", "--store", f"{w}/store", "--models", f"{w}/models", "--segment", seg,
            "--model", model, "--png", str(tmp_path / "s.png")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []


@slow
@pytest.mark.parametrize("name", NAMES)
def test_serve_loads_the_registry_named_any_way(elsewhere, name):
    from serving.settings import Settings

    w = elsewhere.names()[name]
    settings = Settings(store=f"{w}/store", models_dir=f"{w}/models",
                        models=("persist:1", "champion"))  # fmt: skip
    with running(settings) as url, httpx.Client(base_url=url, timeout=30) as h:
        for served in ("persist", "champion"):
            r = h.get(f"/v1/models/{served}")
            assert r.status_code == 200, r.text
            assert (r.json()["name"], r.json()["version"]) == ("persist", "v0001")


@slow
def test_train_through_the_link_then_report_by_the_real_folder(elsewhere, tmp_path, capsys):
    argv = ["train", "--store", "../link/store", "--models", "../link/models_zero", "--model",
            "zero", "--quick", "--threads", "1"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    out = tmp_path / "report"
    for store in (elsewhere.real / "store", elsewhere.link / "store"):
        argv = ["report", "--store", str(store), "--models", str(elsewhere.real / "models_zero"),
                "--out", str(out)]  # fmt: skip
        assert main(argv) == 0, capsys.readouterr().err
    meta = Registry(str(elsewhere.real / "models_zero")).resolve("zero").meta()
    assert meta["store"] == os.path.realpath(elsewhere.real / "store")
    assert meta["dataset_dir"] == f"datasets/{meta['dataset_id']}"  # relative to the store


@slow
def test_a_registry_written_by_older_code_is_still_read(elsewhere, tmp_path, capsys):
    """Older code recorded ``dataset_path`` relative to the training run's working directory
    (``store/datasets/ID`` here, trained in ``W``) and neither ``store`` nor ``dataset_dir``."""
    models = elsewhere.real / _copy_registry(elsewhere, "models_old")
    meta_path = models / "persist" / "v0001" / "meta.json"
    meta = json.loads(meta_path.read_text())
    for key in ("store", "dataset_dir"):
        meta.pop(key, None)
    meta["dataset_path"] = f"store/datasets/{meta['dataset_id']}"
    meta_path.write_text(json.dumps(meta))
    for w in elsewhere.names().values():
        out = tmp_path / "report"
        argv = ["report", "--store", f"{w}/store", "--models", str(models), "--out", str(out)]
        assert main(argv) == 0, capsys.readouterr().err
        argv = ["evaluate", "--store", f"{w}/store", "--models", str(models)]
        assert main(argv) == 0, capsys.readouterr().err


@slow
def test_retrain_from_elsewhere_through_the_link_names_the_champion(elsewhere, capsys):
    models = _copy_registry(elsewhere, "models_retrain")
    argv = ["retrain", "--input", "../link/world/*.tar", "--store", "../link/store",
            "--models", f"../link/{models}", "--challengers", "champion,zero", "--force",
            "--quick", "--threads", "1"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    from retraining.runs import read_runs

    run = read_runs(str(elsewhere.real / "store"))[-1]
    assert run.status == "ok"
    assert {ref.split(":")[0] for ref in run.challengers.split(",")} == {"persist", "zero"}
    assert not (elsewhere.elsewhere / "store").exists()


@slow
def test_a_cycle_reuses_and_commits_across_names_of_the_store(place, monkeypatch):
    """A cycle killed after writing its commit, started in ``W`` with relative names, then a
    cycle from ``elsewhere`` through the link: the second completes the first's commit into
    the store (not into a ``store`` folder of its own working directory) and reuses the
    challenger the first trained on the same dataset with the same settings."""
    from retraining import cycle
    from retraining.config import CycleConfig
    from retraining.runs import read_runs

    models = _copy_registry(place, "models_cycle")

    def config(w: str) -> CycleConfig:
        return CycleConfig.model_validate(
            {"input": [f"{w}/world/*.tar"], "store": f"{w}/store", "models_dir": f"{w}/{models}",
             "challengers": ["zero"], "force": True, "training": {"quick": True, "threads": 1}}
        )  # fmt: skip

    class Killed(Exception):
        pass

    def killed(*args, **kwargs):
        raise Killed("killed after writing its commit")

    apply_commit = cycle.apply_commit
    monkeypatch.chdir(place.real)
    monkeypatch.setattr(cycle, "apply_commit", killed)
    first = cycle.run_cycle(config("."))
    assert first.status == "failed" and "killed after writing" in first.error
    assert os.path.exists(place.real / models / "_retrain" / "commit.json")
    monkeypatch.setattr(cycle, "apply_commit", apply_commit)
    monkeypatch.chdir(place.elsewhere)
    second = cycle.run_cycle(config("../link"))
    assert second.status == "ok", second.error
    assert not (place.elsewhere / "store").exists()
    rows = {r.run_id: r for r in read_runs(str(place.real / "store"))}
    assert rows[first.run_id].status == "ok"  # its commit completed, into the store
    assert rows[first.run_id].decision == "rejected"  # zero loses to persist: champion stays
    assert second.challengers == first.challengers == "zero:v0001"  # reused, not retrained
    assert second.metrics["challengers"][0]["reused"] is True


REGISTRY_VERBS = {"train": [], "evaluate": [], "report": [], "models": ["list"],
                  "serve": [], "visualize": [], "retrain": [], "schedule": [],
                  "simulate": [], "sumo": [], "finetune": []}  # fmt: skip
# What a verb needs besides the flag under test to parse at all.
REQUIRED = {"visualize": ["--segment", "s"], "simulate": ["--model", "m"],
            "sumo": ["--model", "m"], "finetune": ["--model", "m"]}  # fmt: skip


def _registry_flag(parser: argparse.ArgumentParser, path: list[str]) -> argparse.Action:
    """The action of the registry's flag in the (sub)parser that ``path`` names."""
    for word in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return next(a for a in parser._actions if a.dest == "models_dir")


def test_every_verb_that_names_the_registry_takes_models():
    """``--models`` everywhere, ``--models-dir`` its alias: one flag, one destination. (train,
    evaluate, report and models took ``--models-dir`` only, ``--models`` reaching it there
    only as an abbreviation argparse allows; visualize took neither.)"""
    for verb, sub in REGISTRY_VERBS.items():
        parser = build_parser(verb)
        more = REQUIRED.get(verb, [])
        assert _registry_flag(parser, [verb, *sub]).option_strings == ["--models", "--models-dir"]
        assert parser.parse_args([verb, *sub, "--models", "M", *more]).models_dir == "M", verb
        assert parser.parse_args([verb, *sub, "--models-dir", "N", *more]).models_dir == "N"
    parser = build_parser("models")
    assert _registry_flag(parser, ["models", "promote"]).option_strings[0] == "--models"
    assert parser.parse_args(["models", "promote", "x", "--models", "M"]).models_dir == "M"


DATASETS_VERBS = {"dataset": [["build"], ["list"]], "train": [[]], "evaluate": [[]],
                  "retrain": [[]], "schedule": [[]], "simulate": [[]],
                  "finetune": [[]]}  # fmt: skip


def test_every_verb_that_names_the_datasets_folder_takes_datasets():
    """Issue 20: the datasets folder was ``--out`` on dataset build and list but
    ``--datasets-dir`` on train and evaluate (and retrain had no flag): ``--datasets``
    everywhere now, the old spellings kept as aliases, one destination."""
    for verb, paths in DATASETS_VERBS.items():
        parser = build_parser(verb)
        for sub in paths:
            p = parser
            for word in [verb, *sub]:
                action = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
                p = action.choices[word]
            flag = next(a for a in p._actions if a.dest == "datasets_dir")
            assert flag.option_strings[:2] == ["--datasets", "--datasets-dir"], (verb, sub)
            old = "--out" if verb == "dataset" else "--datasets-dir"
            for spelling in ("--datasets", old):
                args = parser.parse_args([verb, *sub, spelling, "D", *REQUIRED.get(verb, [])])
                assert args.datasets_dir == "D", (verb, sub, spelling)


def test_simulate_and_sumo_take_the_same_flags_for_the_same_things():
    """drivecast sumo drives a car as drivecast simulate does: the model, the store, the
    registry, the ego's front, the platoon and its leader's perturbations are one flag each,
    defined once (type, count, choices, default; only the help may name the verb's own)."""

    def actions(verb):
        parser = build_parser(verb)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return {a.dest: a for a in sub.choices[verb]._actions}

    simulate, sumo = actions("simulate"), actions("sumo")
    for dest in ("store", "models_dir", "ego_front_m", "platoon", "perturbation"):
        a, b = simulate[dest], sumo[dest]
        same = ("option_strings", "type", "nargs", "const", "default", "choices", "metavar")
        assert [getattr(a, k) for k in same] == [getattr(b, k) for k in same], dest
    assert sumo["model"].metavar == simulate["model"].metavar == "NAME[:VERSION]|champion"
