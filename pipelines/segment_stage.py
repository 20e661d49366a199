"""The per-segment stage of the ETL: one segment file in, its table files in the store out.

``process_segment`` is the whole stage as a plain function (the Beam DoFn in etl.py is a thin
wrapper around it): read the records (CRC-checked, bad ones dead-lettered), put frames in time
order, compute every feature with feature_store's pure functions, make the image previews, and
commit the segment's files atomically, the ledger row last, so an ``ok`` ledger row means the
segment's files are complete and a crashed run resumes without duplicates.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from feature_store import schema
from feature_store import store as fs
from feature_store.features import FeatureParams, segment_features
from pipelines.embedding.decode import ImageDecodeError, image_sha256
from pipelines.previews import make_preview
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import (
    SegmentRecords,
    camera_images,
    frames_to_records,
    segment_name_from_file,
    split_from_path,
)
from pipelines.waymo.sources import SegmentSource
from pipelines.waymo.tfrecord import RecordError

# Top-level Frame fields the stage needs; lidar and the rest are cut before parsing.
SEGMENT_FIELDS = ("context", "timestamp_micros", "pose", "images", "laser_labels")


@dataclass(frozen=True)
class StageConfig:
    """What a worker needs to process segments (picklable; built from ETLConfig)."""

    store: str
    tolerance_m: float
    preview_width: int
    previews: bool  # every camera's images; else only those of embed_cameras
    embed_cameras: tuple[str, ...]
    split: str | None
    config_hash: str
    code_version: str
    config_json: str


@dataclass
class SegmentOutcome:
    """What the stage did with one segment file: counts for the summary and the ledger."""

    segment: str
    split: str
    source: str
    status: str  # ok | failed
    n_records: int = 0
    n_frames: int = 0
    n_objects: int = 0
    n_images: int = 0
    n_dead_letters: int = 0
    error: str = ""
    cameras: dict[str, int] = field(default_factory=dict)  # camera -> images


def dead_letter(source: str, index: int, stage: str, reason: str, segment: str | None) -> dict:
    """One row of the dead_letters table."""
    return {
        "source": source,
        "record_index": index,
        "segment": segment,
        "stage": stage,
        "reason": reason,
    }


def source_split(source: SegmentSource, override: str | None) -> str:
    """The split of a source: from its tar or file name, else ``override``, else unknown."""
    found = split_from_path(source.path, default="")
    return found or override or "unknown"


def process_segment(source: SegmentSource, cfg: StageConfig) -> SegmentOutcome:
    """Run the whole per-segment stage for ``source``; never raises for bad input.

    Whatever goes wrong inside (an unreadable file, a feature that cannot be computed) makes
    the segment ``failed`` with the reason in the ledger and a dead letter, and the run goes on.
    The segment's files from an earlier run that this run did not rewrite (another split, a
    camera no longer present, or all of them when it failed) are removed, so no view ever holds
    two versions of a segment.
    """
    display = source.display
    split = source_split(source, cfg.split)
    letters: list[dict] = []
    indexed = []
    images = []  # (record_index, camera, sha256, preview, preview_w, preview_h, w, h)
    segment: str | None = None
    written: set[str] = set()

    def report(err: RecordError) -> None:
        letters.append(dead_letter(display, err.index, "read", err.reason, segment))

    outcome = SegmentOutcome("", split, display, "ok")
    try:
        for index, frame in read_frames(
            source, on_error="skip", report=report, fields=SEGMENT_FIELDS
        ):
            name = frame.context.name
            if segment is None:
                segment = name
            elif name != segment:
                reason = f"frame of segment {name!r} inside segment {segment!r}"
                letters.append(dead_letter(display, index, "parse", reason, segment))
                continue
            for camera, jpeg in camera_images(frame, None if cfg.previews else cfg.embed_cameras):
                try:
                    preview = make_preview(jpeg, cfg.preview_width, f"{display} #{index} {camera}")
                except ImageDecodeError as exc:
                    letters.append(dead_letter(display, index, "images", str(exc), segment))
                    continue
                images.append((index, camera, image_sha256(jpeg), *preview))
            for image in frame.images:  # the bytes are in the preview now; embedding rereads
                image.ClearField("image")
            indexed.append((index, frame))
        outcome.segment = segment or segment_name_from_file(source.member or source.path)
        if indexed:
            written = _write_tables(cfg, outcome, indexed, images)
        else:
            outcome.status = "failed"
            outcome.error = letters[0]["reason"] if letters else "no frames"
    except Exception as exc:  # noqa: BLE001 (one bad segment must not sink the run)
        outcome.segment = (
            outcome.segment or segment or segment_name_from_file(source.member or source.path)
        )
        outcome.status = "failed"
        outcome.error = f"{type(exc).__name__}: {exc}"
        letters.append(dead_letter(display, -1, "segment", outcome.error, outcome.segment))
        written = set()
    segment = outcome.segment
    for table in (schema.FRAMES, schema.OBJECTS, schema.IMAGES):
        for path in fs.segment_files(cfg.store, table, segment):
            if path not in written:
                os.remove(path)
    for d in letters:
        d["segment"] = segment
    outcome.n_records = len(indexed) + sum(1 for d in letters if d["stage"] in ("read", "parse"))
    outcome.n_dead_letters = len(letters)
    write_letters(cfg.store, segment, letters)
    fs.write_ledger_row(cfg.store, _ledger_row(cfg, outcome), metadata={"config": cfg.config_json})
    return outcome


def write_letters(store: str, name: str, letters: list[dict]) -> None:
    """Write the dead letters of ``name`` (a segment, or a segment's embedding unit); with none,
    only an earlier run's file is overwritten (emptied), so a clean segment writes no file."""
    old = fs.segment_file(store, schema.DEAD_LETTERS, fs.dead_letter_name(name))
    if letters or os.path.exists(old):
        fs.write_dead_letters(store, name, columns(schema.DEAD_LETTERS, letters))


def columns(table: schema.Table, rows: list[dict]) -> dict[str, list]:
    """Row dicts as the column lists of ``table`` (what store.write_table takes)."""
    return {c.name: [r[c.name] for r in rows] for c in table.columns}


def frames_columns(
    segment: str, indexed, tolerance_m: float, source: str
) -> tuple[SegmentRecords, dict]:
    """One segment's ``(record_index, Frame)`` pairs → its records and the ``frames`` table's
    columns (all but the ``split`` partition), in time order. The ETL writes these; the server
    computes the same for frames it is sent."""
    records = frames_to_records(segment, indexed)
    t = records.inputs.n_frames
    features = segment_features(records.inputs, FeatureParams(tolerance_m=tolerance_m))
    frames = {
        "segment": [segment] * t,
        "timestamp_micros": records.inputs.timestamp_micros,
        "frame_index": np.arange(t, dtype=np.int32),
        "source": [source] * t,
        **{k: [v] * t for k, v in records.context.items()},
        **records.frame_columns,
        **features,
    }
    frames["pose"] = list(frames["pose"])
    return records, frames


def _write_tables(cfg: StageConfig, outcome: SegmentOutcome, indexed, images) -> set[str]:
    """Write the segment's frames, objects and images files; return their paths."""
    segment, split = outcome.segment, outcome.split
    meta = {"config": cfg.config_json, "code_version": cfg.code_version}
    records, frames = frames_columns(segment, indexed, cfg.tolerance_m, outcome.source)
    t = records.inputs.n_frames
    written = {fs.write_table(cfg.store, schema.FRAMES, segment, frames, {"split": split}, meta)}
    n = len(records.object_columns["object_id"])
    objects = {"segment": [segment] * n, **records.object_columns}
    written.add(fs.write_table(cfg.store, schema.OBJECTS, segment, objects, {"split": split}, meta))

    frame_of_record = {int(r): i for i, r in enumerate(records.record_index)}
    ts = records.inputs.timestamp_micros
    by_camera: dict[str, list] = {}
    for rec, camera, sha, jpeg, pw, ph, w, h in images:
        by_camera.setdefault(camera, []).append((frame_of_record[rec], sha, jpeg, pw, ph, w, h))
    for camera, rows in sorted(by_camera.items()):
        rows.sort(key=lambda r: r[0])
        cols = list(zip(*rows, strict=True))
        fi = np.array(cols[0], dtype=np.int32)
        table = {
            "segment": [segment] * len(rows),
            "timestamp_micros": ts[fi],
            "frame_index": fi,
            "image_sha256": list(cols[1]),
            "preview_jpeg": list(cols[2]),
            "preview_width": list(cols[3]),
            "preview_height": list(cols[4]),
            "width": list(cols[5]),
            "height": list(cols[6]),
        }
        parts = {"split": split, "camera": camera}
        written.add(fs.write_table(cfg.store, schema.IMAGES, segment, table, parts, meta))
        outcome.cameras[camera] = len(rows)
    outcome.n_frames = t
    outcome.n_objects = n
    outcome.n_images = len(images)
    return written


def _ledger_row(cfg: StageConfig, o: SegmentOutcome) -> dict:
    return {
        "segment": o.segment,
        "split": o.split,
        "source": o.source,
        "status": o.status,
        "n_records": o.n_records,
        "n_frames": o.n_frames,
        "n_objects": o.n_objects,
        "n_images": o.n_images,
        "n_dead_letters": o.n_dead_letters,
        "code_version": cfg.code_version,
        "config_hash": cfg.config_hash,
        "config_json": cfg.config_json,
        "error": o.error,
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def progress(message: str) -> None:
    """One progress line on stderr (works from any worker process)."""
    print(f"[drivecast etl] {message}", file=sys.stderr, flush=True)
