"""One flag for the registry, one reading of ``NAME[:VERSION]`` (issue 19): the registry's
parser and the registry itself decide what ``--model`` names, on every verb, from another
working directory and through a symbolic link as in the folder where the models were trained.

The place: ``W/`` holds the tars, the store and the registry, trained in ``W`` as
``--store store --models models``; ``link`` is a symbolic link to ``W``; the verbs run in
``elsewhere/``. Each name a user may give the same folders: absolute, through the link, and
relative to ``elsewhere``.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pytest

from drivecast.cli import build_parser, main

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


REGISTRY_VERBS = {"train": [], "evaluate": [], "report": [], "models": ["list"],
                  "serve": [], "visualize": [], "retrain": [], "schedule": []}  # fmt: skip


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
        more = ["--segment", "s"] if verb == "visualize" else []
        assert _registry_flag(parser, [verb, *sub]).option_strings == ["--models", "--models-dir"]
        assert parser.parse_args([verb, *sub, "--models", "M", *more]).models_dir == "M", verb
        assert parser.parse_args([verb, *sub, "--models-dir", "N", *more]).models_dir == "N"
    parser = build_parser("models")
    assert _registry_flag(parser, ["models", "promote"]).option_strings[0] == "--models"
    assert parser.parse_args(["models", "promote", "x", "--models", "M"]).models_dir == "M"
