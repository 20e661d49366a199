"""``/sql`` under abuse (issue 21): every query bounded in wall-clock time, memory and answer
bytes whatever it computes, a full server answering 503 at once, long queries named and taken
by POST, and nothing it answers naming a server path. A real uvicorn server of the browser
view's tiny store (tests/helpers/pages_store.py)."""

from __future__ import annotations

import concurrent.futures
import json
import os
import socket
import time
from html import unescape
from urllib.parse import quote

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pages_store import pages_app
from serving_server import serving

pytestmark = pytest.mark.slow
MiB = 1 << 20
# One scalar call DuckDB cannot interrupt: repeat() builds its string in one go (~6 s for
# 300 MB here) however short max_execution_time is.
LONG_SCALAR = "SELECT length(repeat('x', 300000000)) AS n"
# The issue's: a 2 GB string (DuckDB's memory limit did not stop it: 4.8 GB of RSS).
HUGE_SCALAR = "SELECT length(repeat('x', 2000000000)) AS n"


def _hwm_mb() -> float:
    """This process's peak resident memory (the test servers run in its threads)."""
    with open("/proc/self/status") as f:
        line = next(ln for ln in f if ln.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024


def _sql(url: str, q: str, fmt: str = "json", timeout: float = 120) -> httpx.Response:
    return httpx.get(url + "/sql", params={"q": q, "format": fmt}, timeout=timeout)


@pytest.fixture(scope="module")
def fast_limit(pages_world):
    """A server whose queries may run 0.5 s."""
    with serving(pages_app(pages_world, sql_timeout_s=0.5)) as url:
        yield url


@pytest.fixture(scope="module")
def http_pages(pages_server):
    return pages_server


def test_a_long_scalar_is_stopped_at_the_time_limit(fast_limit):
    t0 = time.monotonic()
    r = _sql(fast_limit, LONG_SCALAR)
    took = time.monotonic() - t0
    assert r.status_code == 400, r.text
    assert "stopped after 0.5 s" in r.json()["detail"]  # stopped: finished, it gives n
    # Only a hang guard: the limit counts from the query's start, and a query process (at a
    # low priority) on a busy machine takes seconds before that; tests check behaviour.
    assert took < 30, f"answered after {took:.1f} s"
    assert _sql(fast_limit, "SELECT 1 AS one").json()["rows"] == [{"one": 1}]


def test_a_query_over_the_memory_limit_is_stopped_and_the_server_stays_small(pages_world):
    with serving(pages_app(pages_world)) as url:
        _sql(url, "SELECT 1")  # the query process is up
        before = _hwm_mb()
        t0 = time.monotonic()
        r = _sql(url, HUGE_SCALAR)
        took = time.monotonic() - t0
        grew = _hwm_mb() - before
        ok = _sql(url, "SELECT 1 AS one")
    assert r.status_code == 400, r.text
    detail = r.json()["detail"]
    assert "memory" in detail and "2 GiB" in detail, detail
    assert took < 8.0, f"answered after {took:.1f} s"
    assert grew < 300, f"the server's peak memory grew by {grew:.0f} MB"
    assert ok.json()["rows"] == [{"one": 1}]


def test_wide_results_stop_at_the_byte_cap_in_every_format(pages_world):
    """The issue's query: 1,000 rows of 1 MB (a 1,000 MB json body before, 2.9 GB of RSS)."""
    q, n = "SELECT repeat('x', 1000000) AS s FROM range(1000)", 1000000
    with serving(pages_app(pages_world)) as url:
        _sql(url, "SELECT 1")
        before = _hwm_mb()
        r = _sql(url, q)
        csv = _sql(url, q, "csv")
        html = _sql(url, q, "html")
        # 2,000 rows: DuckDB's first vector of them alone (2,048 rows, 2 GB) is over the memory
        # limit, which stops it first.
        wider = _sql(url, q.replace("1000)", "2000)"))
        grew = _hwm_mb() - before
    assert r.status_code == 200 and len(r.content) <= 16 * MiB, len(r.content)
    body = r.json()
    assert body["truncated"] is True and body["truncated_by"] == "bytes"
    assert body["max_bytes"] == 16 * MiB and 10 <= len(body["rows"]) <= 16
    assert all(row["s"] == "x" * n for row in body["rows"])
    assert csv.status_code == 200 and len(csv.content) <= 16 * MiB
    assert csv.headers["x-drivecast-truncated"] == "true"
    assert csv.headers["x-drivecast-truncated-by"] == "bytes"
    lines = csv.text.splitlines()
    assert lines[0] == "s" and all(ln == "x" * n for ln in lines[1:]) and len(lines) > 10
    assert html.status_code == 200 and len(html.content) <= 16 * MiB
    assert "stops at 16 MiB" in html.text
    assert wider.status_code == 400 and "2 GiB" in wider.json()["detail"], wider.text
    assert grew < 300, f"the server's peak memory grew by {grew:.0f} MB"


def test_a_full_server_answers_503_at_once(pages_world):
    # A 0.5 s limit: the long scalar takes 1.5 s on an idle machine here, so every query that
    # runs is stopped (a 2 s limit let it finish when the machine was idle).
    with serving(pages_app(pages_world, sql_timeout_s=0.5)) as url:
        _sql(url, "SELECT 1")

        def one() -> tuple[int, float, str]:
            t0 = time.monotonic()
            r = _sql(url, LONG_SCALAR)
            return r.status_code, time.monotonic() - t0, r.text

        with concurrent.futures.ThreadPoolExecutor(14) as pool:
            answers = list(pool.map(lambda _: one(), range(14)))
        ok = _sql(url, "SELECT 1 AS one")
    busy = [a for a in answers if a[0] == 503]
    assert busy, answers
    assert min(t for _, t, _ in busy) < 1.0, answers
    assert "queries" in json.loads(busy[0][2])["detail"]
    assert max(t for _, t, _ in answers) < 8.0, answers
    assert {a[0] for a in answers} <= {400, 503}, answers
    assert ok.json()["rows"] == [{"one": 1}]


def _server_paths(store: str) -> list[str]:
    home = os.path.expanduser("~")
    return [os.path.realpath(store), store, home, os.getcwd()]


@pytest.mark.parametrize(
    "q, refused",
    [
        ("SELECT current_setting('allowed_directories') AS d", "current_setting"),
        ("SELECT * FROM duckdb_settings()", "duckdb_settings"),
        ("SELECT \"current_setting\"('home_directory')", "current_setting"),
        ("SELECT * FROM glob('{store}/*')", "glob"),
        ("SELECT filename FROM read_blob('{store}/**')", "read_blob"),
        ("SELECT filename FROM read_text('{store}/frames/**')", "read_text"),
        ("SELECT sql FROM duckdb_views()", "duckdb_views"),
        ("SELECT sql FROM sqlite_master", "sqlite_master"),
        ("SELECT definition FROM pg_views", "pg_views"),
        ("SELECT view_definition FROM information_schema.views", "views"),
        ("SELECT * FROM query_table('sqlite_master')", "query_table"),
        ("SELECT * FROM query('SELECT 42')", "query"),
        ("SELECT file_name FROM parquet_metadata('{store}/frames/**/*.parquet')",
         "parquet_metadata"),
        ("FROM duckdb_extensions()", "duckdb_extensions"),
        ("EXPLAIN ANALYZE SELECT count(*) FROM frames", "EXPLAIN ANALYZE"),
    ],
)  # fmt: skip
def test_settings_and_file_listings_are_refused_naming_the_function(http_pages, pages_world, q,
                                                                    refused):  # fmt: skip
    r = _sql(http_pages, q.format(store=pages_world.store))
    assert r.status_code == 400, r.text
    detail = r.json()["detail"]
    assert detail.startswith("refused:") and refused in detail, detail
    assert not [p for p in _server_paths(pages_world.store) if p in r.text], detail


@pytest.mark.parametrize(
    "q",
    [
        "SELECT * FROM read_parquet('no/such/*.parquet')",
        "SELECT * FROM 'data.csv'",
        "SELECT * FROM read_csv('~/x.csv')",
        "SELECT * FROM read_json('s3://bucket/x.json')",
        "SELECT st_point(1, 2)",
        "SELECT * FROM frames WHERE segment = 1",
        "SELECT * FROM duckdb_secrets()",
    ],
)
def test_errors_never_show_server_paths(http_pages, pages_world, q):
    for fmt in ("json", "csv", "html"):
        r = _sql(http_pages, q, fmt)
        assert r.status_code == 400, r.text
        text = unescape(r.text)
        assert not [p for p in _server_paths(pages_world.store) if p in text], text


def test_what_stays_readable(http_pages):
    """The views, their columns, the catalogs of types and functions, DuckDB's version: none of
    them holds a path."""
    for q in ("SELECT count(*) AS n FROM frames", "SELECT * FROM columns",
              "SELECT * FROM duckdb_columns()", "SELECT * FROM information_schema.columns",
              "SELECT function_name FROM duckdb_functions()", "SELECT version() AS v",
              "DESCRIBE frames", "SUMMARIZE frames", "SHOW ALL TABLES",
              "EXPLAIN SELECT * FROM frames"):  # fmt: skip
        r = _sql(http_pages, q)
        assert r.status_code == 200, (q, r.text)


def _raw_get(url: str, target: bytes) -> bytes:
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall(b"GET " + target + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return data


def test_a_query_too_long_for_a_url_names_the_limit_and_post_takes_it(http_pages):
    long_q = "SELECT 1 AS one -- " + "x" * 70000
    answer = _raw_get(http_pages, b"/sql?format=json&q=" + long_q.replace(" ", "+").encode())
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") or head.startswith(b"HTTP/1.1 414"), head
    assert b"65535" in body and b"POST /sql" in body, body
    r = httpx.post(http_pages + "/sql", json={"q": long_q, "format": "json"}, timeout=60)
    assert r.status_code == 200 and r.json()["rows"] == [{"one": 1}], r.text
    csv = httpx.post(http_pages + "/sql", json={"q": long_q, "format": "csv"}, timeout=60)
    assert csv.text == "one\n1\n"
    html = httpx.post(http_pages + "/sql", json={"q": long_q}, timeout=60)
    assert '<table id="result"' in html.text
    too_long = "SELECT 1 -- " + "x" * (1 << 20)
    r = httpx.post(http_pages + "/sql", json={"q": too_long}, timeout=60)
    assert r.status_code == 413 and "1048576" in r.json()["detail"], r.text
    r = httpx.post(http_pages + "/sql", json={"q": "SELECT 1", "nope": 1}, timeout=60)
    assert r.status_code == 422


@settings(max_examples=20, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))  # fmt: skip
@given(
    q=st.one_of(st.text(max_size=200), st.sampled_from(
        ["SELECT 1", "SELECT * FROM frames", "SELECT 9223372036854775807 + 1",
         "SELECT 1e308 * 10", "SELECT [1, 2][10]", "SELECT repeat('x', -1)", "SELECT 1/0",
         "SELECT * FROM range(-1)", "SELECT '\\x00'", "SELECT chr(0)", ";;;", "--", "/*"])),
    fmt=st.sampled_from(["json", "csv", "html"]),
    name=st.text(max_size=40),
)  # fmt: skip
def test_no_query_or_page_path_is_a_5xx(http_pages, q, fmt, name):
    """A property-based run over the routes the OpenAPI leaves out (tests/serving/test_fuzz.py
    runs schemathesis over the rest): any query text, GET and POST, any segment and table."""
    with httpx.Client(base_url=http_pages, timeout=60) as c:
        for r in (c.get("/sql", params={"q": q, "format": fmt}),
                  c.post("/sql", json={"q": q, "format": fmt}),
                  c.get(f"/segments/{quote(name, safe='')}"),
                  c.get(f"/segments/{quote(name, safe='')}/rows/{quote(name, safe='')}.csv"),
                  c.get(f"/segments/{quote(name, safe='')}/video.mp4")):  # fmt: skip
            assert r.status_code < 500, (r.request.url, r.text[:300])
