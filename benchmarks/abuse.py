"""``drivecast serve`` under abuse (issue 21): heavy SQL load beside predictions, wide results,
a huge scalar; loopback only, bounded in time.

Serves ``lstm_12`` of the serve benchmark's store (benchmarks/serve.py builds it once under
``data/bench/serve/``, or ``--store`` and ``--models``) from ``drivecast serve`` in a
subprocess on a free loopback port, with its default limits (10 s, 2 GiB, 16 MiB a query, 2
query processes and 8 waiting), and measures:

1. the baseline: ``/healthz`` and a 17-instance ``:predict`` (more than the 16 that run on the
   event loop, so it takes the thread pool path) from one client, one after the other, on the
   idle server: p50 / p99;
2. the same while ``--clients`` (60) clients, in another process, loop a heavy cross join
   (``/sql``, stopped at the server's 10 s limit) for ``--seconds``: p50 / p99, the ratios to
   the baseline, the SQL answers by status, and the peak memory of the server and of its query
   processes (sampled every 50 ms from /proc);
3. wide results, the issue's queries (``repeat('x', 1000000)`` over 1,000 and 2,000 rows: 1
   and 2 GB of rows) as json, csv and html: the answer's bytes and time, and the peak memory
   of the server process against its memory before (the ratio) and of the query processes;
4. the issue's scalar ``length(repeat('x', 2000000000))``: status, time, message.

    .venv/bin/python benchmarks/abuse.py             # 60 clients for 20 s
    .venv/bin/python benchmarks/abuse.py --quick     # 20 clients for 6 s, a smoke run

The issue's figures before these bounds, on this machine: under the 60-client load a
17-instance ``:predict`` took 7.9-9.4 s and ``/`` 8-18 s; the 1,000-row wide json was a 1,000 MB
body after 12.5 s with the server's RSS going from 1.0 to 2.9 GB; the scalar answered 200
after 29.7 s with an RSS peak of 4.8 GB.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve import DEFAULT_CACHE, build, free_port, memory  # noqa: E402

HEAVY = "SELECT count(*) FROM range(100000) a, range(100000) b WHERE a.range + b.range = 7"
WIDE = "SELECT repeat('x', 1000000) AS s FROM range({n})"
HUGE = "SELECT length(repeat('x', 2000000000)) AS n"


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (its query processes), from /proc."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


class Sampler(threading.Thread):
    """Peak RSS (MiB) of a process and, summed, of its children, every 50 ms."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.stop = pid, threading.Event()
        self.server_peak = self.children_peak = 0.0

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                self.server_peak = max(self.server_peak, memory(self.pid)[0])
                total = 0.0
                for c in children(self.pid):
                    try:
                        total += memory(c)[0]
                    except (OSError, KeyError):
                        pass
                self.children_peak = max(self.children_peak, total)
            except OSError:
                return
            time.sleep(0.05)


def latencies(url: str, body: bytes, seconds: float) -> dict[str, list[float]]:
    """/healthz and the 17-instance :predict in turn for ``seconds``: latencies in ms."""
    import httpx

    out: dict[str, list[float]] = {"healthz": [], "predict": []}
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=120) as c:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.perf_counter()
            assert c.get("/healthz").status_code == 200
            out["healthz"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            r = c.post("/v1/models/lstm_12:predict", content=body, headers=headers)
            assert r.status_code == 200, r.text
            out["predict"].append((time.perf_counter() - t0) * 1e3)
            time.sleep(0.02)
    return out


async def sql_load(url: str, clients: int, seconds: float, query: str) -> dict[str, int]:
    """``clients`` loops each sending ``query`` as soon as the last answer came (as the
    issue's probe did): the answers' status counts."""
    import httpx

    counts: collections.Counter = collections.Counter()
    end = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as c:

        async def loop() -> None:
            while time.monotonic() < end:
                try:
                    r = await c.get("/sql", params={"q": query, "format": "json"})
                    counts[str(r.status_code)] += 1
                except httpx.HTTPError as exc:
                    counts[type(exc).__name__] += 1

        await asyncio.gather(*(loop() for _ in range(clients)))
    return dict(counts)


def stats(xs: list[float]) -> dict[str, float]:
    return {"p50": float(np.percentile(xs, 50)), "p99": float(np.percentile(xs, 99)),
            "max": float(max(xs)), "n": len(xs)}  # fmt: skip


def wide(url: str, pid: int, n: int, fmt: str) -> dict[str, float]:
    """One wide query: the answer's bytes and seconds, the server's RSS before and its peak,
    the query processes' peak (MiB)."""
    import httpx

    sampler = Sampler(pid)
    before = memory(pid)[0]
    sampler.start()
    t0 = time.perf_counter()
    r = httpx.get(url + "/sql", params={"q": WIDE.format(n=n), "format": fmt}, timeout=300)
    seconds = time.perf_counter() - t0
    time.sleep(0.1)
    sampler.stop.set()
    sampler.join()
    return {"status": r.status_code, "mb": len(r.content) / 1e6, "s": seconds,
            "rss_before": before, "rss_peak": sampler.server_peak,
            "workers_peak": sampler.children_peak,
            "truncated": r.headers.get("x-drivecast-truncated-by")
            or (r.json().get("truncated_by") if fmt == "json" else
                "bytes" if "stops at" in r.text else None)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--cache", default=str(DEFAULT_CACHE))
    ap.add_argument("--clients", type=int, default=60)
    ap.add_argument("--seconds", type=float, default=20.0, help="of the SQL load")
    ap.add_argument("--quick", action="store_true", help="20 clients for 6 s")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument(
        "--code",
        default=str(REPO),
        help="the checkout whose server to run (another one's: its figures)",
    )
    ap.add_argument("--rows", default="1000,2000", help="rows of the wide queries")
    # The load generator's own process (this script, run again by itself).
    ap.add_argument("--load", nargs=4, metavar=("URL", "CLIENTS", "SECONDS", "QUERY"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args(argv)
    if args.load:
        url, clients, seconds, query = args.load
        print(json.dumps(asyncio.run(sql_load(url, int(clients), float(seconds), query))))
        return 0
    if args.quick:
        args.clients, args.seconds = 20, 6.0
    sys.path.insert(0, str(REPO))
    store, models = (args.store, args.models) if args.store and args.models else build(
        Path(args.cache)
    )  # fmt: skip

    from serving.client import Client, store_instance

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "drivecast", "serve", "--store", store, "--models", models,
           "--model", "lstm_12", "--port", str(port)]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=args.code)
    server = subprocess.Popen(cmd, env=env, cwd=args.code, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    out: dict = {}
    try:
        with Client(url) as c:
            c.wait_ready(timeout_s=180)
            info = c.model("lstm_12")
            c.http.get("/sql", params={"q": "SELECT 1", "format": "json"})  # a query process up
        body = json.dumps({"instances": [store_instance(store, info)] * 17}).encode()
        latencies(url, body, 1.0)  # warm
        out["baseline"] = {k: stats(v) for k, v in latencies(url, body, 5.0).items()}
        sampler = Sampler(server.pid)
        sampler.start()
        load = subprocess.Popen(
            [sys.executable, __file__, "--load", url, str(args.clients), str(args.seconds),
             HEAVY], stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(min(2.0, args.seconds / 4))
        under = latencies(url, body, args.seconds - min(2.0, args.seconds / 4) - 0.5)
        codes = json.loads(load.communicate(timeout=args.seconds + 120)[0])
        sampler.stop.set()
        sampler.join()
        out["load"] = {k: stats(v) for k, v in under.items()}
        out["load_sql_answers"] = codes
        out["load_memory_mib"] = {"server_peak": sampler.server_peak,
                                  "workers_peak": sampler.children_peak}  # fmt: skip
        out["wide"] = {f"{n} rows {fmt}": wide(url, server.pid, n, fmt)
                       for n in map(int, args.rows.split(","))
                       for fmt in ("json", "csv", "html")}  # fmt: skip
        sampler = Sampler(server.pid)
        sampler.start()
        t0 = time.perf_counter()
        r = Client(url).http.get("/sql", params={"q": HUGE, "format": "json"}, timeout=300)
        huge_s = time.perf_counter() - t0
        sampler.stop.set()
        sampler.join()
        out["huge"] = {"status": r.status_code, "s": huge_s, "detail": r.json().get("detail"),
                       "server_peak": sampler.server_peak,
                       "workers_peak": sampler.children_peak}  # fmt: skip
        out["server_memory_mib"] = dict(zip(("rss", "peak"), memory(server.pid), strict=True))
    finally:
        server.terminate()
        server.wait(timeout=30)

    b, u = out["baseline"], out["load"]
    print(
        f"drivecast serve lstm_12 ({args.code}) on loopback | load average "
        f"{os.getloadavg()[0]:.2f} | {args.clients} clients looping a heavy cross join for "
        f"{args.seconds:g} s"
    )
    print(f"{'request':22} {'idle p50':>9} {'idle p99':>9} {'load p50':>9} {'load p99':>9} "
          f"{'load max':>9} {'p99 ratio':>9}")  # fmt: skip
    for k, name in (("healthz", "/healthz"), ("predict", ":predict, 17 instances")):
        print(f"{name:22} {b[k]['p50']:9.1f} {b[k]['p99']:9.1f} {u[k]['p50']:9.1f} "
              f"{u[k]['p99']:9.1f} {u[k]['max']:9.1f} {u[k]['p99'] / b[k]['p99']:8.1f}x "
              f"(ms; target p99 < 100 under load)")  # fmt: skip
    m = out["load_memory_mib"]
    print(
        f"SQL answers under the load: {out['load_sql_answers']}; peak RSS: server "
        f"{m['server_peak']:.0f} MiB, query processes {m['workers_peak']:.0f} MiB together"
    )
    print(f"{'wide query':16} {'status':>6} {'MB':>7} {'s':>6} {'RSS before':>10} "
          f"{'RSS peak':>9} {'ratio':>6} {'queries':>8} truncated")  # fmt: skip
    for k, w in out["wide"].items():
        print(f"{k:16} {w['status']:6} {w['mb']:7.1f} {w['s']:6.2f} {w['rss_before']:10.0f} "
              f"{w['rss_peak']:9.0f} {w['rss_peak'] / w['rss_before']:5.2f}x "
              f"{w['workers_peak']:8.0f} {w['truncated']}")  # fmt: skip
    h = out["huge"]
    print(f"repeat('x', 2e9): {h['status']} after {h['s']:.2f} s, server peak "
          f"{h['server_peak']:.0f} MiB, query process peak {h['workers_peak']:.0f} MiB: "
          f"{h['detail']}")  # fmt: skip
    print(f"server process at the end: RSS {out['server_memory_mib']['rss']:.0f} MiB, peak (VmHWM) "
          f"{out['server_memory_mib']['peak']:.0f} MiB")  # fmt: skip
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
