"""Query results as ``drivecast sql`` formats them (feature_store/sql_format.py), from Arrow."""

from __future__ import annotations

from typing import Any

import pyarrow as pa

from feature_store.sql_format import Result, json_value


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
