"""A DuckDB catalog over a store: one view per table of schema.py, and SQL queries on them.

Each view reads ``DIR/<table>/**/*.parquet`` with hive partitioning (partition values as
strings, never auto-typed) and ``union_by_name``, and selects the schema's columns in the
schema's order, cast to the schema's types; an enumerated column (``objects.type``) shows its
names as a DuckDB ENUM, so ``WHERE type = 'CYCLIST'`` works. A table with no files yet gets a
view over an empty relation of the same columns, so a query on a fresh store returns no rows
instead of an error. A view is a snapshot of which tables had files when it was created: call
``create_views`` again (or reconnect) after the first files of a table are written.

Beside the tables, the view ``columns`` (table_name, column_name, type, unit, frame,
description, nullable, is_partition) describes every column of every table, from schema.py.
The SQL itself is built in feature_store.views, from ``describe_schema()``.

Three kinds of connection:

- ``connect``: the views, nothing else (the project's own code);
- ``connect_local`` (feature_store.views): for ``drivecast sql``; settings that name paths are
  locked, and ``execute_local`` refuses any statement that could write inside the store
  (feature_store.sql_safety);
- ``connect_sandboxed``: for queries over HTTP; reads nothing outside the store, writes
  nothing, loads no extension, changes no setting (``execute_sandboxed`` runs queries only and
  raises ``QueryRefused`` for the rest).

This module does not import feature_store.store: that pulls in pyarrow.dataset and pandas;
the two agree on the layout by test.
"""

from __future__ import annotations

import os

import duckdb
import pyarrow as pa

from feature_store import fsio, schema, views
from feature_store.schema import Column, Table
from feature_store.sql_safety import QueryRefused, check_sandboxed
from feature_store.views import (
    COLUMNS_VIEW,
    connect_local,
    execute_local,
    statements,
)

__all__ = ["COLUMNS_VIEW", "QueryRefused", "connect_local", "execute_local", "statements"]

SANDBOX_MEMORY_LIMIT = "2GB"


def tables() -> list[Table]:
    """Every table declared in schema.py, in declaration order (each becomes a view)."""
    found = {t.name: t for t in vars(schema).values() if isinstance(t, Table)}
    return list(found.values())


def view_names() -> list[str]:
    """The names of every view a connection has: the tables, then ``columns``."""
    return views.view_names(describe_schema())


_ARROW_TO_DUCKDB = (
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
    if pa.types.is_fixed_size_list(t):
        return f"{arrow_to_duckdb(t.value_type)}[{t.list_size}]"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"{arrow_to_duckdb(t.value_type)}[]"
    for test, name in _ARROW_TO_DUCKDB:
        if test(t):
            return name
    raise TypeError(f"no DuckDB type known for Arrow type {t} (add it to catalog.py)")


def view_type(column: Column) -> str:
    """A column's type in the views: its Arrow type's DuckDB type, an ENUM for enum columns."""
    return views.enum_type(column.enum) if column.enum else arrow_to_duckdb(column.type)


def duckdb_types(table: Table) -> dict[str, str]:
    """Each column's DuckDB type name in the view of ``table``."""
    return {c.name: view_type(c) for c in table.columns}


def table_info(table: Table) -> views.TableInfo:
    """``table`` as the views show it."""
    return views.TableInfo(
        table.name,
        table.description,
        tuple(
            views.ColumnInfo(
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


def describe_schema() -> list[views.TableInfo]:
    """Every table of schema.py as the views show it (what feature_store.views caches)."""
    return [table_info(t) for t in tables()]


def table_glob(store_dir: str, table: Table) -> str:
    """The glob of every committed file of ``table`` (absolute, for a local store)."""
    return views.table_glob(store_dir, table.name)


def view_sql(store_dir: str, table: Table, present: set[str] | None = None) -> str:
    """The ``CREATE OR REPLACE VIEW`` statement of ``table`` (feature_store.views.view_sql)."""
    return views.view_sql(store_dir, table_info(table), present)


def columns_view_sql() -> str:
    """The ``columns`` view: one row per column of every table of schema.py."""
    return views.columns_view_sql(describe_schema())


def create_views(con: duckdb.DuckDBPyConnection, store_dir: str) -> None:
    """Create (or replace) one view per table of schema.py, and ``columns``, on ``con``."""
    views.create_views(con, store_dir, describe_schema())


def init_sql(store_dir: str) -> str:
    """Statements creating every view over the files now in ``store_dir``, one per line."""
    con = duckdb.connect()
    try:
        create_views(con, store_dir)
        found = dict(
            con.execute("SELECT view_name, sql FROM duckdb_views() WHERE NOT internal").fetchall()
        )
    finally:
        con.close()
    return "\n".join(found[name] for name in view_names()) + "\n"


def connect(store_dir: str, database: str = ":memory:") -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the store's views (``frames``, ``objects``, ``images``, ...)."""
    con = duckdb.connect(database)
    try:
        fsio.register(con, store_dir)  # a store on object storage: read through fsspec
        create_views(con, store_dir)
    except BaseException:
        con.close()
        raise
    return con


def execute(con: duckdb.DuckDBPyConnection, sql: str) -> pa.Table:
    """Run ``sql`` (one or more statements) and return the last statement's result.

    A statement without a result set (e.g. CREATE) gives an empty table.
    """
    rel = con.sql(sql)
    if rel is None:
        return pa.table({})
    return rel.to_arrow_table()


def query(store_dir: str, sql: str) -> pa.Table:
    """Run ``sql`` against the store's views on a fresh in-memory connection."""
    with connect(store_dir) as con:
        return execute(con, sql)


# ---------------------------------------------------------------------- queries over HTTP


def connect_sandboxed(store_dir: str, timeout_s: float | None = None) -> duckdb.DuckDBPyConnection:
    """A connection for queries over HTTP: the store's views and nothing else.

    DuckDB itself refuses any file outside the store (``enable_external_access = false``,
    the store the only allowed directory, symlinks out of it refused), extension installs
    and loads, Python-variable scans, and any change of setting (``lock_configuration``).
    Because DuckDB's allowed directory permits writes too, statements must go through
    ``execute_sandboxed``, which runs queries only. ``timeout_s``: DuckDB stops any query
    running longer (``max_execution_time``, locked with the rest; an ``InterruptException``,
    or an ``OSError`` saying INTERRUPT while rows stream).
    """
    if fsio.is_remote(store_dir):
        # DuckDB's sandbox (no external access) would refuse the fsspec filesystem too.
        raise QueryRefused(
            f"SQL over HTTP needs a local store; {store_dir} is on object storage (use "
            "drivecast sql --store there)"
        )
    root = os.path.realpath(store_dir)
    con = duckdb.connect(
        config={
            "python_enable_replacements": False,
            "autoinstall_known_extensions": False,
            "autoload_known_extensions": False,
            "allow_community_extensions": False,
            "memory_limit": SANDBOX_MEMORY_LIMIT,
            **({"max_execution_time": max(1, round(timeout_s * 1000))} if timeout_s else {}),
        }
    )
    try:
        con.execute("SET allowed_directories = ?", [[root + os.sep]])
        con.execute("SET enable_external_access = false")
        con.execute("SET enable_progress_bar = false")  # a server's stderr is no terminal
        create_views(con, root)
        con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


def _rows(rel: duckdb.DuckDBPyRelation, max_rows: int | None) -> pa.Table:
    """A query's rows as Arrow, streamed and stopped after ``max_rows`` when given."""
    if max_rows is None:
        return rel.to_arrow_table()
    reader = rel.to_arrow_reader(max(1, min(max_rows, 10_000)))
    batches, n = [], 0
    try:
        for batch in reader:
            if n >= max_rows:
                break
            batches.append(batch)
            n += batch.num_rows
    finally:
        reader.close()
    return pa.Table.from_batches(batches, schema=reader.schema).slice(0, max_rows)


def execute_sandboxed(
    con: duckdb.DuckDBPyConnection, sql: str, max_rows: int | None = None
) -> pa.Table:
    """Run the queries of ``sql`` on a ``connect_sandboxed`` connection; the last one's rows
    (at most ``max_rows``: ask for one more to know whether there are more).

    Raises ``QueryRefused`` (one line) for any statement that is not a query, and for a query
    DuckDB refuses (a file outside the store); other DuckDB errors (syntax, unknown column)
    propagate as ``duckdb.Error``. Every statement is checked before the first one runs.
    """
    parsed = statements(con, sql)
    for statement in parsed:
        check_sandboxed(statement)
    result = pa.table({})
    for statement in parsed:
        try:
            rel = con.sql(statement.query)
            result = _rows(rel, max_rows) if rel is not None else pa.table({})
        except duckdb.PermissionException as e:
            raise QueryRefused(f"refused: only the store's files can be read here ({e})") from e
    return result
