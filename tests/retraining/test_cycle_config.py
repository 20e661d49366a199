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
