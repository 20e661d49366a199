"""The units of work the ETL's stages pass along: references to bytes, never the bytes, and
the settings a worker processes them with.

Plain, picklable dataclasses, importable without Beam or torch (the plan builds them).
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass

from pipelines.waymo import v2
from pipelines.waymo.records import segment_name_from_file, split_from_path
from pipelines.waymo.sources import SegmentSource


def source_split(source: SegmentSource, override: str | None) -> str:
    """The split of a source: from its tar or file name, else ``override``, else unknown."""
    return split_from_path(source.path, default="") or override or "unknown"


def fallback_name(source: SegmentSource) -> str:
    """The segment a source is taken for when none of its frames can be read: its file name's
    (a motion scenario's: its shard's and record's, ``training.tfrecord-00000-of-01000#12``,
    a follower's with its track index, ``...#12/tracks[5]``; a v2 segment's: its context
    name)."""
    if isinstance(source, v2.ComponentSource):
        return source.context
    if source.scenario_record is not None:
        name = f"{posixpath.basename(source.path)}#{source.scenario_record}"
        return name if source.ego_track is None else f"{name}/tracks[{source.ego_track}]"
    return segment_name_from_file(source.member or source.path) or source.display


@dataclass(frozen=True)
class StageConfig:
    """What a worker needs to process segments (picklable; built from ETLConfig).

    ``code_version``, ``config_hash`` and ``config_json`` are named as the ledger's columns.
    """

    store: str
    tolerance_m: float
    preview_width: int
    previews: bool  # every camera's images; else only those of embed_cameras
    embed_cameras: tuple[str, ...]  # their images are previewed by the embedding stage
    split: str | None
    config_hash: str
    code_version: str
    config_json: str
    # feature_store.regions' names cut from its REGION_CAMERAS' images (pipelines/crops.py)
    regions: tuple[str, ...] = ()


def shard_unit(source: SegmentSource) -> str | None:
    """The unit of work (and of files) a source's segment belongs to when that is not the
    segment alone: a motion scenario's, or a follower's, is its shard's file name
    (``training.tfrecord-00000-of-01000``), so a shard's segments share one file per table
    (feature_store/store.py); None for a perception segment, a unit of its own. By the file
    name, as the fingerprint: a moved shard is the same unit."""
    if isinstance(source, v2.ComponentSource) or source.scenario_record is None:
        return None
    return posixpath.basename(source.path)


@dataclass(frozen=True)
class SegmentWork:
    """Process one segment from ``source``.

    ``segment``: the context name the plan found in the source's first frame (None: take it
    from the frames). ``other_sources``: fingerprints of other sources of the same segment that
    are not read (kept in the ledger, so a rerun does not read them either). ``letters``:
    dead-letter rows about those sources, written with the segment's own. ``before``: the
    files (relative to the store) its ledger row listed before this run (None: it had no
    row), so that a shard's commit removes a segment's rows from files of another unit.
    """

    source: SegmentSource
    segment: str | None = None
    other_sources: tuple[str, ...] = ()
    letters: tuple[dict, ...] = ()
    before: tuple[str, ...] | None = None


@dataclass(frozen=True)
class ShardWork:
    """Process every segment of one motion shard as one unit written as one file per table
    (``unit``: ``shard_unit`` of its sources): each scenario and follower segment the run
    finds in the shard, done before or not, since the shard's files are rewritten whole."""

    unit: str
    segments: tuple[SegmentWork, ...]


@dataclass(frozen=True)
class UnitImages:
    """The ``images`` file an embedding unit writes besides its vectors: the previews of a
    camera that is embedded are made where its images are decoded for the embedding.

    ``split``: the segment's (the file's partition). ``records``: the record index (in the
    source) of each frame of the segment the store holds, in frame order: a record rejected by
    the segment stage is not among them, so its image is neither previewed nor embedded.
    ``preview_width``: pixels.
    """

    split: str
    records: tuple[int, ...]
    preview_width: int


@dataclass(frozen=True)
class EmbedUnit:
    """Embed one camera's images of one segment (a reference: no image bytes).

    ``images``: set for a segment the segment stage processed in the same run, whose images
    file of this camera the unit writes; None for a segment done before, whose images file
    is in the store (the unit embeds what lacks a vector).
    """

    source: SegmentSource
    segment: str
    camera: str
    images: UnitImages | None = None
