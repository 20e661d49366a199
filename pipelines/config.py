"""The ETL's config: everything that decides what ``drivecast etl`` writes, and how it runs.

Loaded with ``drivecast.config.load_config`` (a YAML file plus flags); the fields that decide
the store's contents are written into every file's metadata and key the ledger.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, ClassVar, Literal

from pydantic import Field, ValidationInfo, field_validator

from drivecast.config import StrictConfig
from feature_store.regions import REGIONS
from pipelines.embedding import ids


class ETLConfig(StrictConfig):
    """Everything that decides what ``drivecast etl`` writes, and how it runs."""

    input: list[str] = Field(default_factory=list, description="tars, tfrecords, dirs or globs")
    store: str = "data/store"
    cameras: Literal["FRONT", "all", "none"] = "all"
    embedding_model: Literal["resnet152", "resnet50", "resnet18"] = ids.DEFAULT_EMBEDDING_MODEL
    weights: str = Field("imagenet", description="imagenet | random | PATH to a state dict")
    seed: int = Field(0, description="seed of random weights")
    batch_size: int = Field(16, ge=1)
    tolerance_m: float = Field(
        1.0, ge=0.0, allow_inf_nan=False, description="front-car lateral tolerance"
    )
    preview_width: int = Field(224, ge=16, description="width of the JPEG previews in `images`")
    previews: bool = Field(
        True,
        description="previews of every camera in `images`; when off, only the embedded "
        "cameras' images are read (with --cameras none, no image is touched)",
    )
    # Regions of interest cut from the FRONT images at full resolution (feature_store/regions.py,
    # the ``regions`` table). Off by default: each image is then decoded at full size and
    # its bytes held until the segment's boxes are known, a cost only the camera world needs.
    regions: list[Literal["lead", "ahead", "next_left", "next_right"]] = Field(
        default_factory=list,
        description="regions cut from the FRONT images into `regions`: lead, ahead, next_left, "
        "next_right (none: [])",
    )
    split: Literal["training", "validation", "testing"] | None = Field(
        None, description="split when the file name does not tell"
    )
    strict: bool = Field(False, description="exit non-zero when any record is dead-lettered")
    force: bool = Field(False, description="reprocess segments already in the ledger")
    beam_args: list[str] = Field(default_factory=list)
    runner: Literal["local", "dask"] = Field(
        "local", description="local: in-process (or -- --runner=...); dask: a dask cluster"
    )
    dask_address: str | None = Field(
        None, description="tcp://HOST:PORT of a dask scheduler (none: start a local cluster)"
    )
    dask_workers: int = Field(2, ge=1, description="workers of the local cluster (no address)")
    # The input layout (pipelines/waymo/layouts.py): auto recognises each file by its content.
    format: Literal["auto", "v1", "womd", "v2"] = Field(
        "auto",
        description="input layout: auto (by content), v1 (perception), womd (motion), "
        "v2 (perception Parquet folders only)",
    )

    # Which segments a motion scenario gives (pipelines/waymo/scenarios.py): sdc, its own
    # segment only; all, also one per vehicle track that can give a window (``follower_tracks``).
    followers: Literal["sdc", "all"] = Field(
        "sdc",
        description="motion scenarios: sdc (the autonomous car's segment) or all (also every "
        "other vehicle track as the ego of a segment <scenario id>/<track id>)",
    )

    @field_validator("regions", mode="before")
    @classmethod
    def _regions_list(cls, regions: object) -> object:
        """``lead,ahead`` or ``none`` (the flag's form) as a list; each region once, in
        ``feature_store.regions.REGIONS`` order, so that the same set hashes alike."""
        if isinstance(regions, str):
            regions = [] if regions == "none" else [r.strip() for r in regions.split(",")]
        if isinstance(regions, list | tuple):
            order = {name: i for i, name in enumerate(REGIONS)}
            return sorted(set(regions), key=lambda r: (order.get(r, len(order)), str(r)))
        return regions

    @field_validator("followers")
    @classmethod
    def _followers_need_scenarios(cls, followers: str, info: ValidationInfo) -> str:
        """``all`` with a perception layout forced is a mistake: those have no other tracks
        to be an ego (with ``auto``, perception inputs simply have no followers)."""
        fmt = info.data.get("format")
        if followers == "all" and fmt in ("v1", "v2"):
            raise ValueError(f"--followers all reads motion scenarios; --format {fmt} has none")
        return followers

    # Fields that change no output: left out of the hash that keys the ledger. ``format`` and
    # ``followers`` decide which segments a run reads, never any segment's rows, so a run with
    # --followers all after one with sdc adds the followers and leaves the SDC segments done.
    _RUN_ONLY: ClassVar[frozenset[str]] = frozenset(
        {"input", "store", "strict", "force", "beam_args", "batch_size", "runner",
         "dask_address", "dask_workers", "format", "followers"}
    )  # fmt: skip

    def output_dict(self) -> dict[str, Any]:
        """The fields that decide the contents of the store."""
        return {k: v for k, v in self.model_dump().items() if k not in self._RUN_ONLY}

    # The fields that decide the frames, objects, images and regions tables (embeddings have
    # model ids). (The split is not here: the plan compares each segment's resolved split
    # itself.) So a run with --regions after one without redoes the segments and cuts them
    # (their embeddings come from the cache), and one with --regions none removes them.
    _FEATURE_FIELDS: ClassVar[tuple[str, ...]] = (
        "tolerance_m", "preview_width", "previews", "regions"
    )  # fmt: skip

    def features_hash(self) -> str:
        """A short stable hash of what decides a segment's non-embedding tables, with the code."""
        from drivecast.version import feature_code_version

        fields = {k: getattr(self, k) for k in self._FEATURE_FIELDS}
        payload = {"version": feature_code_version(), **fields}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
