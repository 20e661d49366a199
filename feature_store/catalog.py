"""Every DuckDB connection to a store, each with the store's views (feature_store.views).

Three kinds of connection:

- ``connect``: the views, nothing else (the project's own code; ``query`` and ``execute``);
- ``connect_local``: for ``drivecast sql``; settings that name paths are locked, and
  ``execute_local`` refuses any statement that could write inside the store
  (feature_store.sql_safety);
- ``connect_sandboxed``: for queries over HTTP; reads nothing outside the store, writes
  nothing, loads no extension, changes no setting (``execute_sandboxed`` runs queries only and
  raises ``QueryRefused`` for the rest).

Opening a connection imports neither pyarrow nor schema.py (``drivecast sql``'s start-up):
pyarrow is imported by the functions that return Arrow tables. This module does not import
feature_store.store, which pulls in pyarrow.dataset and pandas; the two agree on the layout by
test.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import duckdb

from feature_store import fsio, views
from feature_store.sql_safety import QueryRefused, check_local, check_sandboxed

if TYPE_CHECKING:
    import pyarrow as pa

SANDBOX_MEMORY_LIMIT = "2GB"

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


def init_sql(store_dir: str) -> str:
    """Statements creating every view over the files now in ``store_dir``, one per line."""
    con = duckdb.connect()
    try:
        views.create_views(con, store_dir, views.describe_schema())
        found = dict(
            con.execute("SELECT view_name, sql FROM duckdb_views() WHERE NOT internal").fetchall()
        )
    finally:
        con.close()
    return "\n".join(found[name] for name in views.view_names(views.describe())) + "\n"


def connect(store_dir: str, database: str = ":memory:") -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the store's views (``frames``, ``objects``, ``images``, ...)."""
    con = duckdb.connect(database)
    try:
        fsio.register(con, store_dir)  # a store on object storage: read through fsspec
        views.create_views(con, store_dir, views.describe_schema())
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
        import pyarrow as pa

        return pa.table({})
    return rel.to_arrow_table()


def query(store_dir: str, sql: str) -> pa.Table:
    """Run ``sql`` against the store's views on a fresh in-memory connection."""
    with connect(store_dir) as con:
        return execute(con, sql)


# ---------------------------------------------------------------------- queries over HTTP


def connect_sandboxed(
    store_dir: str, timeout_s: float | None = None, memory_limit: str = SANDBOX_MEMORY_LIMIT,
    threads: int | None = None,
) -> duckdb.DuckDBPyConnection:  # fmt: skip
    """A connection for queries over HTTP: the store's views and nothing else.

    DuckDB itself refuses any file outside the store (``enable_external_access = false``,
    the store the only allowed directory, symlinks out of it refused), extension installs
    and loads, Python-variable scans, and any change of setting (``lock_configuration``).
    Nothing spills to disk (no temp directory, ``max_temp_directory_size`` 0): a query needing
    more than ``memory_limit`` fails. Because DuckDB's allowed directory permits writes too,
    statements must go through ``execute_sandboxed``, which runs queries only. ``timeout_s``:
    DuckDB stops any query running longer (``max_execution_time``, locked with the rest; an
    ``InterruptException``, or an ``OSError`` saying INTERRUPT while rows stream), though not
    inside one long scalar call (``repeat`` of a huge count): a server needing a hard bound
    runs the connection in a process it can end (serving/sql_pool.py).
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
            "memory_limit": memory_limit,
            "temp_directory": "",
            "max_temp_directory_size": "0B",
            **({"threads": threads} if threads else {}),
            **({"max_execution_time": max(1, round(timeout_s * 1000))} if timeout_s else {}),
        }
    )
    try:
        con.execute("SET allowed_directories = ?", [[root + os.sep]])
        con.execute("SET enable_external_access = false")
        con.execute("SET enable_progress_bar = false")  # a server's stderr is no terminal
        views.create_views(con, root, views.describe_schema())
        con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


def _rows(
    rel: duckdb.DuckDBPyRelation, max_rows: int | None, max_bytes: int | None = None
) -> pa.Table:
    """A query's rows as Arrow, streamed and stopped after ``max_rows`` when given, and after
    the rows whose Arrow data first passes ``max_bytes`` (the table then holds those rows: one
    more than fit, so the caller can tell that not all did)."""
    import pyarrow as pa

    if max_rows is None and max_bytes is None:
        return rel.to_arrow_table()
    # Small batches under a byte cap: a batch is materialised whole before it can be measured.
    size = 100 if max_bytes is not None else 10_000
    reader = rel.to_arrow_reader(max(1, min(max_rows or size, size)))
    batches, n, nbytes = [], 0, 0
    try:
        for batch in reader:
            if (max_rows is not None and n >= max_rows) or (
                max_bytes is not None and nbytes > max_bytes
            ):
                break
            if max_bytes is not None and nbytes + batch.nbytes > max_bytes:
                batch = batch.slice(0, _rows_within(batch, max_bytes - nbytes) + 1)
            batches.append(batch)
            n += batch.num_rows
            nbytes += batch.nbytes
    finally:
        reader.close()
    table = pa.Table.from_batches(batches, schema=reader.schema)
    return table.slice(0, max_rows) if max_rows is not None else table


def _rows_within(batch: pa.RecordBatch, budget: int) -> int:
    """How many of ``batch``'s first rows take at most ``budget`` bytes (bisection)."""
    lo, hi = 0, batch.num_rows
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if batch.slice(0, mid).nbytes <= budget:
            lo = mid
        else:
            hi = mid - 1
    return lo


def execute_sandboxed(
    con: duckdb.DuckDBPyConnection, sql: str, max_rows: int | None = None,
    max_bytes: int | None = None,
) -> pa.Table:  # fmt: skip
    """Run the queries of ``sql`` on a ``connect_sandboxed`` connection; the last one's rows
    (at most ``max_rows``: ask for one more to know whether there are more; and the rows whose
    Arrow data first passes ``max_bytes``, see ``_rows``).

    Raises ``QueryRefused`` (one line) for any statement that is not a query, and for a query
    DuckDB refuses (a file outside the store); other DuckDB errors (syntax, unknown column)
    propagate as ``duckdb.Error``. Every statement is checked before the first one runs.
    """
    import pyarrow as pa

    parsed = statements(con, sql)
    for statement in parsed:
        check_sandboxed(statement)
    result = pa.table({})
    for statement in parsed:
        try:
            rel = con.sql(statement.query)
            result = _rows(rel, max_rows, max_bytes) if rel is not None else pa.table({})
        except duckdb.PermissionException as e:
            raise QueryRefused(f"refused: only the store's files can be read here ({e})") from e
    return result


# -------------------------------------------------------------------------- drivecast sql


def connect_local(store_dir: str) -> duckdb.DuckDBPyConnection:
    """A connection for ``drivecast sql``: the views, Python variables never scanned as
    tables, and every setting outside ``LOCAL_SETTINGS`` locked. Run statements on it with
    ``execute_local``."""
    con = duckdb.connect(config={"python_enable_replacements": False})
    try:
        if "://" in store_dir and not store_dir.startswith("file://"):
            fsio.register(con, store_dir)  # a store on object storage: read through fsspec
        views.create_views(con, store_dir)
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
