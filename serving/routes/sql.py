"""``/sql``: read-only SQL over the store's views, for people (a page) and scripts (JSON, CSV).

    GET /sql                          the query box, examples and the ``columns`` view as help
    GET /sql?q=QUERY                  the page with the result as a table
    GET /sql?q=QUERY&format=json      {"columns": [{"name", "type"}], "rows": [{...}],
                                       "truncated": bool, "max_rows": N}
    GET /sql?q=QUERY&format=csv       the rows as CSV (header ``x-drivecast-truncated``)

Each request gets its own sandboxed connection (feature_store.catalog.connect_sandboxed): it
reads only the store's files and writes nothing, and ``execute_sandboxed`` runs queries only.
A refused statement (``COPY ... TO``, ``ATTACH``, ``INSTALL``, ``SET``, ``read_text`` of a file
outside the store, ...), a query error or a query stopped by the timeout is a 400 whose message
is one line. At most ``Settings.sql_max_rows`` rows are answered; queries run
``MAX_CONCURRENT`` at a time (each may use DuckDB's sandbox memory limit).
"""

from __future__ import annotations

import threading
from typing import Annotated, Literal

import duckdb
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from feature_store import catalog, views
from feature_store.sql_format import Result, format_csv
from feature_store.sql_safety import QueryRefused
from serving.deps import StateDep
from serving.html import page, sql_href
from serving.sql_results import json_rows, result_of

router = APIRouter(include_in_schema=False)
MAX_CONCURRENT = 2
_running = threading.BoundedSemaphore(MAX_CONCURRENT)
EXAMPLES = (
    ("frames by split", "SELECT split, count(*) AS frames, count(DISTINCT segment) AS segments "
     "FROM frames GROUP BY 1 ORDER BY 1"),
    ("mean speed and front-car share by time of day",
     "SELECT time_of_day, round(avg(speed_long_mps), 2) AS speed_mps, "
     "round(avg(front_found::INT), 2) AS with_front FROM frames GROUP BY 1 ORDER BY 1"),
    ("labels by type", "SELECT type, count(*) AS labels FROM objects GROUP BY 1 ORDER BY 2 DESC"),
    ("the frames table's columns", "SELECT column_name, type, unit, frame, description "
     "FROM columns WHERE table_name = 'frames'"),
)  # fmt: skip


class QueryFailed(Exception):
    """A query that gives no rows: refused, wrong, or stopped; the message is one line."""

    status = 400


class Busy(QueryFailed):
    """Every query slot stayed taken for the timeout."""

    status = 503


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def run_query(store: str, sql: str, max_rows: int, timeout_s: float) -> tuple[Result, bool]:
    """(the rows of ``sql``'s last statement, at most ``max_rows``; whether there were more).
    Raises QueryFailed."""
    if not _running.acquire(timeout=timeout_s):
        raise Busy(f"the server is busy with {MAX_CONCURRENT} queries; try again")
    try:
        con = catalog.connect_sandboxed(store, timeout_s=timeout_s)
        try:
            table = catalog.execute_sandboxed(con, sql, max_rows=max_rows + 1)
        finally:
            con.close()
    except QueryRefused as exc:
        raise QueryFailed(_first_line(exc)) from exc
    except (duckdb.Error, OSError) as exc:  # OSError: an error while rows stream (Arrow's)
        if "INTERRUPT" in str(exc):
            raise QueryFailed(f"the query was stopped after {timeout_s:g} s") from exc
        raise QueryFailed(_first_line(exc)) from exc
    finally:
        _running.release()
    truncated = table.num_rows > max_rows
    return result_of(table.slice(0, max_rows)), truncated


@router.get("/sql")
def sql(
    state: StateDep,
    q: Annotated[str, Query(description="the query (statements separated by ';')")] = "",
    format: Annotated[Literal["html", "json", "csv"], Query()] = "html",
) -> Response:
    s = state.settings
    if not q.strip() and format != "html":
        return JSONResponse({"detail": "q: give a query, e.g. ?q=SELECT 1"}, status_code=422)
    result, truncated, error, status = None, False, None, 200
    if q.strip():
        try:
            result, truncated = run_query(s.store, q, s.sql_max_rows, s.sql_timeout_s)
        except QueryFailed as exc:
            error, status = str(exc), exc.status
    if format == "json":
        if error is not None:
            return JSONResponse({"detail": error}, status_code=status)
        columns = [{"name": n, "type": t} for n, t in zip(result.names, result.types, strict=True)]
        return JSONResponse({"columns": columns, "rows": json_rows(result),
                             "truncated": truncated, "max_rows": s.sql_max_rows})  # fmt: skip
    if format == "csv":
        if error is not None:
            return Response(error + "\n", status_code=status, media_type="text/plain")
        headers = {"content-disposition": 'attachment; filename="query.csv"',
                   "x-drivecast-truncated": str(truncated).lower()}  # fmt: skip
        return Response(format_csv(result), media_type="text/csv", headers=headers)
    return page(
        "sql.html", status_code=status, title="SQL", q=q, error=error,
        result=result, truncated=truncated, max_rows=s.sql_max_rows, timeout_s=s.sql_timeout_s,
        csv_href=sql_href(q) + "&format=csv", json_href=sql_href(q) + "&format=json",
        examples=EXAMPLES, help=views.describe_schema(),
    )  # fmt: skip
