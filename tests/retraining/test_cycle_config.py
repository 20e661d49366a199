"""The retraining cycle's typed config: its ``etl`` and ``training`` sections."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from retraining.config import CycleConfig


@pytest.mark.parametrize(
    ("section", "value", "message"),
    [
        ("etl", {"store": "x"}, "store is the cycle's own setting: give it at the top level"),
        ("etl", {"camera": "FRONT"}, "unknown key 'camera'"),
        ("etl", {"cameras": "REAR"}, "cameras: "),
        ("training", {"recipe": "paper"}, "recipe is decided by the cycle"),
        ("training", {"epoch": 3}, "unknown key 'epoch'"),
        ("training", {"epochs": 0}, "epochs: Input should be greater than or equal to 1"),
    ],
)
def test_a_bad_section_key_is_named(section, value, message):
    with pytest.raises(ValidationError, match=message):
        CycleConfig.model_validate({section: value})


def test_good_sections_are_kept_as_given():
    cfg = CycleConfig.model_validate({"etl": {"cameras": "none"}, "training": {"quick": True}})
    assert cfg.etl == {"cameras": "none"} and cfg.training == {"quick": True}
    assert cfg.training_config("corrected").quick


def test_an_unknown_recipe_is_refused_alike_by_the_cycle_and_by_train():
    from training.config import TrainingConfig

    for config, key in ((CycleConfig, {}), (TrainingConfig, {"store": "s"})):
        with pytest.raises(ValidationError, match="unknown recipe 'nope'; one of corrected, paper"):
            config.model_validate({"recipe": "nope", **key})
    assert CycleConfig.model_validate({}).recipe is None  # left out: the cycle decides


def test_the_challengers_are_read_by_the_registrys_parser():
    """``champion`` names the champion's model, found again by each cycle; a version is
    refused (a cycle trains new versions); the parser's other refusals hold here too."""
    from retraining.cycle import CycleError, challenger_names
    from training.registry import Entry

    cfg = CycleConfig.model_validate({"challengers": ["champion", "lightgbm", " lstm_12 "]})
    assert cfg.challengers == ["champion", "lightgbm", "lstm_12"]
    champion = Entry("lstm_12", "v0003", "/nowhere")
    assert challenger_names(cfg, champion) == ["lstm_12", "lightgbm"]
    with pytest.raises(CycleError, match="the challengers name the champion, but .* has none"):
        challenger_names(cfg, None)
    refused = {
        "lstm_12:3": "training makes a new version",
        "lstm_12:": "no version after ':'",
        "champion:v1": "takes no version",
        "lstm_13": "unknown model 'lstm_13'; one of champion, persist",
    }
    for bad, message in refused.items():
        with pytest.raises(ValidationError, match=message):
            CycleConfig.model_validate({"challengers": [bad]})
