"""Tiny synthetic worlds and configs for the retraining-cycle tests (retraining/cycle.py).

Each world's tar pair holds 3 training and 3 validation segments of 40 frames (FRONT camera,
64 px; the cycle's ETL embeds nothing and writes no previews), so a cycle trains on ~130
windows and judges on 3 benchmark segments. ``new_tar(root, seed)`` is "a new tar arriving".
"""

from __future__ import annotations

from pathlib import Path

import yaml

ETL = {"cameras": "none", "previews": False}
TRAINING = {"quick": True, "threads": 1}


def new_tar(root: Path, seed: int) -> Path:
    """Write world ``seed`` (a training and a validation tar) under ``root/in/w<seed>``."""
    from pipelines.synthetic.writer import write_world

    out = root / "in" / f"w{seed}"
    write_world(out, tars=1, segments_per_tar=3, frames=40, seed=seed, image_width=64,
                cameras="FRONT")  # fmt: skip
    return out


def inputs(root: Path) -> list[str]:
    return [str(root / "in" / "*" / "*.tar")]


def cycle_config(root: Path, **kw):
    """The CycleConfig of a tiny world under ``root`` (store and models beside it)."""
    from retraining.config import CycleConfig

    base = {"input": inputs(root), "store": str(root / "store"),
            "models_dir": str(root / "models"), "etl": ETL, "training": TRAINING}  # fmt: skip
    return CycleConfig.model_validate(base | kw)


def config_file(root: Path, **kw) -> Path:
    """The same settings as a ``--config`` YAML file."""
    path = root / "cycle.yaml"
    data = {"input": inputs(root), "store": str(root / "store"),
            "models_dir": str(root / "models"), "etl": ETL, "training": TRAINING} | kw  # fmt: skip
    path.write_text(yaml.safe_dump(data))
    return path
