"""``drivecast sql``: SQL over the store's views, one query or an interactive session.

    drivecast sql "SELECT split, count(*) FROM objects GROUP BY 1" [--store DIR]
                  [--format table|csv|json] [--max-rows N] [--max-width N]
    drivecast sql [--store DIR]          # interactive session (make sql)

``table`` prints an aligned text table of at most ``--max-rows`` rows (40, as DuckDB's shell),
values cut at ``--max-width`` characters; ``csv`` and ``json`` print every row, for machines
(feature_store/sql_format.py). The interactive session is feature_store/sql_shell.py.

Every view of schema.py is there (``frames``, ``objects``, ...), and ``columns`` describes
them (type, unit, frame of reference). Any statement may run except one that could write
inside the store (feature_store.sql_safety): ``COPY ... TO 'out.csv'`` outside it is fine.
A refused statement or a query error prints one message to stderr and exits 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import TextIO

from drivecast.errors import UsageError, count
from feature_store import catalog, fsio
from feature_store.sql_format import FORMATS, MAX_ROWS, MAX_WIDTH, Settings
from feature_store.sql_shell import QUERY_ERROR, Shell, run_statements

DEFAULT_STORE = os.path.join("data", "store")


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("query", nargs="?", help="SQL to run; omit for an interactive session")
    parser.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    parser.add_argument(
        "--format", choices=FORMATS, default="table", help="output format (default: %(default)s)"
    )
    parser.add_argument(
        "--max-rows",
        type=count,
        default=MAX_ROWS,
        metavar="N",
        help="table format: rows shown, 0 for all (default: %(default)s)",
    )
    parser.add_argument(
        "--max-width",
        type=count,
        default=MAX_WIDTH,
        metavar="N",
        help="table format: characters of a value shown, 0 for all (default: %(default)s)",
    )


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


def run(args: argparse.Namespace) -> int:
    """Run the query (or the interactive session); 0 on success, 2 on a refused or failed
    statement or a store that is not there."""
    problem = fsio.store_problem(args.store)
    if problem:
        raise UsageError(problem)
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
    with catalog.connect_local(store_dir) as con:
        return 0 if run_statements(con, store_dir, sql, settings, out, err) else QUERY_ERROR
