"""The per-segment stage of the ETL: one segment source in, its table files in the store out.

``process_segment`` is the whole stage as a plain function (the Beam DoFn in stages.py is a
thin wrapper around it): read the records (CRC-checked, bad ones dead-lettered), put frames in
time order, compute every feature with feature_store's pure functions, project the labels into
the cameras (``calibrations``, ``camera_boxes``), make the previews of the cameras that are not
embedded, and commit the segment's files: every table file is written under a temporary name
first and all are renamed into place together, then the dead letters, then the ledger row last.

The previews of an embedded camera are made by the embedding stage (embed_stage.py), which
decodes each of its images once for both; the stage hands it (segment, camera) units. Their
``images`` files are in the ledger row's ``files`` all the same, so a segment is done only once
the embedding stage has written them too: an ``ok`` or ``partial`` ledger row whose files are
all present means the segment's tables are complete (``ok``/``partial`` judge the records this
stage read; an image the embedding stage cannot decode is a dead letter of its unit). A crashed
run resumes without duplicates, and a full disk leaves the previous files as they were.

It never raises for one segment's problem. A problem of the data (no readable frame, a feature
that cannot be computed) makes the segment ``failed``, recorded in the ledger and the dead
letters; a problem of the environment (a full disk, an I/O error, a permission) makes the
outcome ``retry``: no ledger row claims the segment, and the next run processes it again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from feature_store import fsio, schema
from feature_store import store as fstore
from pipelines.dead_letters import (
    WHOLE_FILE,
    clear_letters,
    dead_letter,
    images_letters_name,
    stage_letters,
)
from pipelines.embedding.decode import ImageDecodeError, image_sha256
from pipelines.failures import describe, is_environmental
from pipelines.previews import Preview, images_columns, make_preview
from pipelines.segment_columns import SEGMENT_FIELDS, frame_rows
from pipelines.waymo.calibration import camera_tables
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import CAMERA_ENUM, SegmentRecords, frames_to_records
from pipelines.waymo.sources import SegmentSource, truncation_reason
from pipelines.waymo.tfrecord import RecordError
from pipelines.work_items import EmbedUnit, SegmentWork, UnitImages, fallback_name, source_split

log = logging.getLogger("drivecast.etl")

# The tables this stage writes one file per segment of; a table added to the stage is added
# here too, so that a rerun removes the files it no longer writes.
SEGMENT_TABLES = (
    schema.FRAMES,
    schema.OBJECTS,
    schema.IMAGES,
    schema.CALIBRATIONS,
    schema.CAMERA_BOXES,
)
# Every camera name (the enum wrapper is not iterable itself).
CAMERAS = tuple(n for n in CAMERA_ENUM.keys() if n != "UNKNOWN")  # noqa: SIM118

OK, PARTIAL, FAILED, RETRY = "ok", "partial", "failed", "retry"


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


@dataclass
class SegmentOutcome:
    """What the stage did with one segment. Its fields are named as the ledger's columns (the
    ledger row is built from them), plus ``cameras`` (camera -> images of the stored frames,
    previewed here or handed to the embedding stage), ``embedded`` (the cameras handed to it)
    and ``record_index`` (the record of each stored frame, in frame order).

    ``status``: ok | partial (some records dead-lettered) | failed (no frame) | retry (the
    environment failed: nothing recorded, the next run tries again).
    """

    segment: str
    split: str
    source: str
    source_fingerprint: str
    status: str = OK
    other_sources: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)  # relative to the store
    n_records: int = 0
    n_frames: int = 0
    n_objects: int = 0
    n_images: int = 0
    n_dead_letters: int = 0
    error: str = ""
    finished_at: str = ""
    cameras: dict[str, int] = field(default_factory=dict)
    embedded: list[str] = field(default_factory=list)
    record_index: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class ImageRow:
    """One camera image of one record, previewed (fields as the images table's columns)."""

    record_index: int
    camera: str
    image_sha256: str
    preview: Preview


@dataclass(frozen=True)
class TableFile:
    """The rows of one table file of a segment (what ``fstore.stage_table`` takes)."""

    table: schema.Table
    rows: dict
    partitions: dict[str, str]


@dataclass
class _Read:
    """What reading a source gave: its segment's frames, previews and rejected records."""

    segment: str | None
    indexed: list = field(default_factory=list)  # (record_index, Frame)
    images: list[ImageRow] = field(default_factory=list)
    handed: list[tuple[int, str]] = field(default_factory=list)  # (record_index, camera)
    letters: list[dict] = field(default_factory=list)
    n_records: int = 0  # records read: good, bad and of other segments


def file_metadata(cfg: StageConfig) -> dict[str, str]:
    """The key-value metadata of every table file of a segment (both stages write it)."""
    return {"config": cfg.config_json, "code_version": cfg.code_version}


def ledger_row(cfg: StageConfig, outcome: SegmentOutcome) -> dict:
    """The ledger row of ``outcome``: every LEDGER column from the outcome or the config."""
    values = {**dataclasses.asdict(cfg), **dataclasses.asdict(outcome)}
    return {name: values[name] for name in schema.LEDGER.names}


def process_segment(work: SegmentWork | SegmentSource, cfg: StageConfig) -> SegmentOutcome:
    """Run the whole per-segment stage for ``work`` (or a bare source); never raises for one
    segment's problem (see the module docstring).

    The segment's files from an earlier run that this run did not rewrite (another split, a
    camera no longer present, or all of them when it failed) are removed, so no view ever holds
    two versions of a segment.
    """
    if isinstance(work, SegmentSource):
        work = SegmentWork(work)
    source = work.source
    outcome = SegmentOutcome(
        segment=work.segment or "",
        split=source_split(source, cfg.split),
        source=source.display,
        source_fingerprint=source.fingerprint,
        other_sources=sorted(work.other_sources),
    )
    try:
        read = _read(work, cfg)
    except Exception as exc:  # noqa: BLE001 (one bad segment must not sink the run)
        outcome.segment = outcome.segment or fallback_name(source)
        if is_environmental(exc):
            return _retry(cfg, outcome, exc, committed=False)
        read = _Read(outcome.segment)
        letter = dead_letter(source.display, WHOLE_FILE, "segment", describe(exc), None)
        read.letters.append(letter)
    outcome.segment = read.segment or outcome.segment or fallback_name(source)
    letters = [*(dict(d) for d in work.letters), *read.letters]
    tables: list[TableFile] = []
    try:
        tables = _tables(cfg, outcome, read, letters)
    except Exception as exc:  # noqa: BLE001 (a feature that cannot be computed: this segment's)
        if is_environmental(exc):
            return _retry(cfg, outcome, exc, committed=False)
        letters.append(dead_letter(source.display, WHOLE_FILE, "features", describe(exc), None))
        tables = []
    if not tables:
        outcome.status = FAILED
        own = [d for d in letters if d["source"] == source.display]
        outcome.error = own[0]["reason"] if own else "no frames"
        outcome.n_frames = outcome.n_objects = outcome.n_images = 0
        outcome.cameras, outcome.embedded, outcome.record_index = {}, [], []
    elif any(d["source"] == source.display for d in letters):
        outcome.status = PARTIAL
    for d in letters:
        d["segment"] = outcome.segment
    outcome.n_records = read.n_records
    outcome.n_dead_letters = len(letters)
    return _commit(cfg, outcome, tables, letters)


def _read(work: SegmentWork, cfg: StageConfig) -> _Read:
    """Read the segment's frames and previews; every rejected record becomes a letter."""
    source = work.source
    display = source.display
    out = _Read(work.segment)

    def report(err: RecordError) -> None:
        out.n_records += 1
        out.letters.append(dead_letter(display, err.index, "read", err.reason, None))

    if source.missing_bytes:
        out.letters.append(
            dead_letter(display, WHOLE_FILE, "read", truncation_reason(source), None)
        )
    for index, frame in read_frames(source, on_error="skip", report=report, fields=SEGMENT_FIELDS):
        out.n_records += 1
        name = frame.context.name
        if out.segment is None:
            out.segment = name
        elif name != out.segment:
            reason = f"frame of segment {name!r} inside segment {out.segment!r}"
            out.letters.append(dead_letter(display, index, "parse", reason, None))
            continue
        for image in frame.images:
            camera = CAMERA_ENUM.Name(image.name)
            if camera in cfg.embed_cameras:
                out.handed.append((index, camera))  # the embedding stage previews it
                continue
            if not cfg.previews:
                continue
            jpeg = bytes(image.image)
            try:
                preview = make_preview(jpeg, cfg.preview_width, f"{display} #{index} {camera}")
            except ImageDecodeError as exc:
                out.letters.append(dead_letter(display, index, "images", str(exc), None))
                continue
            except Exception as exc:  # noqa: BLE001 (an odd image costs only itself)
                if is_environmental(exc):
                    raise
                reason = f"{camera}: {describe(exc)}"
                out.letters.append(dead_letter(display, index, "images", reason, None))
                continue
            out.images.append(ImageRow(index, camera, image_sha256(jpeg), preview))
        for image in frame.images:  # the bytes are in the preview now; embedding rereads
            image.ClearField("image")
        out.indexed.append((index, frame))
    return out


def _tables(
    cfg: StageConfig, outcome: SegmentOutcome, read: _Read, letters: list[dict]
) -> list[TableFile]:
    """The segment's table files (none when no frame can enter the store); fills the counts.

    A frame rejected by ``frames_to_records`` (a corrupt timestamp, a non-finite value) becomes
    a letter, and its previews are left out with it. A camera calibration that cannot be used
    is a letter naming the record it was read from; that camera has no boxes.
    """
    if not read.indexed:
        return []
    records = frames_to_records(outcome.segment, read.indexed)
    display = outcome.source
    for index, reason in sorted(records.rejected.items()):
        letters.append(dead_letter(display, index, "parse", reason, None))
    if records.inputs.n_frames == 0:
        return []
    segment, split = outcome.segment, outcome.split
    out = [
        TableFile(
            schema.FRAMES,
            frame_rows(segment, outcome.source, records, cfg.tolerance_m),
            {"split": split},
        ),
        TableFile(schema.OBJECTS, _objects_rows(segment, records), {"split": split}),
    ]
    out.extend(_camera_tables(cfg, records, read, split, letters, display))
    by_camera = _images_rows(segment, records, read.images)
    for camera, rows in sorted(by_camera.items()):
        out.append(TableFile(schema.IMAGES, rows, {"split": split, "camera": camera}))
        outcome.cameras[camera] = len(rows["image_sha256"])
    stored = {int(r) for r in records.record_index}
    for index, camera in read.handed:
        if index in stored:
            outcome.cameras[camera] = outcome.cameras.get(camera, 0) + 1
    outcome.embedded = sorted({camera for index, camera in read.handed if index in stored})
    outcome.record_index = [int(r) for r in records.record_index]
    outcome.n_frames = records.inputs.n_frames
    outcome.n_objects = len(records.object_columns["object_id"])
    outcome.n_images = sum(outcome.cameras.values())
    return out


def _camera_tables(
    cfg: StageConfig,
    records: SegmentRecords,
    read: _Read,
    split: str,
    letters: list[dict],
    display: str,
) -> list[TableFile]:
    """The ``calibrations`` and ``camera_boxes`` files (pipelines/waymo/calibration.py), from
    the calibrations of the first record that carries any; preview pixels are those of
    previews ``cfg.preview_width`` wide, also when none is stored (``--no-previews``)."""
    first = next(((i, f) for i, f in read.indexed if f.context.camera_calibrations), None)
    tables = camera_tables(records, [first[1]] if first else [], cfg.preview_width)
    for camera, reason in tables.problems:
        reason = f"camera calibration {camera}: {reason}; its camera has no boxes"
        letters.append(dead_letter(display, first[0], "calibration", reason, None))
    return [
        TableFile(schema.CALIBRATIONS, tables.calibrations, {"split": split}),
        TableFile(schema.CAMERA_BOXES, tables.camera_boxes, {"split": split}),
    ]


def embed_units(work: SegmentWork, outcome: SegmentOutcome, cfg: StageConfig) -> list[EmbedUnit]:
    """The (segment, camera) units of ``outcome``'s embedded cameras that have images: each
    embeds its camera's images and writes their previews (``UnitImages``)."""
    if outcome.status not in (OK, PARTIAL):
        return []
    images = UnitImages(outcome.split, tuple(outcome.record_index), cfg.preview_width)
    return [EmbedUnit(work.source, outcome.segment, c, images) for c in outcome.embedded]


def embedded_images_files(cfg: StageConfig, outcome: SegmentOutcome) -> list[str]:
    """The ``images`` files the embedding stage writes for ``outcome`` (absolute paths)."""
    return [
        fstore.segment_file(
            cfg.store, schema.IMAGES, outcome.segment, {"split": outcome.split, "camera": c}
        )
        for c in outcome.embedded
    ]


def _objects_rows(segment: str, records: SegmentRecords) -> dict:
    n = len(records.object_columns["object_id"])
    return {schema.SEGMENT.name: [segment] * n, **records.object_columns}


def _images_rows(segment: str, records: SegmentRecords, images: list[ImageRow]) -> dict:
    """camera -> the images table's columns for that camera, in frame order; previews of
    frames that did not enter the store are left out."""
    frame_of_record = {int(r): i for i, r in enumerate(records.record_index)}
    ts = records.inputs.timestamp_micros
    by_camera: dict[str, list[tuple[int, ImageRow]]] = {}
    for row in images:
        if row.record_index in frame_of_record:
            by_camera.setdefault(row.camera, []).append((frame_of_record[row.record_index], row))
    out = {}
    for camera, rows in by_camera.items():
        rows.sort(key=lambda r: r[0])
        fi = np.array([i for i, _ in rows], dtype=np.int32)
        shas = [r.image_sha256 for _, r in rows]
        out[camera] = images_columns(segment, fi, ts[fi], shas, [r.preview for _, r in rows])
    return out


def _commit(
    cfg: StageConfig, outcome: SegmentOutcome, tables: list[TableFile], letters: list[dict]
) -> SegmentOutcome:
    """Stage every file, rename them all into place, remove stale ones, write the ledger row.

    Stale files are every file of the segment's tables this stage did not write, the ``images``
    files of embedded cameras among them (the embedding stage writes them anew, so an old one
    never completes the new row), and the embedding stage's ``images`` letters. The ledger row
    lists the files written here and the ``images`` files the embedding stage is to write.

    An environmental failure before the first rename leaves the store as it was; one after it
    removes the ledger row, so that the segment is pending again either way. Rows the schema
    refuses (a data problem) make the segment failed, with the reason as a letter.
    """
    meta = file_metadata(cfg)
    staged: list[fstore.Staged] = []
    committed = False
    try:
        for t in tables:
            staged.append(
                fstore.stage_table(cfg.store, t.table, outcome.segment, t.rows, t.partitions, meta)
            )
        letters_file = stage_letters(cfg.store, outcome.segment, letters)
        if letters_file is not None:
            staged.append(letters_file)
        committed = True
        written = set(fstore.commit(staged))
        staged = []
        for table in SEGMENT_TABLES:
            for path in fstore.segment_files(cfg.store, table, outcome.segment):
                if path not in written:
                    fsio.remove(path)
        for camera in CAMERAS:
            clear_letters(cfg.store, images_letters_name(outcome.segment, camera))
        if letters_file is not None:
            written.discard(letters_file.path)
        written.update(embedded_images_files(cfg, outcome))
        outcome.files = sorted(fsio.relpath(p, cfg.store) for p in written)
        outcome.finished_at = fsio.utc_now()
        row = ledger_row(cfg, outcome)
        fstore.write_ledger_row(cfg.store, row, metadata={"config": cfg.config_json})
    except Exception as exc:  # noqa: BLE001 (one segment's files must not sink the run)
        fstore.discard(staged)
        if is_environmental(exc) or not tables:
            return _retry(cfg, outcome, exc, committed)
        letter = dead_letter(outcome.source, WHOLE_FILE, "segment", describe(exc), outcome.segment)
        failed = dataclasses.replace(
            outcome, status=FAILED, error=letter["reason"], n_frames=0, n_objects=0,
            n_images=0, n_dead_letters=len(letters) + 1, cameras={}, embedded=[],
            record_index=[],
        )  # fmt: skip
        return _commit(cfg, failed, [], [*letters, letter])
    return outcome


def _retry(
    cfg: StageConfig, outcome: SegmentOutcome, exc: BaseException, committed: bool
) -> SegmentOutcome:
    """The outcome of a segment the environment failed: nothing claims it, the next run
    processes it again (its ledger row is removed once any of its files may have changed)."""
    outcome.status = RETRY
    outcome.error = describe(exc)
    if committed:
        with contextlib.suppress(OSError):
            fstore.remove_ledger_row(cfg.store, outcome.segment)
    log.warning(
        "segment %s: not written, retried by the next run: %s", outcome.segment, outcome.error
    )
    return outcome
