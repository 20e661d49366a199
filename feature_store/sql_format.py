"""Query results as ``drivecast sql`` shows them: an aligned table, CSV or JSON.

``table`` is an aligned text table of at most ``max_rows`` rows (the footer says how many there
were), values longer than ``max_width`` characters cut with ``…`` and a footer saying so,
binary values as ``<N bytes>`` and long lists abbreviated with their length. ``csv`` is a
header line and every row; ``json`` one JSON array of row objects (binary values as base64,
NaN and infinities as null): both are for machines, so nothing is left out or cut. The server's
SQL page and its downloads (serving/) format results with the same functions.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import duckdb

FORMATS = ("table", "csv", "json")
MAX_ROWS = 40  # as DuckDB's shell
MAX_WIDTH = 72  # a sha256 in hex (64) still shows whole
MAX_LIST_ITEMS = 6
FETCH_CHUNK = 2048
NUMERIC_TYPES = (
    "TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT", "UTINYINT", "USMALLINT", "UINTEGER",
    "UBIGINT", "UHUGEINT", "FLOAT", "DOUBLE", "DECIMAL",
)  # fmt: skip


@dataclass
class Settings:
    """How results are printed (the interactive session changes them with dot commands)."""

    fmt: str = "table"
    max_rows: int = MAX_ROWS
    max_width: int = MAX_WIDTH
    hint_rows: str = "--max-rows N"
    hint_width: str = "--max-width N"


@dataclass
class Result:
    """A statement's rows as Python values: all of them, or the first ``len(rows)`` of
    ``total`` when capped."""

    names: list[str]
    types: list[str]
    rows: list[tuple[Any, ...]]
    total: int


def fetch(con: duckdb.DuckDBPyConnection, max_rows: int = 0) -> Result:
    """The rows of the statement just executed on ``con`` (the first ``max_rows`` kept when
    > 0, the rest only counted, so a capped table never holds a whole large result)."""
    names = [d[0] for d in con.description]
    types = [str(d[1]) for d in con.description]
    if max_rows <= 0:
        rows = con.fetchall()
        return Result(names, types, rows, len(rows))
    rows = con.fetchmany(max_rows)
    total = len(rows)
    while len(rows) == max_rows:  # count the rest without keeping it
        chunk = con.fetchmany(FETCH_CHUNK)
        if not chunk:
            break
        total += len(chunk)
    return Result(names, types, rows, total)


def format_result(con: duckdb.DuckDBPyConnection, settings: Settings) -> str:
    """The rows of the statement just executed on ``con``, in ``settings.fmt``."""
    if settings.fmt == "table":
        return format_table(fetch(con, settings.max_rows), settings)
    return FORMATTERS[settings.fmt](fetch(con))


def display_value(value: Any, max_width: int) -> tuple[str, bool]:
    """A value as a short display string (table format), and whether text was cut."""
    if value is None:
        return "NULL", False
    if isinstance(value, bytes | bytearray | memoryview):
        return f"<{len(value)} bytes>", False
    if isinstance(value, float):
        return f"{value:.6g}", False
    if isinstance(value, list):
        parts = [display_value(v, max_width) for v in value[:MAX_LIST_ITEMS]]
        shown = ", ".join(p[0] for p in parts)
        text = f"[{shown}, … ({len(value)} items)]" if len(value) > MAX_LIST_ITEMS else f"[{shown}]"
        return text, any(p[1] for p in parts)
    if isinstance(value, dict):
        parts = [(k, display_value(v, max_width)) for k, v in value.items()]
        return "{" + ", ".join(f"{k}: {c[0]}" for k, c in parts) + "}", any(c[1] for _, c in parts)
    text = str(value).replace("\n", "\\n")
    if max_width and len(text) > max_width:
        return text[: max_width - 1] + "…", True
    return text, False


def is_numeric(duckdb_type: str) -> bool:
    return duckdb_type.split("(")[0] in NUMERIC_TYPES


def format_table(result: Result, settings: Settings | None = None) -> str:
    """An aligned text table with a header, numbers right-aligned, and a footer that says how
    many rows there were, how many are shown and whether any value was cut."""
    settings = settings or Settings()
    names = result.names
    numeric = [is_numeric(t) for t in result.types]
    cut = False
    cells = []
    for row in result.rows:
        line = []
        for v in row:
            text, was_cut = display_value(v, settings.max_width)
            cut |= was_cut
            line.append(text)
        cells.append(line)
    widths = [max([len(n)] + [len(r[i]) for r in cells]) for i, n in enumerate(names)]

    def line(values: list[str]) -> str:
        parts = [
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ]
        return "  ".join(parts).rstrip()

    lines = [line(list(names)), "  ".join("-" * w for w in widths)]
    lines += [line(r) for r in cells]
    n, shown = result.total, len(result.rows)
    footer = f"{n:,} row{'' if n == 1 else 's'}"
    if shown < n:
        footer += f", {shown:,} shown; {settings.hint_rows} for more"
    if cut:
        footer += f"; values cut at {settings.max_width} characters (…), {settings.hint_width}"
    lines.append(f"({footer})")
    return "\n".join(lines) + "\n"


def json_value(value: Any) -> Any:
    """A value as plain JSON data: bytes as base64, non-finite floats as None."""
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): json_value(v) for k, v in value.items()}
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)  # dates, decimals, intervals, UUIDs: their text form


def format_json(result: Result) -> str:
    """One JSON array of row objects (column name → value)."""
    rows = [
        {n: json_value(v) for n, v in zip(result.names, row, strict=True)} for row in result.rows
    ]
    return json.dumps(rows, allow_nan=False) + "\n"


def csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | dict):
        return json.dumps(json_value(value), allow_nan=False)
    plain = json_value(value)
    return "" if plain is None else str(plain)


def format_csv(result: Result) -> str:
    """A header line, then one line per row (lists as JSON, binary as base64, NULL empty)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(result.names)
    writer.writerows([csv_cell(v) for v in row] for row in result.rows)
    return buf.getvalue()


FORMATTERS: dict[str, Callable[[Result], str]] = {"csv": format_csv, "json": format_json}
