"""The config base every job's config derives from, and the loader of YAML files plus flags.

Unknown keys are errors (a typo must never be silently ignored), and a config is frozen once
made, so the resolved config written into an output's metadata is what made it. The job
configs live with their jobs: the ETL's in pipelines/config.py, the trainer's in
training/config.py, the retraining cycle's in retraining/config.py, the server's settings in
serving/settings.py. This module is a leaf: it imports nothing of the project.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict


class StrictConfig(BaseModel):
    """A config: unknown keys are errors, values frozen once made."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class ConfigError(ValueError):
    """A config file that is missing, unreadable, not YAML, or not a mapping (names the file)."""


def load_config(model: type[StrictConfig], path: str | Path | None, overrides: dict[str, Any]):
    """``model`` from the YAML file at ``path`` (if any), then ``overrides`` (None values skip).

    Raises ConfigError for a file that cannot be used, pydantic's ValidationError for values.
    """
    data: dict[str, Any] = {}
    if path:
        try:
            text = Path(path).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise ConfigError(f"--config {path}: cannot read it ({reason})") from exc
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            where = getattr(exc, "problem_mark", None)
            at = f" at line {where.line + 1}, column {where.column + 1}" if where else ""
            problem = getattr(exc, "problem", None) or exc
            raise ConfigError(f"--config {path}: not valid YAML{at}: {problem}") from exc
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(
                f"--config {path}: a config file must be a mapping of keys to values, "
                f"not a {type(loaded).__name__}"
            )
        data.update(loaded)
    data.update({k: v for k, v in overrides.items() if v is not None})
    return model.model_validate(data)
