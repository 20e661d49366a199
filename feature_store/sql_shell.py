"""``drivecast sql``'s statements: run one by one with results printed, and the interactive
session (line editing and history on a terminal, multi-line statements, dot commands)."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Any, TextIO

import duckdb

from feature_store import catalog, views
from feature_store.sql_format import FORMATS, Settings, format_result
from feature_store.sql_safety import QueryRefused

QUERY_ERROR = 2
HISTORY_ENV = "DRIVECAST_SQL_HISTORY"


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
        for statement in catalog.statements(con, sql):
            if catalog.execute_local(con, statement, store_dir):
                out.write(format_result(con, settings))
                out.flush()
    except QueryRefused as exc:
        print(str(exc), file=err)
        return False
    except duckdb.Error as exc:
        print(str(exc), file=err)
        return False
    return True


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
        with catalog.connect_local(self.store_dir) as con:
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
