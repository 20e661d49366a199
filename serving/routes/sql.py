"""``/sql``: read-only SQL over the store's views, for people (a page) and scripts (JSON, CSV).

    GET /sql                          the query box, examples and the ``columns`` view as help
    GET /sql?q=QUERY                  the page with the result as a table
    GET /sql?q=QUERY&format=json      {"columns": [{"name", "type"}], "rows": [{...}],
                                       "truncated": bool, "truncated_by": null | "rows" |
                                       "bytes", "max_rows": N, "max_bytes": N}
    GET /sql?q=QUERY&format=csv       the rows as CSV (headers ``x-drivecast-truncated`` and
                                       ``x-drivecast-truncated-by``)
    POST /sql  {"q": QUERY, "format": "json"}   the same, for a query too long for a URL

Every query runs in a process of its own (serving/sql_pool.py, serving/sql_worker.py) on a
sandboxed connection (feature_store.catalog.connect_sandboxed): it reads only the store's
files, writes nothing, runs queries only, and sees none of the server's settings or paths.
Each is bounded: ``sql_timeout_s`` of wall-clock time (the process is ended, so a long scalar
call is too), ``sql_memory_bytes`` of memory (the process's own limit), ``sql_max_rows`` rows
and ``sql_max_bytes`` of answer in every format (the rows that fit, saying so), and 1 MiB of
query text (413). ``sql_workers`` run at once and ``sql_queue`` more wait, without holding a
thread; beyond, a 503 at once. A refused statement, a query error or a query stopped by a
limit is a 400 whose message is one line, naming the limit.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from feature_store import views
from serving.deps import State, StateDep, parse_json, state_of
from serving.html import page, sql_href
from serving.sql_pool import Answer, QueryFailed, QueryPool
from serving.sql_results import csv_answer, html_rows, json_answer, result_of
from serving.sql_worker import mib

router = APIRouter(include_in_schema=False)
MAX_QUERY_BYTES = 1 << 20
Format = Literal["html", "json", "csv"]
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


class SqlRequest(BaseModel):
    """``POST /sql``'s body."""

    model_config = ConfigDict(extra="forbid")
    q: str = Field(description="the query (statements separated by ';')")
    format: Format = "html"


def query_pool(state: State) -> QueryPool:
    """The app's query processes (made on the first query)."""
    if state.sql_pool is None:
        s = state.settings
        state.sql_pool = QueryPool(s.store, s.sql_workers, s.sql_queue, s.sql_timeout_s,
                                   s.sql_memory_bytes)  # fmt: skip
    return state.sql_pool


@router.get("/sql")
async def sql(
    state: StateDep,
    q: Annotated[str, Query(description="the query (statements separated by ';')")] = "",
    format: Annotated[Format, Query()] = "html",
) -> Response:
    return await answer(state, q, format)


@router.post("/sql")
async def sql_post(request: Request) -> Response:
    body = parse_json(await request.body(), SqlRequest)
    return await answer(state_of(request), body.q, body.format)


async def answer(state: State, q: str, fmt: str) -> Response:
    s = state.settings
    size = len(q.encode())
    if size > MAX_QUERY_BYTES:
        detail = (f"q: the query is {size} bytes, over the limit of {MAX_QUERY_BYTES} bytes "
                  f"({mib(MAX_QUERY_BYTES)})")  # fmt: skip
        return JSONResponse({"detail": detail}, status_code=413)
    if not q.strip() and fmt != "html":
        return JSONResponse({"detail": "q: give a query, e.g. ?q=SELECT 1"}, status_code=422)
    result: Answer | None = None
    error, status, headers = None, 200, {}
    if q.strip():
        try:
            result = await query_pool(state).run(q, s.sql_max_rows, s.sql_max_bytes)
        except QueryFailed as exc:
            error, status = str(exc), exc.status
            headers = {"retry-after": "2"} if status == 503 else {}
    if fmt == "json":
        if error is not None:
            return JSONResponse({"detail": error}, status_code=status, headers=headers)
        body, _ = json_answer(result_of(result.table), result.truncated, s.sql_max_rows,
                              s.sql_max_bytes)  # fmt: skip
        return Response(body, media_type="application/json")
    if fmt == "csv":
        if error is not None:
            return Response(error + "\n", status_code=status, media_type="text/plain",
                            headers=headers)  # fmt: skip
        body, truncated = csv_answer(result_of(result.table), result.truncated, s.sql_max_bytes)
        headers = {"content-disposition": 'attachment; filename="query.csv"',
                   "x-drivecast-truncated": str(truncated is not None).lower(),
                   "x-drivecast-truncated-by": truncated or ""}  # fmt: skip
        return Response(body, media_type="text/csv", headers=headers)
    rows, truncated = None, None
    if result is not None:
        rows = result_of(result.table)
        shown, truncated = html_rows(rows, result.truncated, s.sql_max_bytes)
        rows.rows = rows.rows[:shown]
    response = page(
        "sql.html", status_code=status, title="SQL", q=q, error=error,
        result=rows, truncated=truncated, max_rows=s.sql_max_rows, timeout_s=s.sql_timeout_s,
        max_bytes=mib(s.sql_max_bytes), csv_href=sql_href(q) + "&format=csv",
        json_href=sql_href(q) + "&format=json", examples=EXAMPLES, help=views.describe_schema(),
    )  # fmt: skip
    response.headers.update(headers)
    return response
