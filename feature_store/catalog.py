"""A DuckDB catalog over a store: one view per table of schema.py, and SQL queries on them.

Each view reads ``DIR/<table>/**/*.parquet`` with hive partitioning (partition values as
strings, never auto-typed) and ``union_by_name``, and selects the schema's columns in the
schema's order, cast to the schema's types. A table with no files yet gets a view over an
empty relation of the same columns, so a query on a fresh store returns no rows instead of an
error. A view is a snapshot of which tables had files when it was created: call
``create_views`` again (or reconnect) after the first files of a table are written.
"""

from __future__ import annotations

import functools
import os

import duckdb
import pyarrow as pa

from feature_store import schema, store
from feature_store.schema import Table


def tables() -> list[Table]:
    """Every table declared in schema.py, in declaration order (each becomes a view)."""
    found = {t.name: t for t in vars(schema).values() if isinstance(t, Table)}
    return list(found.values())


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


@functools.cache
def duckdb_types(table: Table) -> dict[str, str]:
    """Each column's DuckDB type name, as DuckDB itself maps the column's Arrow type."""
    empty = pa.schema([c.field() for c in table.columns]).empty_table()
    with duckdb.connect() as con:
        rel = con.from_arrow(empty)
        return {name: str(t) for name, t in zip(rel.columns, rel.types, strict=True)}


def _source(store_dir: str, table: Table) -> str:
    # Absolute, so the view still resolves from another working directory or database file.
    root = store_dir if "://" in store_dir else os.path.abspath(store_dir)
    pattern = store.table_dir(root, table) + "/**/*" + store.PARQUET
    return (
        f"read_parquet({_literal(pattern)}, hive_partitioning = true, "
        "union_by_name = true, hive_types_autocast = false)"
    )


def view_sql(store_dir: str, table: Table) -> str:
    """The ``CREATE OR REPLACE VIEW`` statement of ``table`` over the files now in ``store_dir``.

    A schema column that no file holds yet (files written before the column was declared) is
    NULL in the view rather than an error for every query.
    """
    types = duckdb_types(table)
    present: set[str] = set()
    if store.table_files(store_dir, table):
        source = _source(store_dir, table)
        with duckdb.connect() as con:
            present = {r[0] for r in con.sql(f"DESCRIBE SELECT * FROM {source}").fetchall()}
    cols = [
        f"CAST({_ident(n) if n in present else 'NULL'} AS {types[n]}) AS {_ident(n)}"
        for n in table.names
    ]
    tail = f"FROM {_source(store_dir, table)}" if present else "LIMIT 0"
    return f"CREATE OR REPLACE VIEW {_ident(table.name)} AS SELECT {', '.join(cols)} {tail};"


def init_sql(store_dir: str) -> str:
    """All views' statements, one per line (the init file of an interactive ``duckdb``)."""
    return "\n".join(view_sql(store_dir, t) for t in tables()) + "\n"


def create_views(con: duckdb.DuckDBPyConnection, store_dir: str) -> None:
    """Create (or replace) one view per table of schema.py on ``con``."""
    for t in tables():
        con.execute(view_sql(store_dir, t))


def connect(store_dir: str, database: str = ":memory:") -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the store's views (``frames``, ``objects``, ``images``, ...)."""
    con = duckdb.connect(database)
    try:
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
