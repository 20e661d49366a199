"""``drivecast sql``: SQL over the store's views, one query or an interactive session.

    drivecast sql "SELECT split, count(*) FROM objects GROUP BY 1" [--store DIR]
                  [--format table|csv|json] [--max-rows N] [--max-width N]
    drivecast sql [--store DIR]          # interactive session (make sql)

``table`` prints an aligned text table of at most ``--max-rows`` rows (40, as DuckDB's shell;
the footer says how many there were), values longer than ``--max-width`` characters cut with
``…`` and a footer saying so, binary values as ``<N bytes>`` and long lists abbreviated with
their length. ``csv`` prints a header line and every row; ``json`` one JSON array of row
objects per statement (binary values as base64, NaN and infinities as null): both are for
machines, so nothing is left out or cut.

Every view of schema.py is there (``frames``, ``objects``, ...), and ``columns`` describes
them (type, unit, frame of reference). Any statement may run except one that could write
inside the store (feature_store.sql_safety): ``COPY ... TO 'out.csv'`` outside it is fine.
A refused statement or a query error prints one message to stderr and exits 2.
"""

from __future__ import annotations

import argparse
import base64
import csv
import io
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

import duckdb

from feature_store import views
from feature_store.sql_safety import QueryRefused

DEFAULT_STORE = os.path.join("data", "store")
FORMATS = ("table", "csv", "json")
QUERY_ERROR = 2
USAGE_ERROR = 2
MAX_ROWS = 40  # as DuckDB's shell
MAX_WIDTH = 72  # a sha256 in hex (64) still shows whole
MAX_LIST_ITEMS = 6
FETCH_CHUNK = 2048
HISTORY_ENV = "DRIVECAST_SQL_HISTORY"
NUMERIC_TYPES = (
    "TINYINT", "SMALLINT", "INTEGER", "BIGINT", "HUGEINT", "UTINYINT", "USMALLINT", "UINTEGER",
    "UBIGINT", "UHUGEINT", "FLOAT", "DOUBLE", "DECIMAL",
)  # fmt: skip


def _count(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, not {value}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("query", nargs="?", help="SQL to run; omit for an interactive session")
    parser.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    parser.add_argument(
        "--format", choices=FORMATS, default="table", help="output format (default: %(default)s)"
    )
    parser.add_argument(
        "--max-rows",
        type=_count,
        default=MAX_ROWS,
        metavar="N",
        help="table format: rows shown, 0 for all (default: %(default)s)",
    )
    parser.add_argument(
        "--max-width",
        type=_count,
        default=MAX_WIDTH,
        metavar="N",
        help="table format: characters of a value shown, 0 for all (default: %(default)s)",
    )


def store_problem(store_dir: str) -> str | None:
    """Why ``store_dir`` cannot be queried (one line), or None when it can."""
    if "://" in store_dir:
        from feature_store import fsio

        bucket = fsio.bucket_problem(store_dir)
        return f"error: {bucket}" if bucket else None
    if not os.path.exists(store_dir):
        return (
            f"error: store {store_dir!r} does not exist; create it with `make etl` or "
            f"`drivecast etl --input 'TARS' --store {store_dir}`, or name another with --store"
        )
    if not os.path.isdir(store_dir):
        return f"error: --store {store_dir!r} is a file, not a store folder"
    return None


def empty_store_note(store_dir: str) -> str | None:
    """A one-line note when the folder ``store_dir`` holds no Parquet file at all (every view
    is empty: an ETL never ran there, or failed before its first segment), else None. The
    walk stops at the first file, so a filled store costs almost nothing."""
    if "://" in store_dir:
        return None
    for _, _, files in os.walk(store_dir):
        if any(name.endswith(".parquet") for name in files):
            return None
    return (
        f"note: the store {store_dir!r} holds no tables yet, so every view is empty; fill it "
        f"with `drivecast etl --input 'TARS' --store {store_dir}`"
    )


@dataclass
class Settings:
    """How results are printed (the interactive session changes them with dot commands)."""

    fmt: str = "table"
    max_rows: int = MAX_ROWS
    max_width: int = MAX_WIDTH
    hint_rows: str = "--max-rows N"
    hint_width: str = "--max-width N"


def run(args: argparse.Namespace) -> int:
    """Run the query (or the interactive session); 0 on success, 2 on a refused or failed
    statement or a store that is not there."""
    problem = store_problem(args.store)
    if problem:
        print(problem, file=sys.stderr)
        return USAGE_ERROR
    note = empty_store_note(args.store)
    if note:
        print(note, file=sys.stderr)
    settings = Settings(args.format, args.max_rows, args.max_width)
    if args.query is not None:
        return run_query(args.store, args.query, settings, sys.stdout, sys.stderr)
    settings.hint_rows, settings.hint_width = ".maxrows N", ".maxwidth N"
    return Shell(args.store, settings, sys.stdin, sys.stdout, sys.stderr).loop()


def run_query(store_dir: str, sql: str, settings: Settings | str, out: TextIO, err: TextIO) -> int:
    """Run ``sql`` (one or more statements) against the store, printing each result to
    ``out``; 0, or 2 after the first refused or failing statement (the rest are not run)."""
    if isinstance(settings, str):
        settings = Settings(settings)
    with views.connect_local(store_dir) as con:
        return 0 if run_statements(con, store_dir, sql, settings, out, err) else QUERY_ERROR


def run_statements(
    con: duckdb.DuckDBPyConnection,
    store_dir: str,
    sql: str,
    settings: Settings,
    out: TextIO,
    err: TextIO,
) -> bool:
    """Run each statement of ``sql`` on ``con``, printing results; False on the first refusal
    or error (printed to ``err``)."""
    try:
        for statement in views.statements(con, sql):
            if views.execute_local(con, statement, store_dir):
                out.write(format_result(con, settings))
                out.flush()
    except QueryRefused as exc:
        print(str(exc), file=err)
        return False
    except duckdb.Error as exc:
        print(str(exc), file=err)
        return False
    return True


# ------------------------------------------------------------------------------- results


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


def _cell(value: Any, max_width: int) -> tuple[str, bool]:
    """A value as a short display string (table format), and whether text was cut."""
    if value is None:
        return "NULL", False
    if isinstance(value, bytes | bytearray | memoryview):
        return f"<{len(value)} bytes>", False
    if isinstance(value, float):
        return f"{value:.6g}", False
    if isinstance(value, list):
        parts = [_cell(v, max_width) for v in value[:MAX_LIST_ITEMS]]
        shown = ", ".join(p[0] for p in parts)
        text = f"[{shown}, … ({len(value)} items)]" if len(value) > MAX_LIST_ITEMS else f"[{shown}]"
        return text, any(p[1] for p in parts)
    if isinstance(value, dict):
        parts = [(k, _cell(v, max_width)) for k, v in value.items()]
        return "{" + ", ".join(f"{k}: {c[0]}" for k, c in parts) + "}", any(c[1] for _, c in parts)
    text = str(value).replace("\n", "\\n")
    if max_width and len(text) > max_width:
        return text[: max_width - 1] + "…", True
    return text, False


def _is_numeric(duckdb_type: str) -> bool:
    return duckdb_type.split("(")[0] in NUMERIC_TYPES


def format_table(result: Result, settings: Settings | None = None) -> str:
    """An aligned text table with a header, numbers right-aligned, and a footer that says how
    many rows there were, how many are shown and whether any value was cut."""
    settings = settings or Settings()
    names = result.names
    numeric = [_is_numeric(t) for t in result.types]
    cut = False
    cells = []
    for row in result.rows:
        line = []
        for v in row:
            text, was_cut = _cell(v, settings.max_width)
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
    return str(value)  # dates, decimals, intervals, UUIDs: their text form


def format_json(result: Result) -> str:
    """One JSON array of row objects (column name → value)."""
    rows = [{n: _plain(v) for n, v in zip(result.names, row, strict=True)} for row in result.rows]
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


def format_csv(result: Result) -> str:
    """A header line, then one line per row (lists as JSON, binary as base64, NULL empty)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(result.names)
    writer.writerows([_csv_cell(v) for v in row] for row in result.rows)
    return buf.getvalue()


FORMATTERS: dict[str, Callable[[Result], str]] = {"csv": format_csv, "json": format_json}


# ------------------------------------------------------------------------------ interactive


HELP = """\
End each SQL statement with ';' (it may span lines). Commands:
  .tables              the views
  .schema [VIEW]       the columns of a view (all views without one): type, unit, frame
  .mode [table|csv|json]
  .maxrows [N]         table rows shown (0: all)
  .maxwidth [N]        characters of a value shown (0: all)
  .help                this text
  .quit / .exit        leave (so do end of input and Ctrl-D)
"""


def statement_complete(text: str) -> bool:
    """Whether ``text`` ends with a ';' outside quotes and comments (a statement to run)."""
    i, n, last = 0, len(text), ""
    while i < n:
        c = text[i]
        if c in "'\"":
            end = i + 1
            while end < n:
                if text[end] == c:
                    if end + 1 < n and text[end + 1] == c:  # doubled quote inside
                        end += 2
                        continue
                    break
                end += 1
            if end >= n:
                return False  # an open quote
            i, last = end + 1, c
            continue
        if text.startswith("--", i):
            nl = text.find("\n", i)
            i = n if nl < 0 else nl
            continue
        if text.startswith("/*", i):
            close = text.find("*/", i + 2)
            if close < 0:
                return False
            i = close + 2
            continue
        if not c.isspace():
            last = c
        i += 1
    return last == ";"


def _history_file() -> str:
    return os.environ.get(HISTORY_ENV) or os.path.expanduser("~/.drivecast_sql_history")


class Shell:
    """The interactive session: line editing and history (readline) on a terminal,
    multi-line statements, and DuckDB-shell dot commands."""

    def __init__(self, store_dir: str, settings: Settings, stdin: TextIO, out: TextIO, err: TextIO):
        self.store_dir = store_dir
        self.settings = settings
        self.stdin, self.out, self.err = stdin, out, err
        self.interactive = stdin.isatty() and stdin is sys.stdin
        self.failed = False
        self.con: duckdb.DuckDBPyConnection | None = None

    # -- input
    def _readline(self) -> Any:
        try:
            import readline
        except ImportError:  # not on every platform; input() still works
            return None
        history = _history_file()
        try:
            readline.read_history_file(history)
        except OSError:
            pass
        readline.set_history_length(5000)
        words = sorted({*views.view_names(views.describe()), *self._column_names(), *HELP_WORDS})

        def complete(text: str, state: int) -> str | None:
            hits = [w for w in words if w.lower().startswith(text.lower())]
            return hits[state] if state < len(hits) else None

        readline.set_completer(complete)
        readline.set_completer_delims(" \t\n(),;.=<>'\"")
        readline.parse_and_bind("tab: complete")
        return readline

    def _column_names(self) -> list[str]:
        return [c.name for t in views.describe() for c in t.columns]

    def _read(self, prompt: str) -> str | None:
        if self.interactive:
            try:
                return input(prompt)
            except EOFError:
                self.err.write("\n")
                return None
        line = self.stdin.readline()
        return line.rstrip("\n") if line else None

    # -- commands
    def command(self, line: str) -> bool:
        """Run a dot command; False when the session should end."""
        word, _, rest = line.strip().partition(" ")
        arg = rest.strip().rstrip(";")
        s = self.settings
        if word in (".quit", ".exit"):
            return False
        if word == ".tables":
            self.out.write("  ".join(views.view_names(views.describe())) + "\n")
        elif word == ".schema":
            where = "WHERE table_name = ?" if arg else ""
            sql = (
                "SELECT table_name, column_name, type, unit, frame, description FROM columns "
                f"{where}"
            )
            self.query(sql, [arg] if arg else None, Settings(max_rows=0, max_width=0))
        elif word == ".mode":
            if arg and arg not in FORMATS:
                self._error(f"error: .mode takes one of {', '.join(FORMATS)}, not {arg!r}")
            elif arg:
                s.fmt = arg
            else:
                self.out.write(f"mode {s.fmt}\n")
        elif word in (".maxrows", ".maxwidth"):
            attr = "max_rows" if word == ".maxrows" else "max_width"
            if not arg:
                self.out.write(f"{word[1:]} {getattr(s, attr)}\n")
            elif arg.isdigit():
                setattr(s, attr, int(arg))
            else:
                self._error(f"error: {word} takes a number of 0 or more, not {arg!r}")
        elif word == ".help":
            self.out.write(HELP)
        else:
            self._error(f"error: unknown command {word!r}; .help lists them")
        return True

    def _error(self, message: str) -> None:
        self.failed = True
        print(message, file=self.err)

    def query(self, sql: str, params: Sequence[Any] | None, settings: Settings) -> None:
        """A query of the shell's own (its dot commands), never a user's statement."""
        assert self.con is not None
        self.con.execute(sql, params)
        self.out.write(format_result(self.con, settings))

    def execute(self, sql: str) -> None:
        assert self.con is not None
        if not run_statements(self.con, self.store_dir, sql, self.settings, self.out, self.err):
            self.failed = True

    def loop(self) -> int:
        """Read and run until ``.quit`` or end of input. Returns 0, or 2 when input was not a
        terminal and a statement failed (so scripts notice)."""
        with views.connect_local(self.store_dir) as con:
            self.con = con
            readline = self._readline() if self.interactive else None
            if self.interactive:
                names = ", ".join(views.view_names(views.describe()))
                self.err.write(f"drivecast sql on {self.store_dir} (views: {names}); .help\n")
            try:
                self._loop()
            finally:
                if readline is not None:
                    try:
                        readline.write_history_file(_history_file())
                    except OSError:
                        pass
        return QUERY_ERROR if self.failed and not self.interactive else 0

    def _loop(self) -> None:
        buffer: list[str] = []
        while True:
            try:
                line = self._read("D " if not buffer else "· ")
                if line is None:
                    break
                if not buffer and line.strip().startswith("."):
                    if not self.command(line):
                        return
                    continue
                if not buffer and not line.strip():
                    continue
                buffer.append(line)
                text = "\n".join(buffer)
                if statement_complete(text):
                    buffer = []
                    self.execute(text)
            except KeyboardInterrupt:
                buffer = []
                self.err.write("\n(interrupted)\n")
        if "".join(buffer).strip():
            self.execute("\n".join(buffer))


HELP_WORDS = (
    ".tables", ".schema", ".mode", ".maxrows", ".maxwidth", ".help", ".quit", ".exit",
    "SELECT", "FROM", "WHERE", "GROUP", "BY", "ORDER", "LIMIT", "JOIN", "USING", "DESCRIBE",
    "SUMMARIZE", "COPY", "count", "avg", "min", "max",
)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Run the verb on its own (``python -m feature_store.sql_cli``)."""
    parser = argparse.ArgumentParser(prog="drivecast sql", description=__doc__.splitlines()[0])
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
