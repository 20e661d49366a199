"""One flag for the registry (issue 19): every verb that reads or writes it takes ``--models``,
with ``--models-dir`` as its alias."""

from __future__ import annotations

import argparse

from drivecast.cli import build_parser

REGISTRY_VERBS = {"train": [], "evaluate": [], "report": [], "models": ["list"],
                  "serve": [], "retrain": [], "schedule": []}  # fmt: skip


def _registry_flag(parser: argparse.ArgumentParser, path: list[str]) -> argparse.Action:
    """The action of the registry's flag in the (sub)parser that ``path`` names."""
    for word in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return next(a for a in parser._actions if a.dest == "models_dir")


def test_every_verb_that_names_the_registry_takes_models():
    """``--models`` everywhere, ``--models-dir`` its alias: one flag, one destination. (train,
    evaluate, report and models took ``--models-dir`` only; ``--models`` reached it there
    only as an abbreviation argparse allows.)"""
    for verb, sub in REGISTRY_VERBS.items():
        parser = build_parser(verb)
        assert _registry_flag(parser, [verb, *sub]).option_strings == ["--models", "--models-dir"]
        assert parser.parse_args([verb, *sub, "--models", "M"]).models_dir == "M", verb
        assert parser.parse_args([verb, *sub, "--models-dir", "N"]).models_dir == "N", verb
    parser = build_parser("models")
    assert _registry_flag(parser, ["models", "promote"]).option_strings[0] == "--models"
    assert parser.parse_args(["models", "promote", "x", "--models", "M"]).models_dir == "M"
