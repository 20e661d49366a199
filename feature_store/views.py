"""The store's DuckDB views: schema.py's tables described as the views show them, and the SQL.

Each view reads ``DIR/<table>/**/*.parquet`` with hive partitioning (partition values as
strings, never auto-typed) and ``union_by_name``, and selects the schema's columns in the
schema's order, cast to the schema's types; an enumerated column (``objects.type``) shows its
names as a DuckDB ENUM, so ``WHERE type = 'CYCLIST'`` works. A table with no files yet gets a
view over an empty relation of the same columns, so a query on a fresh store returns no rows
instead of an error. A view is a snapshot of which tables had files when it was created: call
``create_views`` again (or reconnect) after the first files of a table are written. Beside the
tables, the view ``columns`` (table_name, column_name, type, unit, frame, description,
nullable, is_partition) describes every column of every table, from schema.py.

``describe_schema()`` turns schema.py (Arrow types) into ``TableInfo`` descriptions. Opening a
connection needs neither pyarrow nor schema.py: ``describe()`` keeps the descriptions in a
small JSON file in the user's cache, keyed by the source of schema.py and this module, so
``drivecast sql`` answers a query without importing pyarrow and numpy (half its run time on
these machines); any change to those files gives a new key, and a missing or unreadable cache
is rebuilt from schema.py. The connections themselves are feature_store.catalog's.
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import duckdb

if TYPE_CHECKING:
    import pyarrow as pa

    from feature_store.schema import Column, Table


PARQUET = ".parquet"
COLUMNS_VIEW = "columns"
_DESCRIBED_BY = ("feature_store.schema", "feature_store.views")


@dataclass(frozen=True)
class ColumnInfo:
    """One column as the views show it: its DuckDB type (an ENUM for enumerated columns)."""

    name: str
    type: str
    unit: str
    frame: str
    description: str
    nullable: bool
    enum: tuple[str, ...]
    partition: bool


@dataclass(frozen=True)
class TableInfo:
    name: str
    description: str
    columns: tuple[ColumnInfo, ...]


# ------------------------------------------------------------------------------ descriptions


def _cache_file() -> str:
    from drivecast.version import source_hash
    from feature_store.fsio import cache_root

    return cache_root(f"views-{source_hash(_DESCRIBED_BY)}.json")


def _decode(data: list[dict]) -> list[TableInfo]:
    return [
        TableInfo(
            t["name"],
            t["description"],
            tuple(ColumnInfo(**{**c, "enum": tuple(c["enum"])}) for c in t["columns"]),
        )
        for t in data
    ]


def describe() -> list[TableInfo]:
    """Every table of schema.py as the views show it, from the cache when it is current."""
    path = _cache_file()
    try:
        with open(path) as f:
            return _decode(json.load(f))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    infos = describe_schema()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump([asdict(t) for t in infos], f)
        os.replace(tmp, path)
    except OSError:
        pass  # no cache: the next run builds the descriptions again
    return infos


def view_names(infos: list[TableInfo]) -> list[str]:
    """The names of every view a connection has: the tables, then ``columns``."""
    return [t.name for t in infos] + [COLUMNS_VIEW]


# ------------------------------------------------------------------- schema.py, described


def tables() -> list[Table]:
    """Every table declared in schema.py, in declaration order (each becomes a view)."""
    from feature_store import schema

    found = {t.name: t for t in vars(schema).values() if isinstance(t, schema.Table)}
    return list(found.values())


@functools.cache
def _arrow_to_duckdb() -> tuple:
    import pyarrow as pa

    return (
        (pa.types.is_boolean, "BOOLEAN"),
        (lambda t: t == pa.int8(), "TINYINT"),
        (lambda t: t == pa.int16(), "SMALLINT"),
        (lambda t: t == pa.int32(), "INTEGER"),
        (lambda t: t == pa.int64(), "BIGINT"),
        (lambda t: t == pa.uint8(), "UTINYINT"),
        (lambda t: t == pa.uint16(), "USMALLINT"),
        (lambda t: t == pa.uint32(), "UINTEGER"),
        (lambda t: t == pa.uint64(), "UBIGINT"),
        (lambda t: t == pa.float32(), "FLOAT"),
        (lambda t: t == pa.float64(), "DOUBLE"),
        (lambda t: pa.types.is_string(t) or pa.types.is_large_string(t), "VARCHAR"),
        (lambda t: pa.types.is_binary(t) or pa.types.is_large_binary(t), "BLOB"),
    )


def arrow_to_duckdb(t: pa.DataType) -> str:
    """The DuckDB type name DuckDB gives an Arrow type (the types schema.py uses)."""
    import pyarrow as pa

    if pa.types.is_fixed_size_list(t):
        return f"{arrow_to_duckdb(t.value_type)}[{t.list_size}]"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"{arrow_to_duckdb(t.value_type)}[]"
    for test, name in _arrow_to_duckdb():
        if test(t):
            return name
    raise TypeError(f"no DuckDB type known for Arrow type {t} (add it to views.py)")


def view_type(column: Column) -> str:
    """A column's type in the views: its Arrow type's DuckDB type, an ENUM for enum columns."""
    return enum_type(column.enum) if column.enum else arrow_to_duckdb(column.type)


def duckdb_types(table: Table) -> dict[str, str]:
    """Each column's DuckDB type name in the view of ``table``."""
    return {c.name: view_type(c) for c in table.columns}


def table_info(table: Table) -> TableInfo:
    """``table`` as the views show it."""
    return TableInfo(
        table.name,
        table.description,
        tuple(
            ColumnInfo(
                c.name,
                view_type(c),
                c.unit,
                c.frame,
                c.description,
                c.nullable,
                c.enum,
                c.name in table.partition_by,
            )
            for c in table.columns
        ),
    )


def describe_schema() -> list[TableInfo]:
    """Every table of schema.py as the views show it (what ``describe`` caches)."""
    return [table_info(t) for t in tables()]


# ------------------------------------------------------------------------------------- SQL


def literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def enum_type(names: tuple[str, ...]) -> str:
    """The DuckDB ENUM type of an enumerated column's names."""
    return "ENUM(" + ", ".join(literal(n) for n in names) + ")"


def table_glob(store_dir: str, table: str) -> str:
    """The glob of every committed file of ``table`` (absolute for a local store): the files
    feature_store.store.table_files lists."""
    root = store_dir if "://" in store_dir else os.path.abspath(store_dir)
    return os.path.join(root, table, "**", "*" + PARQUET)


def source(store_dir: str, table: str) -> str:
    """The ``read_parquet`` of ``table``'s files (hive partitions kept as strings)."""
    return (
        f"read_parquet({literal(table_glob(store_dir, table))}, hive_partitioning = true, "
        "union_by_name = true, hive_types_autocast = false)"
    )


def _select(column: ColumnInfo, present: bool) -> str:
    """The view's expression for ``column`` (NULL when no file holds it)."""
    name = ident(column.name)
    if not present:
        return f"CAST(NULL AS {column.type}) AS {name}"
    if column.enum:
        # The files keep the codes; a code outside the names is an error, never a silent NULL.
        cases = " ".join(f"WHEN {name} = {i} THEN {literal(n)}" for i, n in enumerate(column.enum))
        what = literal(f"{column.name} holds a code with no name in schema.py: ")
        value = (
            f"CASE WHEN {name} IS NULL THEN NULL {cases} "
            f"ELSE error({what} || CAST({name} AS VARCHAR)) END"
        )
        return f"CAST({value} AS {column.type}) AS {name}"
    return f"CAST({name} AS {column.type}) AS {name}"


def view_sql(store_dir: str, table: TableInfo, present: set[str] | None = None) -> str:
    """The ``CREATE OR REPLACE VIEW`` statement of ``table`` over its files in ``store_dir``.

    ``present``: the columns the files hold (None: all of them; an empty set: no files, an
    empty view). A schema column that no file holds yet (files written before the column was
    declared) is NULL in the view rather than an error for every query.
    """
    cols = [_select(c, present is None or c.name in present) for c in table.columns]
    tail = f"FROM {source(store_dir, table.name)}" if present != set() else "LIMIT 0"
    return f"CREATE OR REPLACE VIEW {ident(table.name)} AS SELECT {', '.join(cols)} {tail};"


def columns_view_sql(infos: list[TableInfo]) -> str:
    """The ``columns`` view: one row per column of every table."""
    rows = []
    for t in infos:
        for c in t.columns:
            values = map(literal, (t.name, c.name, c.type, c.unit, c.frame, c.description))
            flags = ("true" if c.nullable else "false", "true" if c.partition else "false")
            rows.append("(" + ", ".join([*values, *flags]) + ")")
    return (
        f"CREATE OR REPLACE VIEW {COLUMNS_VIEW} AS SELECT * FROM (VALUES {', '.join(rows)}) "
        "AS c(table_name, column_name, type, unit, frame, description, nullable, is_partition);"
    )


def create_view(con: duckdb.DuckDBPyConnection, store_dir: str, table: TableInfo) -> None:
    """Create (or replace) the view of ``table`` on ``con`` over the files now in the store."""
    # One bind in the common case (every file has every column); the column check, which
    # reads every file's footer again, only when a file predates a column.
    try:
        con.execute(view_sql(store_dir, table))
        return
    except duckdb.IOException as e:
        if "No files found" not in str(e):
            raise
        con.execute(view_sql(store_dir, table, present=set()))
        return
    except duckdb.BinderException:
        pass
    rows = con.execute(f"DESCRIBE SELECT * FROM {source(store_dir, table.name)}").fetchall()
    con.execute(view_sql(store_dir, table, present={r[0] for r in rows}))


def create_views(
    con: duckdb.DuckDBPyConnection, store_dir: str, infos: list[TableInfo] | None = None
) -> None:
    """Create (or replace) one view per table, and ``columns``, on ``con``."""
    infos = describe() if infos is None else infos
    for t in infos:
        create_view(con, store_dir, t)
    con.execute(columns_view_sql(infos))
