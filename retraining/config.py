"""The typed configuration of a retraining cycle (``drivecast retrain``, ``drivecast schedule``).

A YAML file (``--config``) plus flags, loaded with ``drivecast.config.load_config`` like every
job's config: unknown keys are errors, at every level::

    input: ["data/incoming/*/*.tar"]
    store: data/store
    models_dir: data/models
    challengers: [lstm_12, lightgbm]     # default: the champion's model and lightgbm; the
                                         # word champion names the champion's model
    etl: {cameras: none}                 # drivecast etl's settings; default: the store's own
    training: {quick: true, threads: 1}  # drivecast train's settings (training/config.py)
    gate: {slice_bound_mps2: 0.05}
    schedule: {cron: "0 3 * * *", on_new_data: true, poll_s: 300}

``etl`` takes the keys of ``pipelines.config.ETLConfig`` (not ``input``/``store``: those are the
cycle's own). Left out, a key takes the value the store's ledger records for its last ETL, so
a cycle processes new segments exactly as the old ones were (an ETL setting that changed would
make the ETL redo, or re-embed, every old segment); a fresh store takes ETLConfig's defaults.
``training`` takes the keys of ``training.config.TrainingConfig`` except those the cycle decides
(``store``, ``models_dir``, ``datasets_dir``, ``recipe``, ``models``, ``report_dir``).
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError, field_validator

from drivecast.config import StrictConfig
from training.registry import RegistryRoot

SLICES = ("time_of_day", "weather", "location", "front_car")
TRIGGERS = ("manual", "schedule", "new_data")
DEFAULT_CHALLENGERS = ("lstm_12", "lightgbm")  # when there is no champion yet
_ETL_OWN = frozenset({"input", "store"})
_TRAINING_OWN = frozenset(
    {"store", "models_dir", "datasets_dir", "recipe", "model", "models", "report_dir"}
)


class GateConfig(StrictConfig):
    """When a challenger replaces the champion (retraining/gate.py)."""

    slice_bound_mps2: float = Field(
        0.05,
        allow_inf_nan=False,
        description="how much higher (m/s^2) a slice's benchmark MAE may be than the "
        "champion's; negative: every judged slice must improve by at least that much",
    )
    slices: list[Literal["time_of_day", "weather", "location", "front_car"]] = Field(
        default_factory=lambda: list(SLICES), description="the slices judged"
    )
    min_slice_windows: int = Field(
        20, ge=1, description="a slice with fewer benchmark windows is reported, not judged"
    )


class ScheduleConfig(StrictConfig):
    """When ``drivecast schedule`` runs a cycle (retraining/schedule.py)."""

    cron: str | None = Field("0 3 * * *", description="crontab fields; None: no timed runs")
    timezone: str = Field("UTC", description="the cron's time zone")
    on_new_data: bool = Field(False, description="also run when new segment files appear")
    poll_s: float = Field(300.0, gt=0, description="seconds between checks for new data")
    misfire_grace_s: float = Field(
        6 * 3600.0,
        gt=0,
        description="a timed run missed while the scheduler was down still runs (once, however "
        "many were missed) when it is back within this many seconds; later, it is skipped",
    )

    @field_validator("cron")
    @classmethod
    def _valid_cron(cls, v: str | None) -> str | None:
        if v is not None:
            from apscheduler.triggers.cron import CronTrigger

            try:
                CronTrigger.from_crontab(v)
            except ValueError as exc:
                raise ValueError(f"not a crontab expression ({exc})") from None
        return v


class CycleConfig(StrictConfig):
    """Everything one retraining cycle reads (module docstring)."""

    input: list[str] = Field(default_factory=list, description="tars, tfrecords, dirs or globs")
    store: str = "data/store"
    models_dir: RegistryRoot = "data/models"
    datasets_dir: str | None = Field(None, description="default <store>/datasets")
    recipe: str | None = Field(None, description="default: the champion's, else corrected")
    challengers: list[str] | None = Field(
        None, description="models to train; default: the champion's model and lightgbm"
    )
    force: bool = Field(False, description="train and judge even when nothing is new")
    rebase_benchmark: bool = Field(
        False, description="the benchmark becomes every test segment of the new dataset"
    )
    etl: dict[str, Any] = Field(default_factory=dict, description="drivecast etl's settings")
    training: dict[str, Any] = Field(default_factory=dict, description="drivecast train's settings")
    gate: GateConfig = Field(default_factory=GateConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)

    @field_validator("recipe")
    @classmethod
    def _known_recipe(cls, v: str | None) -> str | None:
        from training.config import known_recipe

        return v if v is None else known_recipe(v)

    @field_validator("challengers")
    @classmethod
    def _known_challengers(cls, v: list[str] | None) -> list[str] | None:
        from training.registry import CHAMPION, trained_ref
        from training.specs import CNN_ENCODER, MODELS

        if v is None:
            return v
        if not v:
            raise ValueError("name at least one challenger")
        v = [trained_ref(n).name for n in v]  # champion: the champion's model, each cycle
        bad = [n for n in v if n != CHAMPION and (n not in MODELS or n == CNN_ENCODER)]
        if bad:
            raise ValueError(f"unknown model {bad[0]!r}; one of {CHAMPION}, {', '.join(MODELS)}")
        return list(dict.fromkeys(v))

    @field_validator("etl")
    @classmethod
    def _etl_keys(cls, v: dict[str, Any]) -> dict[str, Any]:
        from pipelines.config import ETLConfig

        return _section(
            ETLConfig, v, _ETL_OWN, "is the cycle's own setting: give it at the top level"
        )

    @field_validator("training")
    @classmethod
    def _training_keys(cls, v: dict[str, Any]) -> dict[str, Any]:
        from training.config import TrainingConfig

        return _section(
            TrainingConfig, v, _TRAINING_OWN, "is decided by the cycle, not a training setting here"
        )

    def etl_config(self, store_settings: dict[str, Any]):
        """The ETLConfig of this cycle: ETLConfig's defaults, then ``store_settings`` (the
        store's last ETL), then the ``etl`` keys given."""
        from pipelines.config import ETLConfig

        known = set(ETLConfig.model_fields) - _ETL_OWN
        base = {k: v for k, v in store_settings.items() if k in known}
        return ETLConfig.model_validate(
            base | self.etl | {"input": self.input, "store": self.store}
        )

    def training_config(self, recipe: str):
        """The TrainingConfig the cycle's challengers are trained with, on ``recipe``."""
        from training.config import TrainingConfig

        own = {"store": self.store, "models_dir": self.models_dir, "recipe": recipe,
               "datasets_dir": self.datasets_dir}  # fmt: skip
        return TrainingConfig.model_validate(self.training | own)

    def to_json(self) -> str:
        """The resolved config as JSON (recorded in every run's row)."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True)


def _section(
    model: type[BaseModel], data: dict[str, Any], own: frozenset[str], own_reason: str
) -> dict[str, Any]:
    """``data`` (a section of the cycle's config: the keys of a partial ``model``), checked:
    ValueError naming the first key the cycle sets itself (``own``, with ``own_reason``), else
    the first unknown key, else the first bad value."""
    taken = sorted(own & set(data))
    if taken:
        raise ValueError(f"{taken[0]} {own_reason}")
    fields = model.model_fields
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown key {unknown[0]!r}; known: {', '.join(sorted(fields))}")
    try:
        model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        raise ValueError(f"{where}: {err['msg']}") from None
    return data
