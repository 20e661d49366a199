"""One ``/sql`` query process: ``python -m serving.sql_worker``, started and ended by
serving/sql_pool.py; requests on stdin, answers on stdout.

Each message is a frame: ``>II`` (header length, payload length), a JSON header, the payload.
The first request sets the process up, ``{"store", "memory_bytes"}``, and is answered
``{"ready": true}``; then each request ``{"sql", "max_rows", "max_bytes", "timeout_s"}`` is
answered twice: ``{"started": true}`` once its connection is open and the query runs (the
time limit counts from there: opening the store's views is not the query's time), then
``{"ok": true, "truncated": null | "rows" | "bytes"}`` with the rows as an Arrow IPC stream,
or ``{"ok": false, "error": "<one line>"}``.

Each query runs on a fresh sandboxed connection (``feature_store.catalog.connect_sandboxed``:
the store's files only, queries only, no setting or path shown), one DuckDB thread. The
process bounds itself: a low CPU priority (nice 10, so queries yield the cores to predictions),
and an address space of its size when ready (after a first query) plus ``memory_bytes``
(``RLIMIT_AS``), so that no allocation beyond succeeds, DuckDB's, Arrow's or one huge string's;
DuckDB's own memory limit is three quarters of that, so its operators stop first with a clean
error. Of the rows it sends at
most ``max_rows`` and the first ones within ``max_bytes`` of Arrow data. Errors never show the
server's paths (``scrub``). The pool ends the process at the time limit, which bounds a scalar
call that DuckDB cannot interrupt, and the process ends with the server (stdin closed; on Linux
also ``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import json
import os
import re
import resource
import struct
import sys
from typing import Any, BinaryIO

FRAME = struct.Struct(">II")
NICE = 10
_ABSOLUTE = re.compile(r"(?<![\w.~])/(?:[\w.@+=-]+/)+[\w.@+=*-]*")


def read_frame(stream: BinaryIO) -> tuple[dict[str, Any], bytes] | None:
    """One frame from ``stream``; None at its end."""
    head = stream.read(FRAME.size)
    if len(head) < FRAME.size:
        return None
    n_header, n_payload = FRAME.unpack(head)
    return json.loads(stream.read(n_header)), stream.read(n_payload)


def frame(header: dict[str, Any], payload: bytes = b"") -> bytes:
    data = json.dumps(header).encode()
    return FRAME.pack(len(data), len(payload)) + data + payload


def mib(n: int) -> str:
    """``n`` bytes in words: "1 GiB", "768 MiB", else bytes."""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20)):
        if n % size == 0:
            return f"{n // size} {unit}"
    return f"{n} bytes"


def scrub(text: str, store: str, sql: str) -> str:
    """``text`` without the server's paths: the store's as ``<store>``, the home folder's as
    ``~``, any other absolute path the query does not itself name as ``<path>``."""
    home = os.path.expanduser("~")
    for path in sorted({os.path.realpath(store), os.path.abspath(store)}, key=len, reverse=True):
        text = text.replace(path, "<store>")
    if len(home) > 1:
        text = text.replace(home, "~")
    return _ABSOLUTE.sub(lambda m: m.group(0) if m.group(0) in sql else "<path>", text)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _die_with_parent() -> None:
    """Ask Linux to kill this process when the server's thread that started it ends."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        pass  # not Linux: the closed stdin ends the loop instead


def _address_space() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


class Runner:
    """Runs one request after another on the process's bounds."""

    def __init__(self, store: str, memory_bytes: int) -> None:
        self.store, self.memory_bytes = store, memory_bytes
        self.duckdb_memory = f"{memory_bytes * 3 // 4 // (1 << 20)}MiB"

    def run(self, req: dict[str, Any], started=None) -> tuple[dict[str, Any], bytes]:
        """The answer to one request; ``started()`` is called once its connection is open,
        before the query runs (the main loop's "started" frame)."""
        import duckdb
        import pyarrow as pa

        from feature_store import catalog
        from feature_store.sql_safety import QueryRefused

        sql, timeout_s = req["sql"], req["timeout_s"]
        max_rows, max_bytes = req["max_rows"], req["max_bytes"]
        try:
            con = catalog.connect_sandboxed(self.store, timeout_s=timeout_s,
                                            memory_limit=self.duckdb_memory, threads=1)  # fmt: skip
            if started is not None:
                started()
            try:
                table = catalog.execute_sandboxed(con, sql, max_rows + 1, max_bytes)
            finally:
                con.close()
            truncated = None
            if table.nbytes > max_bytes:
                table, truncated = table.slice(0, table.num_rows - 1), "bytes"
            elif table.num_rows > max_rows:
                table, truncated = table.slice(0, max_rows), "rows"
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, table.schema) as writer:
                writer.write_table(table)
            payload = sink.getvalue().to_pybytes()
        except QueryRefused as exc:
            return self.error(_first_line(exc), sql), b""
        except (duckdb.OutOfMemoryException, MemoryError, pa.ArrowMemoryError):
            return self.error(self.too_big(), sql), b""
        except (duckdb.Error, OSError, pa.ArrowException) as exc:  # OSError: Arrow's, streaming
            if "INTERRUPT" in str(exc):
                return self.error(stopped(timeout_s), sql), b""
            if "Out of Memory" in str(exc) or "bad allocation" in str(exc):
                return self.error(self.too_big(), sql), b""
            return self.error(_first_line(exc), sql), b""
        return {"ok": True, "truncated": truncated}, payload

    def too_big(self) -> str:
        return (f"the query needs more memory than the {mib(self.memory_bytes)} a query may "
                "use here")  # fmt: skip

    def error(self, message: str, sql: str) -> dict[str, Any]:
        return {"ok": False, "error": scrub(message, self.store, sql)}


def stopped(timeout_s: float) -> str:
    return f"the query was stopped after {timeout_s:g} s, the time limit of a query here"


def main() -> int:
    _die_with_parent()
    # Frames go to the original stdout; anything else that writes there (a library's print)
    # goes to stderr instead of corrupting them.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    stdin = sys.stdin.buffer
    first = read_frame(stdin)
    if first is None:
        return 0
    config = first[0]
    os.nice(NICE)
    import duckdb  # noqa: F401  (loaded before the address space is bounded)
    import pyarrow.ipc  # noqa: F401

    runner = Runner(config["store"], int(config["memory_bytes"]))
    # One query before the bound: the address space DuckDB reserves on its first query (~1 GB
    # of it never touched) is then part of the size the bound adds to, not of the budget.
    runner.run({"sql": "SELECT 1", "max_rows": 1, "max_bytes": 1 << 20, "timeout_s": 60})
    limit = _address_space() + runner.memory_bytes
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    out.write(frame({"ready": True, "pid": os.getpid()}))
    out.flush()
    while (request := read_frame(stdin)) is not None:
        started = _Started(out)
        header, payload = runner.run(request[0], started)
        started()  # a request that failed before its connection opened: still two frames
        out.write(frame(header, payload))
        out.flush()
    return 0


class _Started:
    """Writes one request's "started" frame, once however often it is called."""

    def __init__(self, out: BinaryIO) -> None:
        self.out, self.sent = out, False

    def __call__(self) -> None:
        if not self.sent:
            self.out.write(frame({"started": True}))
            self.out.flush()
            self.sent = True


if __name__ == "__main__":
    sys.exit(main())
