"""The ledger: the store's record of which segments are done, and the one rule that decides it.

The store keeps one ledger row per segment (``DIR/ledger/<segment>.parquet``; a motion shard's
segments' rows in one file, ``DIR/ledger/<shard>.parquet``: see the end), read and written by
feature_store/store.py like any table's file. A row says which source was read
(``source_fingerprint``; ``other_sources``: the other sources of the segment the plan chose not
to read), with which settings (``config_hash``, ``code_version``, ``config_json``), into which
split, with which outcome (``status``), and which files hold the segment (``files``, relative
to the store).

Done (``is_done``): a segment is done when its row names this source and every other source of
the segment the plan sets aside, this config's hash and this split, and every file the row
lists is in the store. A done segment is not processed again, so a rerun does no work; any
other segment (its row missing, unreadable, stale or incomplete) is pending, and the next run
processes it.

Written (``commit``), in this order, so that a row is only ever written over complete files:

1. every table file of the segment and its dead letters are staged under temporary names;
2. all are renamed into place together (``store.commit``);
3. the files of the segment's tables this run did not write are removed (another split, a
   camera no longer present, all of them for a failed segment), and so are the embedding
   stage's ``images`` letters of the segment;
4. the row, last. It lists the files written and the ``images`` files of the embedded cameras,
   which the embedding stage writes afterwards (``write_embedded_images``): until they are
   there, the segment is not done.

Failure, with at most one more write:

- of the environment (failures.is_environmental: a full disk, an I/O error, a permission): the
  outcome is ``retry`` and no row claims the segment. Before step 2 the store is as it was;
  after it the row is removed (``retry``). The next run processes the segment again.
- of the data (rows the schema refuses): the segment is committed again as ``failed``, with no
  table and the reason as one more letter. A failed row is done: the run reports it and later
  runs skip it unless forced. Should that commit fail too, the outcome is ``retry``.

So a run killed or failed at any point leaves every segment done as an uninterrupted run would
leave it, or pending; the next run finishes the store as the uninterrupted run would have.

A motion shard is committed as one unit (``commit_shard``): the same steps, with every segment
of the shard in one file per table (``<table>/split=X/<shard>.parquet``, the segments in the
plan's order, by name, so a rerun writes the same file), one dead-letters file and one ledger
file of one row per segment (``ledger/<shard>.parquet``), written last. The segments come one
at a time and each one's rows go into the staged files as it comes (``store.StagedFile``: at
most ``ROW_GROUP_ROWS`` rows of a file in memory, never the whole shard's). Rows the schema
refuses fail only their segment (each segment's rows are conformed alone first). Files of the unit
that the run did not write are removed, and a segment whose row listed another unit's files
(it was read from another shard before) or a file of its own (a store written one segment per
file) has its rows taken out of those, and its old row and letters too, before the ledger
file is written. An environmental failure is RETRY for every segment of the shard, and once
anything was renamed the shard's ledger file is removed: the next run does the shard again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import posixpath
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from feature_store import fsio, schema
from feature_store import store as fstore
from pipelines.config import ETLConfig
from pipelines.dead_letters import (
    WHOLE_FILE,
    clear_letters,
    dead_letter,
    images_letters_name,
    stage_letters,
    write_letters,
)
from pipelines.failures import describe, is_environmental
from pipelines.waymo.sources import SegmentSource
from pipelines.work_items import StageConfig, source_split

log = logging.getLogger("drivecast.etl")

# A segment outcome's status; a ledger row holds one of the first three.
OK = "ok"  # every record of the source entered the store
PARTIAL = "partial"  # frames written, some records (or part of the file) dead-lettered
FAILED = "failed"  # no frame could enter the store; the reason is the row's error
RETRY = "retry"  # the environment failed: no row claims the segment, the next run retries

# The tables a segment's stage writes one file per segment of; a table added to the stage is
# added here too, so that a rerun removes the files it no longer writes.
SEGMENT_TABLES = (
    schema.FRAMES,
    schema.OBJECTS,
    schema.IMAGES,
    schema.CALIBRATIONS,
    schema.CAMERA_BOXES,
    schema.SIGNALS,
    schema.REGIONS,
)


@dataclass
class SegmentOutcome:
    """What the segment stage did with one segment. Its fields are named as the ledger's
    columns (the row is built from them, ``ledger_row``), plus ``cameras`` (camera -> images
    of the stored frames, previewed by the segment stage or handed to the embedding stage),
    ``embedded`` (the cameras handed to it) and ``record_index`` (the record of each stored
    frame, in frame order).

    ``status``: OK, PARTIAL, FAILED or RETRY (see above).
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
class TableFile:
    """The rows of one table file of a segment (what ``fstore.stage_table`` takes)."""

    table: schema.Table
    rows: dict
    partitions: dict[str, str]


@dataclass
class SegmentPart:
    """One segment of a unit, ready to commit: its outcome, table files and dead letters, and
    the files its ledger row listed before this run (``SegmentWork.before``)."""

    outcome: SegmentOutcome
    tables: list[TableFile]
    letters: list[dict]
    before: tuple[str, ...] | None = None


# ---------------------------------------------------------------------------------- done


def files_present(store: str, row: Mapping[str, Any]) -> bool:
    """Whether every table file the ledger row lists is still in the store."""
    files = row.get("files")
    if files is None:  # a row from before the ledger listed its files
        return False
    return all(fsio.exists(fsio.join(store, f)) for f in files)


def is_done(
    cfg: ETLConfig, row: Mapping[str, Any] | None, source: SegmentSource, others: list[str]
) -> bool:
    """Whether the ledger row says ``source`` was processed as this run would process it, with
    ``others`` (fingerprints of the segment's other sources) set aside, and is complete."""
    return (
        row is not None
        and row.get("source_fingerprint") == source.fingerprint
        and set(others) <= set(row.get("other_sources") or [])
        and row["config_hash"] == cfg.features_hash()
        and row["split"] == source_split(source, cfg.split)
        and files_present(cfg.store, row)
    )


# ------------------------------------------------------------------------------- the row


def file_metadata(cfg: StageConfig) -> dict[str, str]:
    """The key-value metadata of every table file of a segment (both stages write it)."""
    return {"config": cfg.config_json, "code_version": cfg.code_version}


def ledger_row(cfg: StageConfig, outcome: SegmentOutcome) -> dict:
    """The ledger row of ``outcome``: every LEDGER column from the outcome or the config."""
    values = {**dataclasses.asdict(cfg), **dataclasses.asdict(outcome)}
    return {name: values[name] for name in schema.LEDGER.names}


def _images_partitions(split: str, camera: str) -> dict[str, str]:
    return {"split": split, "camera": camera}


def embedded_images_files(cfg: StageConfig, outcome: SegmentOutcome) -> list[str]:
    """The ``images`` files the embedding stage writes for ``outcome`` (absolute paths); the
    row lists them, so the segment is done only once they are written."""
    return [
        fstore.segment_file(
            cfg.store, schema.IMAGES, outcome.segment, _images_partitions(outcome.split, c)
        )
        for c in outcome.embedded
    ]


def write_embedded_images(
    store: str,
    segment: str,
    split: str,
    camera: str,
    columns: dict,
    letters: list[dict],
    metadata: Mapping[str, str] | None,
) -> str:
    """The embedding stage's part of a segment's row: write the ``images`` letters of one
    embedded camera, then its ``images`` file (last: it is one of the files the row lists, see
    ``embedded_images_files``); return the file's path."""
    write_letters(store, images_letters_name(segment, camera), letters)
    parts = _images_partitions(split, camera)
    return fstore.write_table(store, schema.IMAGES, segment, columns, parts, metadata)


# ------------------------------------------------------------------------------- commit


@dataclass
class _Progress:
    """How far a commit got: whether any file may have been renamed into place."""

    renamed: bool = False


def commit(
    cfg: StageConfig, outcome: SegmentOutcome, tables: list[TableFile], letters: list[dict]
) -> SegmentOutcome:
    """Write the segment's ``tables`` and ``letters``, then its ledger row (see the module
    docstring for the order); never raises for the segment's problem.

    The outcome is ``outcome`` with its files, or, when the schema refuses its rows, the
    segment recorded as failed; or RETRY when the environment failed (or recording the failure
    did).
    """
    progress = _Progress()
    try:
        return _write(cfg, outcome, tables, letters, progress)
    except Exception as exc:  # noqa: BLE001 (one segment's files must not sink the run)
        if is_environmental(exc) or not tables:
            return retry(cfg, outcome, exc, progress.renamed)
        reason = describe(exc)
    # The data's problem (rows the schema refuses): the segment is failed, the reason a letter.
    letters = [
        *letters,
        dead_letter(outcome.source, WHOLE_FILE, "segment", reason, outcome.segment),
    ]
    failed = dataclasses.replace(as_failed(outcome, reason), n_dead_letters=len(letters))
    try:  # ``progress`` carries on: files the first write renamed are the segment's now
        return _write(cfg, failed, [], letters, progress)
    except Exception as exc:  # noqa: BLE001 (as above)
        return retry(cfg, failed, exc, progress.renamed)


def _write(
    cfg: StageConfig,
    outcome: SegmentOutcome,
    tables: list[TableFile],
    letters: list[dict],
    progress: _Progress,
) -> SegmentOutcome:
    """Steps 1 to 4 of the module docstring; raises what failed (staged files discarded)."""
    meta = file_metadata(cfg)

    def stage() -> Iterator[fstore.Staged]:
        for t in tables:
            yield fstore.stage_table(
                cfg.store, t.table, outcome.segment, t.rows, t.partitions, meta
            )

    written = _swap_files(cfg, outcome.segment, stage, letters, progress)
    for camera in schema.CAMERAS:
        clear_letters(cfg.store, images_letters_name(outcome.segment, camera))
    written.update(embedded_images_files(cfg, outcome))
    outcome.files = sorted(fsio.relpath(p, cfg.store) for p in written)
    outcome.finished_at = fsio.utc_now()
    row = ledger_row(cfg, outcome)
    fstore.write_ledger_row(cfg.store, row, metadata={"config": cfg.config_json})
    return outcome


def as_failed(outcome: SegmentOutcome, error: str) -> SegmentOutcome:
    """``outcome`` as a failed segment: nothing of it enters the store, ``error`` says why."""
    return dataclasses.replace(
        outcome, status=FAILED, error=error, n_frames=0, n_objects=0, n_images=0, cameras={},
        embedded=[], record_index=[],
    )  # fmt: skip


def retry(
    cfg: StageConfig, outcome: SegmentOutcome, exc: BaseException, renamed: bool
) -> SegmentOutcome:
    """The outcome of a segment the environment failed: nothing claims it, the next run
    processes it again (its ledger row is removed once any of its files may have changed:
    ``renamed``)."""
    outcome.status = RETRY
    outcome.error = describe(exc)
    if renamed:
        with contextlib.suppress(OSError):
            fstore.remove_ledger_row(cfg.store, outcome.segment)
    log.warning(
        "segment %s: not written, retried by the next run: %s", outcome.segment, outcome.error
    )
    return outcome


# --------------------------------------------------------------------------- a shard's commit


def commit_shard(
    cfg: StageConfig, unit: str, parts: Iterable[SegmentPart | SegmentOutcome]
) -> list[SegmentOutcome]:
    """Write the segments of the motion shard ``unit`` as one file per table, one letters file
    and one ledger file (module docstring); the outcomes in ``parts``' order. ``parts`` come
    one at a time (a generator), and each segment's rows go into the files as it comes, so
    that a shard is never held in memory whole; a RETRY outcome among them (the environment
    failed its read) makes the whole shard RETRY. Never raises for the data's problem."""
    progress = _Progress()
    files: dict[tuple, fstore.StagedFile] = {}
    seen: list[SegmentPart | SegmentOutcome] = []
    error = ""
    meta = file_metadata(cfg)
    try:
        for part in parts:
            seen.append(part)
            if isinstance(part, SegmentOutcome):
                error = error or part.error
            elif not error:
                _conform_part(part)
                for t in part.tables:
                    key = (t.table.name, tuple(sorted(t.partitions.items())))
                    if key not in files:
                        files[key] = fstore.StagedFile(cfg.store, t.table, unit, t.partitions, meta)
                    files[key].write(t.rows)
            if not isinstance(part, SegmentOutcome):
                part.tables = []  # written: only the outcome and letters are kept
        if error:
            raise _ShardRetry(error)
        return _write_shard(cfg, unit, [p for p in seen if isinstance(p, SegmentPart)],
                            list(files.values()), progress)  # fmt: skip
    except Exception as exc:  # noqa: BLE001 (one shard's files must not sink the run)
        for f in files.values():
            f.abort()
        if not isinstance(exc, _ShardRetry) and not is_environmental(exc):
            log.exception("shard %s: unexpected error", unit)
        outcomes = [p if isinstance(p, SegmentOutcome) else p.outcome for p in seen]
        for o in outcomes:
            o.status, o.error = RETRY, o.error or describe(exc)
        if progress.renamed:
            with contextlib.suppress(OSError):
                fsio.remove(fstore.ledger_file(cfg.store, unit))
        log.warning("shard %s: not written, retried by the next run: %s", unit, describe(exc))
        return outcomes


class _ShardRetry(Exception):
    """A segment of the shard could not be read for the environment: nothing is written."""


def _conform_part(part: SegmentPart) -> None:
    """Conform each of the segment's tables (``fstore.conform``) in place; rows the schema
    refuses make the segment failed, the reason one more letter (as ``commit`` does)."""
    try:
        part.tables = [
            TableFile(t.table, fstore.conform(t.table, t.rows, t.partitions)[0], t.partitions)
            for t in part.tables
        ]
    except Exception as exc:
        if is_environmental(exc):
            raise
        reason = describe(exc)
        o = part.outcome
        part.letters.append(dead_letter(o.source, WHOLE_FILE, "segment", reason, o.segment))
        part.outcome = dataclasses.replace(as_failed(o, reason), n_dead_letters=len(part.letters))
        part.tables = []


def _swap_files(
    cfg: StageConfig,
    name: str,
    stage: Callable[[], Iterable[fstore.Staged]],
    letters: list[dict],
    progress: _Progress,
) -> set[str]:
    """Commit the table files ``stage()`` stages and the letters file of ``name`` (a segment or
    a shard) together, then remove ``name``'s table files that commit did not write (a
    partition it no longer has); the paths of the table files written. Raises what failed,
    the staged files discarded; ``progress.renamed`` says whether the commit began."""
    staged: list[fstore.Staged] = []
    try:
        for one in stage():  # one by one: a failure discards those staged before it
            staged.append(one)
        letters_file = stage_letters(cfg.store, name, letters)
        if letters_file is not None:
            staged.append(letters_file)
        progress.renamed = True
        written = set(fstore.commit(staged))
        staged = []
    except Exception:
        fstore.discard(staged)
        raise
    for table in SEGMENT_TABLES:
        for path in fstore.segment_files(cfg.store, table, name):
            if path not in written:
                fsio.remove(path)
    if letters_file is not None:
        written.discard(letters_file.path)
    return written


def _write_shard(
    cfg: StageConfig,
    unit: str,
    parts: list[SegmentPart],
    files: list[fstore.StagedFile],
    progress: _Progress,
) -> list[SegmentOutcome]:
    """Steps 2 to 4 of a shard's commit (module docstring); raises what failed."""
    letters = [d for part in parts for d in part.letters]
    written = _swap_files(cfg, unit, lambda: (f.finish() for f in files), letters, progress)
    for part in parts:
        _leave_other_units(cfg.store, unit, part, written)
    rows = []
    for part in parts:
        o = part.outcome
        o.files = sorted(fsio.relpath(p, cfg.store) for p in written | set(
            embedded_images_files(cfg, o)))  # fmt: skip
        o.finished_at = fsio.utc_now()
        rows.append(ledger_row(cfg, o))
    rows.sort(key=lambda r: r["segment"])
    fstore.write_ledger_rows(cfg.store, unit, rows, metadata={"config": cfg.config_json})
    return [p.outcome for p in parts]


def _leave_other_units(store: str, unit: str, part: SegmentPart, written: set[str]) -> None:
    """Take the segment's rows out of every file its earlier row listed that is not ``unit``'s:
    a file of its own is removed, with its letters and ledger row; another unit's files (it
    was read from another shard) lose its rows, as do that unit's letters and ledger files."""
    if part.before is None:
        return
    segment = part.outcome.segment
    mine = posixpath.basename(fstore.ledger_file(store, unit))
    paths = [fsio.join(store, f) for f in part.before]
    if any(posixpath.basename(p) == mine for p in paths):
        return  # its row is this unit's: the files just written replace it
    others: set[str] = set()
    for path in paths:
        if path in written:
            continue
        if fstore.is_unit_file(path, segment):
            with contextlib.suppress(FileNotFoundError):
                fsio.remove(path)
        else:
            table = _table_of(store, path)
            if table is not None:
                fstore.evict_segments(path, table, {segment})
            others.add(path)
    for path in others:
        fstore.evict_segments(fstore.unit_letters_file(store, path), schema.DEAD_LETTERS, {segment})
        fstore.evict_segments(fstore.unit_ledger_file(store, path), schema.LEDGER, {segment})
    clear_letters(store, segment)
    for camera in schema.CAMERAS:
        clear_letters(store, images_letters_name(segment, camera))
    with contextlib.suppress(FileNotFoundError):
        fsio.remove(fstore.ledger_file(store, segment))


def _table_of(store: str, path: str) -> schema.Table | None:
    """The segment table a store file belongs to, by its first folder."""
    name = fsio.relpath(path, store).split("/", 1)[0]
    return next((t for t in SEGMENT_TABLES if t.name == name), None)
