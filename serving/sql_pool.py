"""``/sql``'s queries, each in a process of its own that the server can end: hard bounds on
time and memory whatever a query computes, and none of the server's threads held meanwhile.

A DuckDB query that is one long scalar call (``repeat('x', 2000000000)``) checks neither its
``max_execution_time`` nor, for one huge string, its ``memory_limit``; in the server's own
process it ran 30 s past a 10 s limit and took 4.8 GB. Here each query runs in one of at most
``workers`` processes (serving/sql_worker.py: its address space bounded, a low CPU priority):

- **time**: the process is ended once a query has run ``timeout_s`` (plus a quarter second
  for DuckDB to say so itself), counted from when its connection is open (the process says
  so: opening the store's views is not the query's time, and a process at its low priority
  on a busy machine took longer than a 0.5 s limit for that alone; the opening is bounded
  apart, by ``START_TIMEOUT_S``), and the answer says so;
  a new process starts for the next one;
- **memory**: the process cannot grow by more than ``memory_bytes``: the query fails with a
  message naming the limit, and the server's own memory is untouched;
- **bytes**: a process sends at most ``max_rows`` rows, and of them the first that fit in
  ``max_bytes`` of Arrow data (the route caps its formatted answer too);
- **queue**: at most ``queue`` requests wait for a process, asynchronously (no thread held),
  and for at most ``timeout_s``; beyond either, ``Busy`` at once (503).

Processes start on the first query (a server whose SQL nobody uses runs none) and end with
the server (``close``; a process also ends when its stdin closes).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from serving.sql_worker import FRAME, frame, mib, stopped

log = logging.getLogger("drivecast.serve")
GRACE_S = 0.25  # past the limit, before the process is ended: DuckDB's own stop comes first
START_TIMEOUT_S = 120.0
_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent)


class QueryFailed(Exception):
    """A query that gives no rows: refused, wrong, or stopped; the message is one line."""

    status = 400


class Busy(QueryFailed):
    """Every process is taken and the queue is full (or stayed so for the time limit)."""

    status = 503


class Unavailable(QueryFailed):
    """No query process could be started (the server's fault, not the query's)."""

    status = 503


@dataclass
class Answer:
    table: pa.Table
    truncated: str | None  # None, "rows" or "bytes"
    seconds: float


class Worker:
    """One query process."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc

    @classmethod
    async def start(cls, store: str, memory_bytes: int) -> Worker:
        env = dict(os.environ, MALLOC_ARENA_MAX="2", OMP_NUM_THREADS="1")
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (_PACKAGE_ROOT, os.environ.get("PYTHONPATH", "")) if p
        )
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "serving.sql_worker", stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE, env=env,
            cwd=store if os.path.isdir(store) else None,
        )  # fmt: skip
        worker = cls(proc)
        try:
            ready = await asyncio.wait_for(
                worker.ask({"store": store, "memory_bytes": memory_bytes}), START_TIMEOUT_S
            )
        except BaseException:
            await worker.end()
            raise
        if ready is None or not ready[0].get("ready"):
            await worker.end()
            raise Unavailable("the query process did not start (the server's log says why)")
        return worker

    @property
    def alive(self) -> bool:
        return self.proc.returncode is None

    async def ask(self, request: dict[str, Any]) -> tuple[dict[str, Any], bytes] | None:
        """Send ``request``; its answer, or None when the process ended first."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(frame(request))
            await self.proc.stdin.drain()
        except ConnectionError:
            return None
        return await self.answer()

    async def query(
        self, request: dict[str, Any], timeout_s: float
    ) -> tuple[dict[str, Any], bytes] | None:
        """Send a query; its answer within ``timeout_s`` of its start (the worker's "started"
        frame, once its connection is open: serving/sql_worker.py), or None when the process
        ended first. TimeoutError past either bound."""
        started = await asyncio.wait_for(self.ask(request), START_TIMEOUT_S)
        if started is None:
            return None
        return await asyncio.wait_for(self.answer(), timeout_s)

    async def answer(self) -> tuple[dict[str, Any], bytes] | None:
        """The next frame the process writes, or None when it ended first."""
        assert self.proc.stdout is not None
        try:
            head = await self.proc.stdout.readexactly(FRAME.size)
            n_header, n_payload = FRAME.unpack(head)
            header = json.loads(await self.proc.stdout.readexactly(n_header))
            return header, await self.proc.stdout.readexactly(n_payload)
        except (asyncio.IncompleteReadError, ConnectionError):
            return None

    async def end(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        await self.proc.wait()


class QueryPool:
    """Queries on ``store`` in at most ``workers`` processes (see the module docstring)."""

    def __init__(
        self, store: str, workers: int, queue: int, timeout_s: float, memory_bytes: int
    ) -> None:
        self.store, self.workers, self.queue = store, workers, queue
        self.timeout_s, self.memory_bytes = timeout_s, memory_bytes
        self._idle: list[Worker] = []
        self._busy: set[Worker] = set()
        self._slots: asyncio.Semaphore | None = None
        self._admitted = 0

    def _busy_message(self) -> str:
        return (
            f"the server is running {self.workers} queries and {self.queue} more wait (its "
            f"limits): try again in a few seconds"
        )

    async def run(self, sql: str, max_rows: int, max_bytes: int) -> Answer:
        """The rows of ``sql``'s last statement within the bounds; ``QueryFailed`` (or
        ``Busy``) naming what stopped it."""
        if self._slots is None:
            self._slots = asyncio.Semaphore(self.workers)
        if self._admitted >= self.workers + self.queue:
            raise Busy(self._busy_message())
        self._admitted += 1
        try:
            try:
                await asyncio.wait_for(self._slots.acquire(), self.timeout_s)
            except TimeoutError:
                raise Busy(self._busy_message()) from None
            try:
                return await self._run(sql, max_rows, max_bytes)
            finally:
                self._slots.release()
        finally:
            self._admitted -= 1

    async def _run(self, sql: str, max_rows: int, max_bytes: int) -> Answer:
        worker = self._idle.pop() if self._idle else await Worker.start(
            self.store, self.memory_bytes
        )  # fmt: skip
        self._busy.add(worker)
        request = {"sql": sql, "max_rows": max_rows, "max_bytes": max_bytes,
                   "timeout_s": self.timeout_s}  # fmt: skip
        t0 = time.monotonic()
        try:
            answer = await worker.query(request, self.timeout_s + GRACE_S)
        except TimeoutError:
            answer = "timeout"
        except BaseException:  # the request was cancelled (its client went): end the query
            await worker.end()
            raise
        finally:
            self._busy.discard(worker)
        seconds = time.monotonic() - t0
        if answer == "timeout":
            await worker.end()
            raise QueryFailed(stopped(self.timeout_s))
        if answer is None:
            await worker.end()
            log.warning("a query process ended with status %s on: %.200s",
                        worker.proc.returncode, sql)  # fmt: skip
            raise QueryFailed(
                f"the query ended its process, most likely over the {mib(self.memory_bytes)} "
                "of memory a query may use here"
            )
        self._idle.append(worker)
        header, payload = answer
        if not header["ok"]:
            raise QueryFailed(header["error"])
        return Answer(pa.ipc.open_stream(payload).read_all(), header["truncated"], seconds)

    async def close(self) -> None:
        """End every process."""
        workers, self._idle = [*self._idle, *self._busy], []
        for w in workers:
            await w.end()
