"""The store's DuckDB views as SQL, built from a plain description of schema.py's tables.

feature_store.catalog turns schema.py (Arrow types) into ``TableInfo`` descriptions and owns
the connections the project's code uses. This module needs neither pyarrow nor schema.py at
run time: ``describe()`` keeps the descriptions in a small JSON file in the user's cache,
keyed by the source of schema.py, catalog.py and this module, so ``drivecast sql`` answers a
query without importing pyarrow and numpy (half its run time on these machines); any change
to those files gives a new key, and a missing or unreadable cache is rebuilt from schema.py.

``connect_local`` and ``execute_local`` are ``drivecast sql``'s connection and statement
runner: the views, settings that name paths locked, and nothing that writes into the store
(feature_store.sql_safety).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass

import duckdb

from feature_store.sql_safety import QueryRefused, check_local

__all__ = ["QueryRefused"]

PARQUET = ".parquet"
COLUMNS_VIEW = "columns"
_DESCRIBED_BY = ("feature_store.schema", "feature_store.catalog", "feature_store.views")

# Settings a ``drivecast sql`` session may still change; every other one is locked, above all
# those that name paths (temp_directory, home_directory, secret_directory, profiling_output),
# which could make a write land in the store or make ~ and relative paths mean something other
# than what sql_safety checks.
LOCAL_SETTINGS = (
    "Calendar", "TimeZone", "threads", "worker_threads", "memory_limit", "max_memory",
    "preserve_insertion_order", "default_order", "default_null_order", "null_order",
    "errors_as_json", "explain_output", "integer_division", "binary_as_string",
    "max_expression_depth", "ordered_aggregate_threshold", "enable_optimizer",
    "disabled_optimizers", "pivot_limit", "pivot_filter_threshold", "progress_bar_time",
    "enable_progress_bar", "enable_progress_bar_print", "scalar_subquery_error_on_multiple_rows",
    "order_by_non_integer_literal", "ieee_floating_point_ops", "max_execution_time",
    "late_materialization_max_rows", "parquet_metadata_cache", "schema", "search_path",
    "default_collation",
)  # fmt: skip

# Statements whose rows are their answer (an INSERT's or a COPY's row count is not shown).
ROW_STATEMENTS = frozenset(
    {
        duckdb.StatementType.SELECT,
        duckdb.StatementType.EXPLAIN,
        duckdb.StatementType.CALL,
        duckdb.StatementType.PRAGMA,
        duckdb.StatementType.EXECUTE,
    }
)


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

    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "drivecast", f"views-{source_hash(_DESCRIBED_BY)}.json")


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
    from feature_store import catalog

    infos = catalog.describe_schema()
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


# -------------------------------------------------------------------------- drivecast sql


def connect_local(store_dir: str) -> duckdb.DuckDBPyConnection:
    """A connection for ``drivecast sql``: the views, Python variables never scanned as
    tables, and every setting outside ``LOCAL_SETTINGS`` locked. Run statements on it with
    ``execute_local``."""
    con = duckdb.connect(config={"python_enable_replacements": False})
    try:
        if "://" in store_dir and not store_dir.startswith("file://"):
            from feature_store import fsio  # fsspec only for a store on object storage

            fsio.register(con, store_dir)
        create_views(con, store_dir)
        con.execute("SET allowed_configs = ?", [list(LOCAL_SETTINGS)])
        con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


def statements(con: duckdb.DuckDBPyConnection, sql: str) -> list[duckdb.Statement]:
    """``sql`` split into statements by DuckDB's parser (a syntax error raises duckdb.Error)."""
    return con.extract_statements(sql)


def execute_local(
    con: duckdb.DuckDBPyConnection, statement: duckdb.Statement, store_dir: str
) -> bool:
    """Run one statement of ``statements`` on ``con`` unless it could write inside the store
    (``QueryRefused``); True when it has rows to show (fetch them from ``con``)."""
    check_local(statement, store_dir)
    con.execute(statement.query)
    return statement.type in ROW_STATEMENTS and con.description is not None
