"""The code version that store files, models and caches are keyed by.

A release number alone would let a fix to a feature function serve stale rows, so the version of
the code that decides an output is the release plus a hash of those modules' source:
``code_version(modules)`` for a tuple of module names (the ETL's feature code, the video
cache's drawing code), ``code_version(package)`` for every module of a package (the model
registry's: the training code).
"""

from __future__ import annotations

import hashlib
from functools import cache
from importlib.util import find_spec
from pathlib import Path

from drivecast import __version__

# The modules whose source decides the frames, objects, images, calibrations, camera_boxes and
# regions tables (the embedding stage writes the images of the cameras it embeds).
FEATURE_MODULES = (
    "feature_store.camera",
    "feature_store.features",
    "feature_store.front_car",
    "feature_store.geometry",
    "feature_store.kinematics",
    "feature_store.regions",
    "feature_store.schema",
    "pipelines.crops",
    "pipelines.embed_stage",
    "pipelines.embedding.decode",
    "pipelines.ledger",
    "pipelines.previews",
    "pipelines.segment_columns",
    "pipelines.segment_stage",
    "pipelines.waymo.calibration",
    "pipelines.waymo.reader",
    "pipelines.waymo.records",
    "pipelines.waymo.scenarios",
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


def package_modules(package: str) -> tuple[str, ...]:
    """The modules of ``package``'s own folder (its ``__init__`` as the package's name; not its
    subpackages), sorted, found without importing them."""
    spec = find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(f"{package} is not a package")
    (folder,) = spec.submodule_search_locations
    stems = sorted(p.stem for p in Path(folder).glob("*.py"))
    return tuple(package if s == "__init__" else f"{package}.{s}" for s in stems)


def code_version(code: str | tuple[str, ...]) -> str:
    """``drivecast-<release>+<source hash>`` of ``code``: a tuple of module names, or a
    package's name for every module of the package."""
    modules = package_modules(code) if isinstance(code, str) else code
    return f"drivecast-{__version__}+{source_hash(modules)}"


def feature_code_version() -> str:
    """The code version of the feature code (``FEATURE_MODULES``): what store files are keyed by."""
    return code_version(FEATURE_MODULES)
