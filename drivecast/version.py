"""The code version that store files and caches are keyed by.

A release number alone would let a fix to a feature function serve stale rows, so the version of
the code that decides a table's contents is the release plus a hash of those modules' source.
"""

from __future__ import annotations

import hashlib
from functools import cache
from importlib.util import find_spec

from drivecast import __version__

# The modules whose source decides the frames, objects, images, calibrations and camera_boxes
# tables (the embedding stage writes the images of the cameras it embeds).
FEATURE_MODULES = (
    "feature_store.camera",
    "feature_store.features",
    "feature_store.front_car",
    "feature_store.geometry",
    "feature_store.kinematics",
    "feature_store.schema",
    "pipelines.embed_stage",
    "pipelines.embedding.decode",
    "pipelines.ledger",
    "pipelines.previews",
    "pipelines.segment_columns",
    "pipelines.segment_stage",
    "pipelines.waymo.calibration",
    "pipelines.waymo.reader",
    "pipelines.waymo.records",
    "pipelines.waymo.tfrecord",
)


@cache
def source_hash(modules: tuple[str, ...] = FEATURE_MODULES) -> str:
    """sha256 (12 hex) of the modules' source files, read without importing them."""
    h = hashlib.sha256()
    for name in modules:
        spec = find_spec(name)
        if spec is None or spec.origin is None:
            raise ModuleNotFoundError(name)
        with open(spec.origin, "rb") as f:
            h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()[:12]


def feature_code_version() -> str:
    """``drivecast-<release>+<source hash>`` of the feature code."""
    return f"drivecast-{__version__}+{source_hash()}"
