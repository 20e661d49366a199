"""Query results as ``drivecast sql`` formats them (feature_store/sql_format.py), from Arrow,
and ``/sql``'s answers in each format within a byte cap: the rows that fit, whole, and what
stopped the rest said in the answer itself (JSON's ``truncated_by``, the page's note, CSV's
``x-drivecast-truncated-by`` header: a CSV body has nowhere to say it)."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

import pyarrow as pa
from markupsafe import escape

from feature_store.sql_format import Result, csv_cell, json_value
from serving.html import cell

# Bytes of an /sql page besides its result table (the form, the examples, the columns help).
PAGE_RESERVE = 256 << 10


def result_of(table: pa.Table, total: int | None = None) -> Result:
    """``table``'s rows as a ``Result`` (``total``: how many rows there were, when more)."""
    columns = [c.to_pylist() for c in table.columns]
    rows = list(zip(*columns, strict=True)) if columns else []
    types = [str(f.type) for f in table.schema]
    return Result(table.column_names, types, rows, len(rows) if total is None else total)


def json_rows(result: Result) -> list[dict[str, Any]]:
    """One object per row (column name → value): binary as base64, NaN and infinities as null,
    as ``drivecast sql --format json``."""
    return [
        {n: json_value(v) for n, v in zip(result.names, row, strict=True)} for row in result.rows
    ]


def _dumps(value: Any) -> str:
    return json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(",", ":"))


def json_answer(
    result: Result, truncated: str | None, max_rows: int, max_bytes: int
) -> tuple[bytes, str | None]:
    """``{"columns", "rows", "truncated", "truncated_by", "max_rows", "max_bytes"}`` with the
    rows that fit in ``max_bytes``, and what truncated them (None, "rows" or "bytes")."""
    columns = [{"name": n, "type": t} for n, t in zip(result.names, result.types, strict=True)]
    head = f'{{"columns":{_dumps(columns)},"rows":['.encode()
    tail_room = 120  # the closing fields
    parts, size = [head], len(head) + tail_room
    for i, row in enumerate(json_rows(result)):
        part = (("," if i else "") + _dumps(row)).encode()
        if size + len(part) > max_bytes:
            truncated = "bytes"
            break
        parts.append(part)
        size += len(part)
    tail = {"truncated": truncated is not None, "truncated_by": truncated, "max_rows": max_rows,
            "max_bytes": max_bytes}  # fmt: skip
    parts.append(b"]," + _dumps(tail)[1:].encode())
    return b"".join(parts), truncated


def csv_answer(result: Result, truncated: str | None, max_bytes: int) -> tuple[bytes, str | None]:
    """A header line, then the rows that fit in ``max_bytes`` (as ``drivecast sql``'s CSV)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(result.names)
    parts = [buf.getvalue().encode()]
    size = len(parts[0])
    for row in result.rows:
        buf.seek(0)
        buf.truncate()
        writer.writerow([csv_cell(v) for v in row])
        part = buf.getvalue().encode()
        if size + len(part) > max_bytes:
            truncated = "bytes"
            break
        parts.append(part)
        size += len(part)
    return b"".join(parts), truncated


def html_rows(result: Result, truncated: str | None, max_bytes: int) -> tuple[int, str | None]:
    """How many rows of ``result`` an /sql page can show within ``max_bytes`` (each cell as
    the page writes it: shortened, escaped), and what truncated them."""
    budget, size = max(max_bytes - PAGE_RESERVE, max_bytes // 2), 0
    for i, row in enumerate(result.rows):
        size += 10 + sum(len(escape(cell(v))) + 9 for v in row)  # <tr>...</tr>, <td></td>
        if size > budget:
            return i, "bytes"
    return len(result.rows), truncated
