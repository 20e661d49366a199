"""The per-segment stage of the ETL: one segment source in, its table files in the store out
(a motion shard: each of its segments so, all of them in one file per table, ``process_shard``).

``process_segment`` is the whole stage as a plain function (the Beam DoFn in stages.py is a
thin wrapper around it): read the records (CRC-checked, bad ones dead-lettered), put frames in
time order, compute every feature with feature_store's pure functions, project the labels into
the cameras (``calibrations``, ``camera_boxes``), make the previews of the cameras that are not
embedded, and commit the segment's files and its ledger row (ledger.py: in which order, and
when a segment is done). A crashed run resumes without duplicates, and a full disk leaves the
previous files as they were.

The previews of an embedded camera are made by the embedding stage (embed_stage.py), which
decodes each of its images once for both; the stage hands it (segment, camera) units. Their
``images`` files are in the ledger row's ``files`` all the same, so a segment is done only once
the embedding stage has written them too (``ok``/``partial`` judge the records this stage read;
an image the embedding stage cannot decode is a dead letter of its unit).

It never raises for one segment's problem. A problem of the data (no readable frame, a feature
that cannot be computed) makes the segment ``failed``, recorded in the ledger and the dead
letters; a problem of the environment (a full disk, an I/O error, a permission) makes the
outcome ``retry``: no ledger row claims the segment, and the next run processes it again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from feature_store import schema
from feature_store.regions import REGION_CAMERAS, region_boxes
from feature_store.schema import CAMERAS
from pipelines.crops import cut_image, regions_columns
from pipelines.dead_letters import WHOLE_FILE, dead_letter
from pipelines.embedding.decode import ImageDecodeError, image_sha256
from pipelines.failures import describe, is_environmental
from pipelines.ledger import (
    OK,
    PARTIAL,
    RETRY,
    SegmentOutcome,
    SegmentPart,
    TableFile,
    as_failed,
    commit,
    commit_shard,
    retry,
)
from pipelines.previews import Preview, images_columns, make_preview
from pipelines.segment_columns import SEGMENT_FIELDS, frame_rows, signal_rows
from pipelines.waymo import v2
from pipelines.waymo.calibration import calibration_values, camera_tables_of
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import CAMERA_ENUM, SegmentRecords, frame_values, values_to_records
from pipelines.waymo.scenarios import read_scenario, scenario_segment, scenario_to_records
from pipelines.waymo.sources import SegmentSource, truncation_reason
from pipelines.waymo.tfrecord import RecordError
from pipelines.work_items import (
    EmbedUnit,
    SegmentWork,
    ShardWork,
    StageConfig,
    UnitImages,
    fallback_name,
    source_split,
)

log = logging.getLogger("drivecast.etl")


@dataclass(frozen=True)
class ImageRow:
    """One camera image of one record, previewed (fields as the images table's columns)."""

    record_index: int
    camera: str
    image_sha256: str
    preview: Preview


@dataclass
class _Read:
    """What reading a source gave: its segment's frames, previews and rejected records."""

    segment: str | None
    indexed: list = field(default_factory=list)  # (record_index, FrameValues)
    # (record_index, CalibrationValues of the first record that carries any), or None
    calibrations: tuple[int, list] | None = None
    images: list[ImageRow] = field(default_factory=list)
    # (record_index, camera, JPEG bytes) of the images regions are cut from, once the segment's
    # boxes are known (_region_tables): a segment's FRONT JPEGs, ~2 MB at 480 px, ~60 MB real
    held: list[tuple[int, str, bytes]] = field(default_factory=list)
    handed: list[tuple[int, str]] = field(default_factory=list)  # (record_index, camera)
    letters: list[dict] = field(default_factory=list)
    n_records: int = 0  # records read: good, bad and of other segments
    records: SegmentRecords | None = None  # a motion scenario's, converted as it was read


def process_segment(work: SegmentWork | SegmentSource, cfg: StageConfig) -> SegmentOutcome:
    """Run the whole per-segment stage for ``work`` (or a bare source); never raises for one
    segment's problem (see the module docstring).

    The segment's files from an earlier run that this run did not rewrite (another split, a
    camera no longer present, or all of them when it failed) are removed, so no view ever holds
    two versions of a segment.
    """
    if isinstance(work, SegmentSource):
        work = SegmentWork(work)
    part = prepare_segment(work, cfg)
    if isinstance(part, SegmentOutcome):
        return part
    return commit(cfg, part.outcome, part.tables, part.letters)


def process_shard(work: ShardWork, cfg: StageConfig) -> list[SegmentOutcome]:
    """The stage for a motion shard: each of its segments read and computed as by
    ``process_segment``, then all committed together as one file per table
    (``ledger.commit_shard``), one segment in memory at a time; never raises for one segment's
    problem. When the environment fails any segment's read, nothing of the shard is written
    and every segment is RETRY (its files cannot be complete; the next run does the shard
    again)."""
    outcomes = commit_shard(cfg, work.unit, (prepare_segment(w, cfg) for w in work.segments))
    # A commit that failed midway read no further: the segments it did not reach are RETRY too.
    error = outcomes[-1].error if outcomes else "not processed"
    return [*outcomes, *(retry_outcome(w, error) for w in work.segments[len(outcomes) :])]


def retry_outcome(work: SegmentWork, error: str) -> SegmentOutcome:
    """The RETRY outcome of a segment that was not processed (``error``: why)."""
    source = work.source
    return SegmentOutcome(
        work.segment or fallback_name(source), "", source.display, source.fingerprint,
        status=RETRY, error=error,
    )  # fmt: skip


def prepare_segment(work: SegmentWork, cfg: StageConfig) -> SegmentPart | SegmentOutcome:
    """Everything of the stage but the commit: the segment's outcome, table files and letters,
    or a RETRY outcome when the environment failed."""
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
            return retry(cfg, outcome, exc, renamed=False)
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
            return retry(cfg, outcome, exc, renamed=False)
        letters.append(dead_letter(source.display, WHOLE_FILE, "features", describe(exc), None))
        tables = []
    if not tables:
        own = [d for d in letters if d["source"] == source.display]
        outcome = as_failed(outcome, own[0]["reason"] if own else "no frames")
    elif any(d["source"] == source.display for d in letters):
        outcome.status = PARTIAL
    for d in letters:
        d["segment"] = outcome.segment
    outcome.n_records = read.n_records
    outcome.n_dead_letters = len(letters)
    return SegmentPart(outcome, tables, letters, work.before)


def _read(work: SegmentWork, cfg: StageConfig) -> _Read:
    """Read the segment's frames and previews; every rejected record becomes a letter."""
    source = work.source
    if isinstance(source, v2.ComponentSource):
        return _read_v2(work, cfg)
    if source.scenario_record is not None:
        return _read_scenario(work)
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
            _image(out, cfg, display, index, CAMERA_ENUM.Name(image.name), image.image)
        if out.calibrations is None and frame.context.camera_calibrations:
            cals = [calibration_values(c) for c in frame.context.camera_calibrations]
            out.calibrations = (index, cals)
        out.indexed.append((index, frame_values(frame)))
    return out


def _image(out: _Read, cfg: StageConfig, display: str, index: int, camera: str, jpeg) -> None:
    """One camera image of record ``index``: held for its regions (``--regions``), handed to
    the embedding stage (an embedded camera), previewed, or left (``--no-previews``); one that
    does not decode is a letter. A held image is previewed with its regions, from one decode."""
    held = bool(cfg.regions) and camera in REGION_CAMERAS
    if held:
        out.held.append((index, camera, bytes(jpeg)))
    if camera in cfg.embed_cameras:
        out.handed.append((index, camera))  # the embedding stage previews it
        return
    if not cfg.previews or held:
        return
    jpeg = bytes(jpeg)
    try:
        preview = make_preview(jpeg, cfg.preview_width, f"{display} #{index} {camera}")
    except Exception as exc:  # noqa: BLE001 (an odd image costs only itself)
        out.letters.append(_image_letter(display, index, camera, exc))
        return
    out.images.append(ImageRow(index, camera, image_sha256(jpeg), preview))


def _image_letter(display: str, index: int, camera: str, exc: Exception) -> dict:
    """The letter of an image that cannot be previewed or cut; raises ``exc`` when the
    environment failed (the segment is retried, not lettered)."""
    if isinstance(exc, ImageDecodeError):
        return dead_letter(display, index, "images", str(exc), None)
    if is_environmental(exc):
        raise exc
    return dead_letter(display, index, "images", f"{camera}: {describe(exc)}", None)


def _read_v2(work: SegmentWork, cfg: StageConfig) -> _Read:
    """``_read`` of a v2 segment (component files joined on their keys, pipelines/waymo/v2.py):
    a component's problem is a letter naming it; without ``vehicle_pose`` no frame is read."""
    source = work.source
    display = source.display
    read = v2.read_segment(source)
    out = _Read(work.segment or read.segment, n_records=read.n_records)
    out.letters.extend(dead_letter(display, i, stage, r, None) for i, stage, r in read.problems)
    out.indexed = list(read.frames)
    out.calibrations = (WHOLE_FILE, read.calibrations) if read.calibrations else None
    try:
        # The embedded cameras' images are the embedding stage's to read: their keys only.
        if cfg.embed_cameras:
            embedded = v2.camera_images(source, cfg.embed_cameras, with_bytes=False)
            out.handed.extend((index, camera) for index, _, camera, _ in embedded)
        others = [c for c in CAMERAS if c not in cfg.embed_cameras]
        if cfg.previews and others:
            for index, _, camera, jpeg in v2.camera_images(source, others):
                _image(out, cfg, display, index, camera, jpeg)
    except Exception as exc:  # noqa: BLE001 (a bad camera_image file costs only its images)
        if is_environmental(exc):
            raise
        reason = f"camera_image {source.file(v2.CAMERA_IMAGE)}: {describe(exc)}"
        out.letters.append(dead_letter(display, WHOLE_FILE, "images", reason, None))
    return out


def _read_scenario(work: SegmentWork) -> _Read:
    """Read a motion scenario (one record of its shard) as its segment's records: the SDC's,
    or with the source's ``ego_track`` a follower's (pipelines/waymo/scenarios.py)."""
    source = work.source
    out = _Read(work.segment, n_records=1)

    def report(err: RecordError) -> None:
        out.letters.append(dead_letter(source.display, err.index, "read", err.reason, None))

    read = read_scenario(source, report)
    if read is not None:
        index, scenario = read
        try:
            out.segment = scenario_segment(scenario, source.ego_track)
            out.records = scenario_to_records(out.segment, index, scenario, source.ego_track)
        except Exception as exc:  # noqa: BLE001 (an odd scenario costs only its record)
            if is_environmental(exc):
                raise
            out.letters.append(dead_letter(source.display, index, "parse", describe(exc), None))
    return out


def _tables(
    cfg: StageConfig, outcome: SegmentOutcome, read: _Read, letters: list[dict]
) -> list[TableFile]:
    """The segment's table files (none when no frame can enter the store); fills the counts.

    A frame rejected by ``values_to_records`` (a corrupt timestamp, a non-finite value) becomes
    a letter, and its previews are left out with it. A camera calibration that cannot be used
    is a letter naming the record it was read from; that camera has no boxes.
    """
    if not read.indexed and read.records is None:
        return []
    # A scenario's records are made whole (scenarios.py); v1 and v2 frames' values here.
    records = (
        read.records
        if read.records is not None
        else values_to_records(outcome.segment, read.indexed)
    )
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
    if read.records is None:  # a motion scenario has no cameras: no camera tables
        out.extend(_camera_tables(cfg, records, read, split, letters, display))
        out.extend(_region_tables(cfg, records, read, out, split, letters, display))
    else:  # and a perception segment has no signals
        out.append(TableFile(schema.SIGNALS, signal_rows(segment, records), {"split": split}))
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
    index, values = read.calibrations or (WHOLE_FILE, [])
    tables = camera_tables_of(records, values, cfg.preview_width)
    for camera, reason in tables.problems:
        reason = f"camera calibration {camera}: {reason}; its camera has no boxes"
        letters.append(dead_letter(display, index, "calibration", reason, None))
    return [
        TableFile(schema.CALIBRATIONS, tables.calibrations, {"split": split}),
        TableFile(schema.CAMERA_BOXES, tables.camera_boxes, {"split": split}),
    ]


def _region_tables(
    cfg: StageConfig,
    records: SegmentRecords,
    read: _Read,
    tables: list[TableFile],
    split: str,
    letters: list[dict],
    display: str,
) -> list[TableFile]:
    """The ``regions`` files of the held images (one per camera), cut with the boxes of the
    segment's ``tables`` (feature_store/regions.py); a held image of a camera that is not
    embedded gets its preview from the same decode (into ``read.images``). The images of
    frames that did not enter the store are left out, as their previews are."""
    if not read.held:
        return []
    rows = {t.table.name: t.rows for t in tables}
    frame_of_record = {int(r): i for i, r in enumerate(records.record_index)}
    ts = records.inputs.timestamp_micros
    cut_by_camera: dict[str, list[tuple[int, str, list]]] = {}
    boxes: dict[str, dict] = {}
    for index, camera, jpeg in read.held:
        f = frame_of_record.get(index)
        if f is None:
            continue
        if camera not in boxes:
            boxes[camera] = region_boxes(
                camera, cfg.regions, rows["frames"], rows["camera_boxes"], rows["calibrations"]
            )
        preview_width = (
            cfg.preview_width if cfg.previews and camera not in cfg.embed_cameras else None
        )
        mine = {region: b[f] for region, b in boxes[camera].items()}
        try:
            cut = cut_image(jpeg, mine, preview_width, f"{display} #{index} {camera}")
        except Exception as exc:  # noqa: BLE001 (an odd image costs only itself)
            letters.append(_image_letter(display, index, camera, exc))
            continue
        sha = image_sha256(jpeg)
        if cut.preview is not None:
            read.images.append(ImageRow(index, camera, sha, cut.preview))
        cut_by_camera.setdefault(camera, []).append((f, sha, cut.crops))
    out = []
    for camera, cuts in sorted(cut_by_camera.items()):
        cuts.sort(key=lambda c: c[0])
        fi = np.array([c[0] for c in cuts], dtype=np.int32)
        cols = regions_columns(
            records.segment, fi, ts[fi], [c[1] for c in cuts], [c[2] for c in cuts]
        )
        out.append(TableFile(schema.REGIONS, cols, {"split": split, "camera": camera}))
    return out


def embed_units(work: SegmentWork, outcome: SegmentOutcome, cfg: StageConfig) -> list[EmbedUnit]:
    """The (segment, camera) units of ``outcome``'s embedded cameras that have images: each
    embeds its camera's images and writes their previews (``UnitImages``)."""
    if outcome.status not in (OK, PARTIAL):
        return []
    images = UnitImages(outcome.split, tuple(outcome.record_index), cfg.preview_width)
    return [EmbedUnit(work.source, outcome.segment, c, images) for c in outcome.embedded]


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
