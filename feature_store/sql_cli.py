"""``drivecast sql``: SQL over the store's views, one query or an interactive session.

    drivecast sql "SELECT split, count(*) FROM objects GROUP BY 1" [--store DIR]
                  [--format table|csv|json]
    drivecast sql [--store DIR]          # interactive: the duckdb binary if on PATH, else Python

``table`` prints an aligned text table (binary values and long lists abbreviated), ``csv`` a
header line and one line per row, ``json`` one JSON array of row objects (binary values as
base64, NaN and infinities as null). A query error prints DuckDB's message to stderr and exits 2.
"""

from __future__ import annotations

import argparse
import base64
import csv
import io
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from typing import Any, TextIO

import duckdb
import pyarrow as pa

from feature_store import catalog

DEFAULT_STORE = os.path.join("data", "store")
FORMATS = ("table", "csv", "json")
QUERY_ERROR = 2
MAX_LIST_ITEMS = 6
MAX_TEXT_CHARS = 72  # a sha256 in hex (64) still shows whole
DUCKDB_FORMAT_FLAGS = {"table": [], "csv": ["-csv"], "json": ["-json"]}


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("query", nargs="?", help="SQL to run; omit for an interactive session")
    parser.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    parser.add_argument("--format", choices=FORMATS, default="table", help="output format")
    parser.add_argument(
        "--shell",
        choices=("auto", "duckdb", "python"),
        default="auto",
        help="interactive session: the duckdb binary (auto: when on PATH) or a Python loop",
    )


def run(args: argparse.Namespace) -> int:
    """Run the query (or the interactive session); 0 on success, 2 on a query error."""
    if not os.path.isdir(args.store):
        print(f"note: store {args.store!r} does not exist; every view is empty", file=sys.stderr)
    if args.query is not None:
        return run_query(args.store, args.query, args.format, sys.stdout, sys.stderr)
    duckdb_bin = shutil.which("duckdb") if args.shell != "python" else None
    if args.shell == "duckdb" and duckdb_bin is None:
        print("error: no duckdb binary on PATH", file=sys.stderr)
        return 1
    if duckdb_bin is not None:
        return duckdb_shell(duckdb_bin, args.store, args.format)
    return python_shell(args.store, args.format, sys.stdin, sys.stdout, sys.stderr)


def run_query(store_dir: str, sql: str, fmt: str, out: TextIO, err: TextIO) -> int:
    """Run one query against the store and write its result to ``out`` in ``fmt``."""
    try:
        with catalog.connect(store_dir) as con:
            result = catalog.execute(con, sql)
    except duckdb.Error as exc:
        print(str(exc), file=err)
        return QUERY_ERROR
    out.write(FORMATTERS[fmt](result))
    return 0


# ------------------------------------------------------------------------------- formatting


def _columns(result: pa.Table) -> list[list[Any]]:
    # By position, not by name: a result may repeat a column name.
    return [col.to_pylist() for col in result.columns]


def _rows(result: pa.Table) -> list[tuple[Any, ...]]:
    return list(zip(*_columns(result), strict=True)) if result.num_columns else []


def _cell(value: Any) -> str:
    """A value as a short display string (table format)."""
    if value is None:
        return "NULL"
    if isinstance(value, bytes | bytearray | memoryview):
        return f"<{len(value)} bytes>"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        shown = ", ".join(_cell(v) for v in value[:MAX_LIST_ITEMS])
        if len(value) > MAX_LIST_ITEMS:
            return f"[{shown}, … ({len(value)} items)]"
        return f"[{shown}]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_cell(v)}" for k, v in value.items()) + "}"
    text = str(value).replace("\n", "\\n")
    return text if len(text) <= MAX_TEXT_CHARS else text[: MAX_TEXT_CHARS - 1] + "…"


def format_table(result: pa.Table) -> str:
    """An aligned text table with a header, numbers right-aligned, and a row count."""
    names = result.column_names
    numeric = [pa.types.is_integer(t) or pa.types.is_floating(t) for t in result.schema.types]
    cells = [[_cell(v) for v in row] for row in _rows(result)]
    widths = [max([len(n)] + [len(r[i]) for r in cells]) for i, n in enumerate(names)]

    def line(values: list[str]) -> str:
        parts = [
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ]
        return "  ".join(parts).rstrip()

    lines = [line(list(names)), "  ".join("-" * w for w in widths)]
    lines += [line(r) for r in cells]
    n = result.num_rows
    lines.append(f"({n} row{'' if n == 1 else 's'})")
    return "\n".join(lines) + "\n"


def _plain(value: Any) -> Any:
    """A value as plain JSON data: bytes as base64, non-finite floats as None."""
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)  # dates, decimals, intervals: their text form


def format_json(result: pa.Table) -> str:
    """One JSON array of row objects (column name → value)."""
    names = result.column_names
    rows = [{n: _plain(v) for n, v in zip(names, row, strict=True)} for row in _rows(result)]
    return json.dumps(rows, allow_nan=False) + "\n"


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | dict):
        return json.dumps(_plain(value), allow_nan=False)
    plain = _plain(value)
    return "" if plain is None else str(plain)


def format_csv(result: pa.Table) -> str:
    """A header line, then one line per row (lists as JSON, binary as base64, NULL empty)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(result.column_names)
    writer.writerows([_csv_cell(v) for v in row] for row in _rows(result))
    return buf.getvalue()


FORMATTERS: dict[str, Callable[[pa.Table], str]] = {
    "table": format_table,
    "csv": format_csv,
    "json": format_json,
}


# ------------------------------------------------------------------------------ interactive


def duckdb_shell(duckdb_bin: str, store_dir: str, fmt: str) -> int:
    """Run the duckdb binary with an init file that creates the store's views."""
    with tempfile.TemporaryDirectory(prefix="drivecast-sql-") as tmp:
        init = os.path.join(tmp, "views.sql")
        with open(init, "w") as f:
            f.write(catalog.init_sql(store_dir))
        cmd = [duckdb_bin, *DUCKDB_FORMAT_FLAGS[fmt], "-init", init]
        return subprocess.call(cmd)


HELP = """\
End each SQL statement with ';'. Commands:
  .tables          list the views
  .schema VIEW     the columns and types of a view
  .quit / .exit    leave (so does end of input)
"""


def python_shell(store_dir: str, fmt: str, stdin: TextIO, out: TextIO, err: TextIO) -> int:
    """A minimal SQL loop: statements end with ';', ``.quit`` or end of input leaves.

    Returns 0, or 2 when input was not a terminal and a statement failed (scripts notice).
    """
    interactive = stdin.isatty()
    if interactive:
        try:
            import readline  # noqa: F401  (line editing and history for input())
        except ImportError:
            pass
    failed = False
    with catalog.connect(store_dir) as con:
        if interactive:
            views = ", ".join(t.name for t in catalog.tables())
            err.write(f"drivecast sql on {store_dir} (views: {views}); .help for help\n")

        def execute(sql: str) -> None:
            nonlocal failed
            try:
                result = catalog.execute(con, sql)
            except duckdb.Error as exc:
                failed = True
                print(str(exc), file=err)
                return
            out.write(FORMATTERS[fmt](result))
            out.flush()

        buffer: list[str] = []
        while True:
            line = _read_line(stdin, "D " if not buffer else "· ", interactive)
            if line is None:
                break
            stripped = line.strip()
            if not buffer and stripped.startswith("."):
                word, _, rest = stripped.partition(" ")
                if word in (".quit", ".exit"):
                    break
                if word == ".tables":
                    execute("SELECT view_name FROM duckdb_views() WHERE NOT internal ORDER BY 1;")
                elif word == ".schema" and rest.strip():
                    execute(f"DESCRIBE {rest.strip().rstrip(';')};")
                else:
                    err.write(HELP)
                continue
            buffer.append(line)
            if stripped.endswith(";"):
                execute("\n".join(buffer))
                buffer = []
        if "".join(buffer).strip():
            execute("\n".join(buffer))
    return QUERY_ERROR if failed and not interactive else 0


def _read_line(stdin: TextIO, prompt: str, interactive: bool) -> str | None:
    if interactive and stdin is sys.stdin:
        try:
            return input(prompt)
        except EOFError:
            return None
    line = stdin.readline()
    return line.rstrip("\n") if line else None


def main(argv: list[str] | None = None) -> int:
    """Run the verb on its own (``python -m feature_store.sql_cli``)."""
    parser = argparse.ArgumentParser(prog="drivecast sql", description=__doc__.splitlines()[0])
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
