"""The feature store on disk: one Parquet file per segment per table, written atomically.

Layout under a store root ``DIR`` (hive-style partition folders, so DuckDB prunes them)::

    DIR/<table>/<partition_col>=<value>/.../<unit>.parquet   (objects/split=training/S.parquet)
    DIR/embeddings/model_id=<id>/camera=<CAM>/<segment>.parquet   (<CAM>.<region>: a crop's)
    DIR/ledger/<unit>.parquet             one row per segment of the unit, overwritten by its run
    DIR/dead_letters/<name>.parquet       one file per unit, embedding unit or source file

A *unit* is what one file holds: one segment (perception v1 and v2), or one Waymo Motion
dataset shard (``training.tfrecord-00000-of-01000``), whose scenario and follower segments
share one file per table, one ledger file (a row per segment) and one dead-letters file, so
that 100,000 scenarios are ~1,000 files per table rather than 100,000 (pipelines/ledger.py
says how a shard is committed). Every row names its segment; ``segment_files`` finds a
one-segment unit's files by name, and a segment's ledger row lists the files holding it
whatever its unit.

Partition values are percent-encoded in paths (``urllib.parse.quote``), which DuckDB decodes
when it reads the partitions back; plain values such as ``training`` or ``FRONT`` are unchanged.
A segment's file name is ``file_stem(segment)``: the name itself when it is short and plain, else
a bounded, escaped prefix and a hash of the whole name, so that no segment name (300
characters, ``/``, ``..``, unicode) can fail a write or reach outside its folder. The real name
is always in the rows.

Every write goes to ``<file>.tmp-<uuid>`` in the final file's directory and is then renamed over
the final name with ``os.replace``, so a reader sees either the old file or the new one, never a
half-written one, and a crashed run leaves at most temporary files (``cleanup_temp``) that no
``*.parquet`` glob matches. ``stage_table`` + ``commit`` split the two steps, so that a segment's
tables are all written before any is renamed into place: a full disk then leaves the previous
files untouched. A rerun simply rewrites a segment's files.

Paths are plain strings. A local store is handled with ``os`` as described above; a store at a
URL (``s3://bucket/prefix``) goes through feature_store/fsio.py (fsspec), where a staged file is
its bytes in memory and ``commit`` uploads each in one PUT (object stores have no rename; an
upload is seen whole or not at all), so the order of commits (tables, then the ledger row) is
what keeps a killed run resumable, and nothing temporary is ever left in the bucket. The lock
there is a lease object created conditionally (``store_lock``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import posixpath
import re
import socket
import time
import uuid
from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from feature_store import fsio
from feature_store.schema import DEAD_LETTERS, LEDGER, SEGMENT, Table

PARQUET = ".parquet"
TMP_MARK = ".tmp-"
COMPRESSION = "zstd"
# Keys the schema itself puts into every file's key-value metadata (Table.arrow_schema).
RESERVED_METADATA = frozenset({"table", "key"})

Rows = pa.Table | pa.RecordBatch | Mapping[str, Any]  # or a pandas DataFrame


class SchemaError(ValueError):
    """Rows that do not match their table's declared schema; the message names the column."""


# --------------------------------------------------------------------------------------- paths


def _path_part(value: str, what: str) -> str:
    """One path component: percent-encoded, never empty, never a separator."""
    if not isinstance(value, str) or value == "":
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return quote(value, safe="")


def table_dir(store: str, table: Table | str) -> str:
    """The folder holding all files of ``table`` (a Table or its name)."""
    name = table if isinstance(table, str) else table.name
    return fsio.join(store, name)


def partition_dir(store: str, table: Table, partitions: Mapping[str, str] | None = None) -> str:
    """The hive partition folder of ``table`` for ``partitions`` (one value per partition column).

    Raises ValueError unless ``partitions`` names exactly the table's partition columns.
    """
    partitions = dict(partitions or {})
    expected, given = list(table.partition_by), sorted(partitions)
    if sorted(expected) != given:
        raise ValueError(
            f"table {table.name!r} is partitioned by {expected}, got partitions {given}"
        )
    parts = [
        f"{col}={_path_part(partitions[col], f'partition {table.name}.{col}')}"
        for col in table.partition_by
    ]
    return fsio.join(table_dir(store, table), *parts)


# A name kept as it is: short, plain ASCII, not hidden, never mistaken for a temporary file.
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,119}")
_ESCAPED_PREFIX = 64


def file_stem(name: str) -> str:
    """The file name (without ``.parquet``) of a segment or source ``name``, stable across runs.

    A plain name (``[A-Za-z0-9_.-]``, at most 120 characters, not starting with a dot) is kept.
    Any other is its first 64 characters with each but ``[A-Za-z0-9_-]`` replaced by ``_``, then
    ``~`` and 16 hex digits of the sha256 of the whole name: at most 81 characters, one path
    component, and never equal to a kept name (those hold no ``~``).
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a segment or source name must be a non-empty string, got {name!r}")
    if _PLAIN_NAME.fullmatch(name) and TMP_MARK not in name:
        return name
    prefix = re.sub(r"[^A-Za-z0-9_-]", "_", name[:_ESCAPED_PREFIX])  # no dot: never hidden
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:16]
    return f"{prefix}~{digest}"


def segment_file(
    store: str, table: Table, segment: str, partitions: Mapping[str, str] | None = None
) -> str:
    """The path of ``segment``'s file of ``table`` in the partition ``partitions`` (``segment``:
    a segment, or the name of a unit holding several: a shard's)."""
    return fsio.join(partition_dir(store, table, partitions), file_stem(segment) + PARQUET)


def dead_letter_name(name: str) -> str:
    """The dead-letter file stem of a segment or source ``name`` (``file_stem``)."""
    return file_stem(name)


def ledger_file(store: str, segment: str) -> str:
    """The path of ``segment``'s ledger row (or of a unit's rows: ``segment`` its name)."""
    return segment_file(store, LEDGER, segment)


def unit_ledger_file(store: str, path: str) -> str:
    """The ledger file of the unit whose table file (or dead-letters file) is ``path``: the
    same file name under ``ledger/``."""
    return fsio.join(table_dir(store, LEDGER), posixpath.basename(path))


def unit_letters_file(store: str, path: str) -> str:
    """The dead-letters file of the unit whose table file is ``path`` (its file name)."""
    return fsio.join(table_dir(store, DEAD_LETTERS), posixpath.basename(path))


def is_unit_file(path: str, segment: str) -> bool:
    """Whether ``path`` is a file of ``segment``'s own (by its name), not of a unit of several."""
    return posixpath.basename(path) == file_stem(segment) + PARQUET


def table_files(store: str, table: Table | str) -> list[str]:
    """Every committed Parquet file of ``table`` (temporary files excluded), sorted."""
    pattern = fsio.join(fsio.escape(table_dir(store, table)), "**", "*" + PARQUET)
    return fsio.glob(pattern)


def segment_files(store: str, table: Table, segment: str) -> list[str]:
    """Every committed file of ``segment`` in ``table``, across all its partitions.

    The ETL uses it to remove files a rerun no longer writes (say, a partition that moved).
    """
    levels = ["*"] * len(table.partition_by)  # one folder level per partition column
    pattern = fsio.join(fsio.escape(table_dir(store, table)), *levels, file_stem(segment))
    return fsio.glob(pattern + PARQUET)


# ---------------------------------------------------------------------------------- validation


def _compatible(src: pa.DataType, dst: pa.DataType) -> bool:
    """Whether values of ``src`` may be cast to ``dst`` (the cast itself is still checked)."""
    if src == dst or pa.types.is_null(src):
        return True
    if pa.types.is_dictionary(src):
        return _compatible(src.value_type, dst)
    numeric = (pa.types.is_integer, pa.types.is_floating)
    if any(f(src) for f in numeric) and any(f(dst) for f in numeric):
        return True
    for family in (
        (pa.types.is_string, pa.types.is_large_string),
        (pa.types.is_binary, pa.types.is_large_binary, pa.types.is_fixed_size_binary),
    ):
        if any(f(src) for f in family) and any(f(dst) for f in family):
            return True
    lists = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)
    if any(f(src) for f in lists) and any(f(dst) for f in lists):
        return _compatible(src.value_type, dst.value_type)
    return False


def _conform_column(table: Table, name: str, values: Any) -> pa.ChunkedArray:
    """``values`` as the declared type of ``table.name``; SchemaError naming the column if not."""
    col = table.column(name)
    where = f"{table.name}.{name}"
    if isinstance(values, pa.Array | pa.ChunkedArray):
        arr = values
    else:
        try:
            # Inferred, not converted to col.type: pa.array(values, type=...) truncates 1.5 to 1;
            # the checked cast below refuses it.
            arr = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError) as exc:
            raise SchemaError(f"column {where}: not convertible to {col.type}: {exc}") from exc
    if not _compatible(arr.type, col.type):
        raise SchemaError(f"column {where}: expected {col.type}, got {arr.type}")
    if arr.type != col.type:
        try:
            arr = pc.cast(arr, col.type, safe=True)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
            raise SchemaError(
                f"column {where}: cannot cast {arr.type} to {col.type} safely: {exc}"
            ) from exc
    if isinstance(arr, pa.Array):
        arr = pa.chunked_array([arr], type=col.type)
    if not col.nullable and arr.null_count:
        raise SchemaError(f"column {where}: {arr.null_count} null value(s) in a non-null column")
    return arr


def _as_table(rows: Rows, table: Table) -> pa.Table:
    if isinstance(rows, pa.Table):
        return rows
    if isinstance(rows, pa.RecordBatch):
        return pa.Table.from_batches([rows])
    if hasattr(rows, "columns") and hasattr(rows, "to_dict"):  # a pandas DataFrame
        return pa.Table.from_pandas(rows, preserve_index=False)
    if isinstance(rows, Mapping):
        cols = {k: _conform_column(table, k, v) if k in table.names else v for k, v in rows.items()}
        unknown = [k for k in cols if k not in table.names]
        if unknown:
            raise SchemaError(f"table {table.name!r} has no column(s) {unknown}")
        return pa.table(cols)
    raise TypeError(f"rows must be a pyarrow Table/RecordBatch or a dict of columns, got {rows!r}")


def conform(
    table: Table, rows: Rows, partitions: Mapping[str, str] | None = None
) -> tuple[pa.Table, dict[str, str]]:
    """Validate ``rows`` against ``table`` and return (file table, partition values).

    The file table has exactly ``table.file_columns()`` in schema order and types (safe casts
    only: an int may become a float, a float with a fraction may not become an int). Partition
    columns may be given as ``partitions``, as constant columns of ``rows``, or both (then they
    must agree); they are taken out of the file. Raises SchemaError naming the offending column
    for an unknown, missing, mistyped or null-in-non-null column, or a non-constant partition.
    """
    data = _as_table(rows, table)
    unknown = [n for n in data.column_names if n not in table.names]
    if unknown:
        raise SchemaError(f"table {table.name!r} has no column(s) {unknown}")
    missing = [n for n in table.names if n not in data.column_names and n not in table.partition_by]
    if missing:
        raise SchemaError(f"table {table.name!r}: missing column(s) {missing}")
    parts = dict(partitions or {})
    extra = [k for k in parts if k not in table.partition_by]
    if extra:
        raise SchemaError(
            f"table {table.name!r} is partitioned by {list(table.partition_by)}, not by {extra}"
        )
    for col in table.partition_by:
        if col in data.column_names:
            values = _conform_column(table, col, data.column(col)).unique().to_pylist()
            if col in parts:
                values = [v for v in values if v != parts[col]]
                if values:
                    raise SchemaError(
                        f"partition column {table.name}.{col}: rows hold {values}, "
                        f"partition is {parts[col]!r}"
                    )
            elif len(values) == 1:
                parts[col] = values[0]
            else:
                raise SchemaError(
                    f"partition column {table.name}.{col} must be constant in one file, "
                    f"got {sorted(map(str, values))}"
                )
        elif col not in parts:
            raise SchemaError(
                f"table {table.name!r}: partition column {col!r} given neither in rows "
                "nor in partitions"
            )
    columns = [_conform_column(table, c.name, data.column(c.name)) for c in table.file_columns()]
    return pa.Table.from_arrays(columns, schema=table.arrow_schema()), parts


def _metadata(metadata: Mapping[str, Any] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in (metadata or {}).items():
        if key in RESERVED_METADATA:
            raise ValueError(f"metadata key {key!r} is reserved for the schema")
        out[key] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return out


# ---------------------------------------------------------------------------------- writing


def _dictionary_columns(schema: pa.Schema) -> list[str]:
    """Columns worth dictionary-encoding: strings (segment, source, object ids) repeat; floats
    and JPEG bytes do not, and encoding them costs a third of a frames file's write time."""
    return [
        f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)
    ]


@dataclass(frozen=True)
class Staged:
    """A table file written to its temporary name, not yet in place (``commit`` renames it);
    for a remote store, its bytes (``data``), not yet uploaded (``commit`` uploads them)."""

    tmp: str
    path: str
    data: bytes | None = None


def _parquet(sink, schema: pa.Schema, tables: Iterable[pa.Table]) -> None:
    with pq.ParquetWriter(
        sink, schema, compression=COMPRESSION, use_dictionary=_dictionary_columns(schema)
    ) as writer:
        for t in tables:
            writer.write_table(t.replace_schema_metadata(schema.metadata))


def _stage(path: str, schema: pa.Schema, tables: Iterable[pa.Table]) -> Staged:
    """Write ``tables`` (each one row group or more) to a temp file beside ``path`` (remote:
    into memory, uploaded whole by ``commit``)."""
    if fsio.is_remote(path):
        sink = pa.BufferOutputStream()
        _parquet(sink, schema, tables)
        return Staged("", path, sink.getvalue().to_pybytes())
    directory = os.path.dirname(path)
    os.makedirs(directory, exist_ok=True)
    tmp = f"{path}{TMP_MARK}{uuid.uuid4().hex}"
    try:
        with open(tmp, "wb") as sink:
            _parquet(sink, schema, tables)
            sink.flush()
            os.fsync(sink.fileno())
    except BaseException:
        discard([Staged(tmp, path)])
        raise
    return Staged(tmp, path)


def commit(staged: Iterable[Staged]) -> list[str]:
    """Rename staged files into place (``os.replace``: needs no free space), or upload each
    remote one in one PUT; their paths."""
    done = []
    for s in staged:
        if s.data is not None:
            fsio.write_bytes(s.path, s.data)
        else:
            os.replace(s.tmp, s.path)
        done.append(s.path)
    return done


def discard(staged: Iterable[Staged]) -> None:
    """Remove staged files that will not be committed (best effort: a failed removal is left
    to ``cleanup_temp``)."""
    for s in staged:
        if s.data is None:
            with contextlib.suppress(OSError):
                os.remove(s.tmp)


def stage_table(
    store: str,
    table: Table,
    segment: str,
    rows: Rows | Iterable[Rows],
    partitions: Mapping[str, str] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Staged:
    """``write_table``'s first step: validate and write the file under its temporary name."""
    schema = table.arrow_schema(_metadata(metadata))
    if isinstance(rows, pa.Table | pa.RecordBatch | Mapping) or hasattr(rows, "to_dict"):
        chunks: Iterator[Rows] = iter([rows])
    else:
        chunks = iter(rows)
    first = next(chunks, None)
    if first is None:
        first = {c.name: pa.array([], type=c.type) for c in table.file_columns()}
    first_table, parts = conform(table, first, partitions)
    path = segment_file(store, table, segment, parts)

    def conformed() -> Iterator[pa.Table]:
        yield first_table
        for chunk in chunks:
            yield conform(table, chunk, parts)[0]

    return _stage(path, schema, conformed())


# Rows a file written a chunk at a time buffers before it writes them as one row group: ~20 MB
# of objects rows, few enough row groups for DuckDB, however small the chunks (a scenario's).
ROW_GROUP_ROWS = 100_000


class StagedFile:
    """One file of ``table`` (named ``name``, in the partition ``partitions``) staged a chunk at
    a time: ``write`` each chunk (validated as by ``conform``), then ``finish`` gives what
    ``commit`` takes, or ``abort`` leaves nothing. What ``stage_table`` does for rows given at
    once, for a unit whose segments come one after another (a motion shard), so that only
    ``ROW_GROUP_ROWS`` rows of each file are held in memory, not the whole shard's."""

    def __init__(
        self,
        store: str,
        table: Table,
        name: str,
        partitions: Mapping[str, str],
        metadata: Mapping[str, Any] | None = None,
    ):
        self.table, self.partitions = table, dict(partitions)
        self.schema = table.arrow_schema(_metadata(metadata))
        self.path = segment_file(store, table, name, self.partitions)
        self._buffer: list[pa.Table] = []
        self._rows = 0
        if fsio.is_remote(self.path):
            self.tmp, self._sink = "", pa.BufferOutputStream()
        else:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            self.tmp = f"{self.path}{TMP_MARK}{uuid.uuid4().hex}"
            self._sink = open(self.tmp, "wb")  # noqa: SIM115 (closed by finish or abort)
        self._writer = pq.ParquetWriter(
            self._sink,
            self.schema,
            compression=COMPRESSION,
            use_dictionary=_dictionary_columns(self.schema),
        )

    def write(self, rows: Rows) -> None:
        t = conform(self.table, rows, self.partitions)[0]
        self._buffer.append(t)
        self._rows += t.num_rows
        if self._rows >= ROW_GROUP_ROWS:
            self._flush()

    def _flush(self) -> None:
        if self._rows:
            rows = pa.concat_tables(self._buffer).replace_schema_metadata(self.schema.metadata)
            self._writer.write_table(rows, row_group_size=max(self._rows, 1))
        self._buffer, self._rows = [], 0

    def finish(self) -> Staged:
        try:
            self._flush()
            self._writer.close()
            if not self.tmp:
                return Staged("", self.path, self._sink.getvalue().to_pybytes())
            self._sink.flush()
            os.fsync(self._sink.fileno())
            self._sink.close()
        except BaseException:
            self.abort()
            raise
        return Staged(self.tmp, self.path)

    def abort(self) -> None:
        """Close and remove what was written (best effort, as ``discard``)."""
        for close in (self._writer.close, self._sink.close):
            with contextlib.suppress(Exception):
                close()
        if self.tmp:
            with contextlib.suppress(OSError):
                os.remove(self.tmp)


def write_table(
    store: str,
    table: Table,
    segment: str,
    rows: Rows | Iterable[Rows],
    partitions: Mapping[str, str] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> str:
    """Write ``segment``'s rows of ``table`` as one Parquet file, atomically; return its path.

    ``rows`` is a pyarrow Table or RecordBatch, a dict of columns, a pandas DataFrame, or an
    iterable of those
    (streamed one chunk at a time, e.g. image batches); zero rows write an empty file, which
    still records that the segment was processed. Columns are validated and cast as in
    ``conform``; partition values come from ``partitions`` or from constant columns of the
    first chunk, and every later chunk must agree. ``metadata`` (e.g. the resolved config and
    code version) goes into the file's key-value metadata, non-strings JSON-encoded, beside the
    schema's own field metadata (descriptions, units, frames).
    """
    staged = stage_table(store, table, segment, rows, partitions, metadata)
    try:
        return commit([staged])[0]
    except BaseException:
        discard([staged])
        raise


def cleanup_temp(store: str, older_than_s: float | None = None) -> list[str]:
    """Remove temporary files left by crashed writes; return the paths removed.

    With ``older_than_s`` only files not modified for that long are removed, so a cleanup may
    run beside live writers; without it, call it only when no writer is running.
    """
    if fsio.is_remote(store):
        return []  # nothing temporary is ever uploaded
    removed = []
    now = time.time()
    pattern = os.path.join(fsio.escape(store), "**", f"*{PARQUET}{TMP_MARK}*")
    for path in fsio.glob(pattern):
        try:
            if older_than_s is not None and now - os.path.getmtime(path) < older_than_s:
                continue
            os.remove(path)
            removed.append(path)
        except FileNotFoundError:
            continue
    return sorted(removed)


def read_metadata(path: str) -> dict[str, str]:
    """A store file's key-value metadata (table, key, and what the writer added), decoded."""
    if fsio.is_remote(path):
        with fsio.open_file(path) as f:
            meta = pq.read_schema(f).metadata or {}
    else:
        meta = pq.read_schema(path).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items() if not k.startswith(b"ARROW:")}


# ------------------------------------------------------------------------------------ ledger


def write_ledger_row(
    store: str, row: Mapping[str, Any], metadata: Mapping[str, Any] | None = None
) -> str:
    """Write (overwrite) the one ledger row of ``row["segment"]``; return the file's path.

    ``row`` holds one value per LEDGER column. The ETL writes it last, after the segment's
    table files are committed, so an ``ok`` row means those files are complete.
    """
    if "segment" not in row:
        raise SchemaError("ledger row: missing column ['segment']")
    columns = {k: [v] for k, v in row.items()}
    return write_table(store, LEDGER, row["segment"], columns, metadata=metadata)


def write_ledger_rows(
    store: str, unit: str, rows: list[Mapping[str, Any]], metadata: Mapping[str, Any] | None = None
) -> str:
    """Write (overwrite) the ledger file of ``unit``: one row per segment of it (a shard's
    scenarios and followers), each holding one value per LEDGER column; the file's path."""
    columns = {name: [r[name] for r in rows] for name in LEDGER.names}
    return write_table(store, LEDGER, unit, columns, metadata=metadata)


def _rows_of(store: str, segment: str, files: list[str]) -> list[tuple[str, dict[str, Any]]]:
    """(file, row) for each of ``segment``'s rows in the ledger ``files``; an unreadable file
    is left out (as ``read_ledger`` does)."""
    filesystem, paths = fsio.arrow(files)
    schema, wanted = LEDGER.arrow_schema(), ds.field(SEGMENT.name) == segment
    rows = ds.dataset(paths, format="parquet", schema=schema, filesystem=filesystem)
    out = []
    for fragment, path in zip(rows.get_fragments(), files, strict=True):
        try:
            found = fragment.to_table(schema=schema, filter=wanted)
        except (OSError, pa.ArrowException):
            continue
        out.extend((path, r) for r in found.to_pylist())
    return out


def segment_row(store: str, segment: str) -> dict[str, Any] | None:
    """``segment``'s ledger row (None: it has none), read from its own file or, for a segment
    of a unit of several (a motion shard), filtered out of the ledger files."""
    own = ledger_file(store, segment)
    files = [own] if fsio.exists(own) else table_files(store, LEDGER)
    if not files:
        return None
    filesystem, paths = fsio.arrow(files)
    schema, wanted = LEDGER.arrow_schema(), ds.field(SEGMENT.name) == segment
    try:  # one scan of every file (threaded), else file by file past an unreadable one
        rows = ds.dataset(paths, format="parquet", schema=schema, filesystem=filesystem)
        found = rows.to_table(filter=wanted).to_pylist()
    except (OSError, pa.ArrowException):
        found = [row for _, row in _rows_of(store, segment, files)]
    return found[-1] if found else None


def remove_ledger_row(store: str, segment: str) -> bool:
    """Remove ``segment``'s ledger row (it becomes pending); whether there was one. A row in
    the ledger file of a unit of several segments is taken out of it (the file rewritten)."""
    try:
        fsio.remove(ledger_file(store, segment))
        return True
    except FileNotFoundError:
        pass
    holders = {path for path, _ in _rows_of(store, segment, table_files(store, LEDGER))}
    for path in sorted(holders):
        evict_segments(path, LEDGER, {segment})
    return bool(holders)


def evict_segments(path: str, table: Table, segments: Collection[str]) -> bool:
    """Rewrite the file ``path`` of ``table`` without the rows of ``segments`` (atomically, its
    metadata kept; removed when no row is left); whether it held any. A segment that moves
    from one unit to another (a scenario now read from another shard) leaves the old one so."""
    try:
        data = fsio.read_table(path)
    except FileNotFoundError:
        return False
    keep = pc.invert(pc.is_in(data.column(SEGMENT.name), pa.array(sorted(segments), pa.string())))
    kept = data.filter(keep)
    if kept.num_rows == data.num_rows:
        return False
    if kept.num_rows == 0:
        with contextlib.suppress(FileNotFoundError):
            fsio.remove(path)
        return True
    meta = {k: v for k, v in read_metadata(path).items() if k not in RESERVED_METADATA}
    schema = table.arrow_schema(meta)
    staged = _stage(path, schema, [kept.select(schema.names).cast(schema)])
    try:
        commit([staged])
    except BaseException:
        discard([staged])
        raise
    return True


def read_ledger(store: str) -> dict[str, dict[str, Any]]:
    """Every segment's ledger row, keyed by segment (empty for a fresh store).

    Columns an older file lacks are None. A ledger file that cannot be read (damaged by hand,
    say) is left out, so its segment is pending again rather than the whole store unreadable.
    """
    files = table_files(store, LEDGER)
    if not files:
        return {}
    schema = LEDGER.arrow_schema()
    filesystem, files = fsio.arrow(files)
    try:
        rows = ds.dataset(files, format="parquet", schema=schema, filesystem=filesystem)
        rows = rows.to_table().to_pylist()
    except (OSError, pa.ArrowException):
        rows = []
        for path in files:
            try:
                one = ds.dataset(path, format="parquet", schema=schema, filesystem=filesystem)
                one = one.to_table()
            except (OSError, pa.ArrowException):
                continue
            rows.extend(one.to_pylist())
    return {r["segment"]: r for r in rows}


# ------------------------------------------------------------------------------------ lock


class StoreBusy(RuntimeError):
    """Another writer (an ETL run, a trainer filling embeddings) holds the store."""


LEASE = ".etl.lock"


@contextlib.contextmanager
def store_lock(store: str):
    """One writer per store at a time: the ETL's plan, temp-file cleanup and ledger assume it,
    and the trainer's embedding writes take it too. On object storage, a lease object."""
    if fsio.is_remote(store):
        with _lease(store):
            yield
        return
    os.makedirs(store, exist_ok=True)
    with open(os.path.join(store, ".etl.lock"), "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise StoreBusy(f"another drivecast etl (or a trainer) is writing {store}") from exc
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _lease_owner() -> dict[str, Any]:
    return {"host": socket.gethostname(), "pid": os.getpid(), "since": time.time()}


def _dead_here(owner: dict[str, Any]) -> bool:
    """Whether the lease's writer was a process of this host that no longer runs."""
    if owner.get("host") != socket.gethostname():
        return False
    try:
        os.kill(int(owner["pid"]), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, KeyError, TypeError, ValueError):
        return False
    return False


@contextlib.contextmanager
def _lease(store: str):
    """The lock of a remote store: ``.etl.lock`` created only where none exists (S3's
    conditional PUT), removed on exit. A lease left by a killed writer of this host is taken
    over; one of another host is StoreBusy naming the object to delete once no writer runs."""
    path = fsio.join(store, LEASE)
    mine = json.dumps(_lease_owner()).encode()
    for _ in range(2):
        try:
            fsio.write_bytes(path, mine, exclusive=True)
            break
        except FileExistsError:
            try:
                owner = json.loads(fsio.read_bytes(path))
            except (FileNotFoundError, ValueError):
                continue  # released (or unreadable) meanwhile: try once more
            if not _dead_here(owner):
                raise StoreBusy(
                    f"another drivecast etl (or a trainer) is writing {store} (lease {path}: "
                    f"{owner.get('host')} pid {owner.get('pid')}; delete it if none runs)"
                ) from None
            with contextlib.suppress(FileNotFoundError):
                fsio.remove(path)
    else:
        raise StoreBusy(f"could not take the lease {path} of {store}")
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            if fsio.read_bytes(path) == mine:
                fsio.remove(path)
