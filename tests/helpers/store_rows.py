"""Helpers shared by the feature-store tests (tests/helpers is on pytest's pythonpath)."""

from __future__ import annotations

import pyarrow as pa

from feature_store.schema import Table


def example_rows(table: Table, n: int, **fixed: object) -> dict[str, list]:
    """``n`` rows of ``table`` with a plausible value of each column's type (``fixed`` wins)."""

    def value(col, i):
        t = col.type
        if pa.types.is_string(t):
            return f"{col.name}-{i}"
        if pa.types.is_integer(t):
            return i
        if pa.types.is_floating(t):
            return i + 0.5
        if pa.types.is_binary(t):
            return bytes([i % 256]) * 10
        if pa.types.is_list(t):
            return [float(i)] * 4
        raise AssertionError(f"no example for {t}")

    return {
        c.name: [fixed[c.name]] * n if c.name in fixed else [value(c, i) for i in range(n)]
        for c in table.columns
    }
