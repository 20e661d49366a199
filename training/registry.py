"""The model registry: ``<root>/<model>/<version>/`` folders, one per trained model.

Each version folder holds::

    checkpoint.pt     self-describing (training/checkpoint.py): arch, recipe, features,
                      normalisation statistics fitted on the training split, provenance
    meta.json         model, version, dataset id and path, recipe, features, targets,
                      embedding model id, code version, training config, timings, history
    metrics.json      test-split metrics (training/evaluate.py)
    predictions.npz   test predictions and truth (W, P, K), for the report's plots

Versions are ``v0001``, ``v0002``, ... per model, created atomically (``os.mkdir``), so two
trainers never write into one folder. ``root`` defaults to ``data/models`` under the working
directory.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivecast import __version__

DEFAULT_ROOT = os.path.join("data", "models")
CHECKPOINT, META, METRICS = "checkpoint.pt", "meta.json", "metrics.json"
PREDICTIONS = "predictions.npz"


def code_version() -> str:
    """``drivecast-<version>+<hash of the training package's sources>``."""
    h = hashlib.sha256()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        h.update(p.name.encode() + p.read_bytes())
    return f"drivecast-{__version__}+{h.hexdigest()[:12]}"


@dataclass(frozen=True)
class Entry:
    """One registered model version."""

    name: str
    version: str
    path: str

    @property
    def checkpoint(self) -> str:
        return os.path.join(self.path, CHECKPOINT)

    def meta(self) -> dict[str, Any]:
        return _read_json(os.path.join(self.path, META))

    def metrics(self) -> dict[str, Any]:
        return _read_json(os.path.join(self.path, METRICS))

    def predictions(self) -> tuple[np.ndarray, np.ndarray]:
        """``(pred, true)`` on the test split, (W, P, K) each."""
        with np.load(os.path.join(self.path, PREDICTIONS)) as z:
            return z["pred"], z["true"]

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        _write_json(os.path.join(self.path, METRICS), metrics)

    def write_predictions(self, pred: np.ndarray, true: np.ndarray) -> None:
        np.savez_compressed(os.path.join(self.path, PREDICTIONS), pred=pred, true=true)


def _read_json(path: str) -> dict[str, Any]:
    with open(path) as f:
        return json.load(f)


def _write_json(path: str, data: dict[str, Any]) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True, default=float)
        f.write("\n")
    os.replace(tmp, path)


class Registry:
    """Model versions under ``root`` (see the module docstring)."""

    def __init__(self, root: str = DEFAULT_ROOT) -> None:
        self.root = root

    def new(self, name: str, meta: dict[str, Any]) -> Entry:
        """Create the next version folder of ``name`` and write ``meta.json`` into it."""
        base = os.path.join(self.root, name)
        os.makedirs(base, exist_ok=True)
        n = len(self.versions(name)) + 1
        while True:
            version = f"v{n:04d}"
            try:
                os.mkdir(os.path.join(base, version))
                break
            except FileExistsError:
                n += 1
        entry = Entry(name, version, os.path.join(base, version))
        meta = {"model": name, "version": version, "code_version": code_version()} | meta
        _write_json(os.path.join(entry.path, META), meta)
        return entry

    def versions(self, name: str) -> list[Entry]:
        """Every version of ``name`` that has a checkpoint, oldest first."""
        base = os.path.join(self.root, name)
        if not os.path.isdir(base):
            return []
        return [
            Entry(name, v, os.path.join(base, v))
            for v in sorted(os.listdir(base))
            if v.startswith("v") and os.path.isfile(os.path.join(base, v, CHECKPOINT))
        ]

    def latest(self, name: str, dataset_id: str | None = None) -> Entry | None:
        """The newest version of ``name`` (trained on ``dataset_id`` when given)."""
        found = [
            e for e in self.versions(name)
            if dataset_id is None or e.meta().get("dataset_id") == dataset_id
        ]  # fmt: skip
        return found[-1] if found else None

    def names(self) -> list[str]:
        """Every model name with at least one version."""
        if not os.path.isdir(self.root):
            return []
        return sorted(n for n in os.listdir(self.root) if self.versions(n))
