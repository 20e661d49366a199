"""Config keys and flags match one to one (issue 20): every verb with a ``--config`` (train,
etl, retrain, schedule) has one flag per key of its typed config and one key per flag, derived
here from each other. A flag's destination is its key, and one of its spellings is the key
with ``-`` for ``_`` (``--no-KEY`` for a switch that turns a setting off), so a user who knows
``--train-seed`` knows ``train_seed:``. Older spellings stay as aliases (``--models-dir``,
``--datasets-dir``), and so does train's older key ``models`` (now ``model``, as ``--model``).
"""

from __future__ import annotations

import argparse

import pytest

from drivecast.cli import build_parser
from drivecast.config import load_config

NOT_SETTINGS = {"help", "config"}


def flags(verb: str) -> list[argparse.Action]:
    parser = build_parser(verb)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [a for a in sub.choices[verb]._actions if a.dest not in NOT_SETTINGS]


def unique(keys: list[str], actions: list[argparse.Action]) -> bool:
    """One flag per key, but for a pair ``--KEY`` / ``--no-KEY`` (schedule's cron)."""
    pairs = {a.dest for a in actions if a.dest.startswith("no_") and key_of(a) in
             {b.dest for b in actions}}  # fmt: skip
    rest = [key_of(a) for a in actions if a.dest not in pairs]
    return len(rest) == len(set(rest)) == len(set(keys))


def key_of(action: argparse.Action) -> str:
    """The config key a flag sets: its destination (``--no-cron``: ``cron``)."""
    return action.dest.removeprefix("no_")


def spells_its_key(action: argparse.Action) -> bool:
    key = key_of(action).replace("_", "-")
    if not action.option_strings:  # a positional (etl's Beam options after --)
        return action.dest == key_of(action)
    return bool({f"--{key}", f"--no-{key}"} & set(action.option_strings))


def _fields(verb: str) -> set[str]:
    if verb == "train":
        from training.config import TrainingConfig

        return set(TrainingConfig.model_fields)
    from pipelines.config import ETLConfig

    return set(ETLConfig.model_fields)


@pytest.mark.parametrize("verb", ["train", "etl"])
def test_each_flag_is_a_key_and_each_key_a_flag(verb):
    actions = flags(verb)
    assert [a.option_strings for a in actions if not spells_its_key(a)] == []
    keys = [key_of(a) for a in actions]
    assert unique(keys, actions)
    assert set(keys) == _fields(verb)


@pytest.mark.parametrize("verb", ["retrain", "schedule"])
def test_each_cycle_flag_is_a_key_of_the_cycle_or_of_its_section(verb):
    """The cycle's config has sections (training, etl, schedule: the settings of those jobs);
    a flag sets a top-level key, or else the one section's key of its name."""
    from pipelines.config import ETLConfig
    from retraining.config import CycleConfig, ScheduleConfig
    from training.config import TrainingConfig

    sections = {"training": TrainingConfig, "etl": ETLConfig, "schedule": ScheduleConfig}
    top = set(CycleConfig.model_fields) - {*sections, "gate"}
    actions = flags(verb)
    assert [a.option_strings for a in actions if not spells_its_key(a)] == []
    keys = [key_of(a) for a in actions]
    assert unique(keys, actions)
    assert top <= set(keys)  # every top-level setting has its flag
    for key in set(keys) - top:
        owners = [s for s, model in sections.items() if key in model.model_fields]
        assert len(owners) == 1, (key, owners)
    assert {k for k in keys if k in ScheduleConfig.model_fields and k not in top} == (
        set() if verb == "retrain" else {"cron", "on_new_data", "poll_s", "timezone"}
    )


def test_train_config_takes_the_flags_key_model(tmp_path):
    """``model: persist`` failed with "model: Extra inputs are not permitted": the key was
    ``models``, a list. ``model`` now, as ``--model`` (a list, or NAME,NAME as the flag);
    ``models`` still reads, for the config files written before."""
    from training.config import TrainingConfig

    cases = {
        "model: persist\n": ("persist",),
        "model: persist, lstm_12\n": ("persist", "lstm_12"),
        "model: [lstm_12]\n": ("lstm_12",),
        "models: [zero, persist]\n": ("zero", "persist"),
    }
    for i, (text, names) in enumerate(cases.items()):
        path = tmp_path / f"t{i}.yaml"
        path.write_text(text)
        assert load_config(TrainingConfig, str(path), {}).model_names == names, text


# ------------------------------------------------------------------ defaults in --help

NO_DEFAULT = {"--input"}  # required, or the inputs of a cycle: nothing to default to


def _configs(verb: str) -> list:
    from pipelines.config import ETLConfig
    from retraining.config import CycleConfig, ScheduleConfig
    from serving.settings import Settings
    from training.config import TrainingConfig

    return {
        "etl": [ETLConfig],
        "train": [TrainingConfig],
        "retrain": [CycleConfig, TrainingConfig, ETLConfig],
        "schedule": [CycleConfig, TrainingConfig, ETLConfig, ScheduleConfig],
        "serve": [Settings],
    }[verb]


def _config_default(verb: str, key: str):
    for model in _configs(verb):
        if key in model.model_fields:
            return model.model_fields[key].get_default(call_default_factory=True)
    return None


def _shown(value) -> list[str]:
    """How a help text may write a default value."""
    if isinstance(value, float):
        return [f"{value:g}", str(value)]
    return [str(value)]


@pytest.mark.parametrize("verb", ["etl", "train", "retrain", "schedule", "serve"])
def test_every_help_says_its_default_and_it_is_the_configs(verb):
    """etl --help showed no default for --cameras, --embedding-model, --weights, --batch-size,
    --tolerance or --preview-width, retrain --help not the challengers before the first
    champion. Every option that takes a value says its default, and where its typed config
    has a plain default, the help names that value."""
    missing, wrong = [], []
    for a in flags(verb):
        if a.nargs == 0 or not a.option_strings or a.option_strings[0] in NO_DEFAULT:
            continue  # a switch says what it turns on or off; a positional has no default
        text = " ".join((a.help or "").split())
        if "default" not in text:
            missing.append(a.option_strings[0])
            continue
        value = _config_default(verb, key_of(a))
        if isinstance(value, str | int | float) and not isinstance(value, bool):
            if not any(s in text for s in _shown(value)):
                wrong.append((a.option_strings[0], value, text))
    assert missing == [] and wrong == []


def test_retrain_help_names_the_challengers_before_the_first_champion():
    from retraining.config import DEFAULT_CHALLENGERS

    (challengers,) = [a for a in flags("retrain") if "--challengers" in a.option_strings]
    assert f"before the first champion {','.join(DEFAULT_CHALLENGERS)}" in challengers.help
