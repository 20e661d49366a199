"""Serving latency and throughput: ``drivecast serve`` on loopback against the bare predictor.

Builds (once, under ``data/bench/serve/``) a synthetic store of 4 segments x 199 frames, numbers
only, and full-size ``lstm_12`` and ``lightgbm`` models (5 epochs), unless ``--store`` and
``--models`` name existing ones. Starts ``drivecast serve --model lstm_12 --model lightgbm``
in a subprocess on a free loopback port (torch 1 thread, the server's default; uvloop and
httptools where installed, as the server chooses, or ``--loop``/``--http``) and measures,
per model:

- the bare in-process predictor on a one-instance request: the recipe's smoothing and the
  forward (``serving.predictor``), p50 over ``--bare`` calls, back to back and paced (the
  calls ``c1 p50 - in-app p50`` apart, the idle time the server had between requests at
  concurrency 1: an idle gap of a few ms makes the next call up to ~2x slower on this machine);
- one-instance ``:predict`` requests from a bounded async httpx load generator (a fixed number
  of requests, at most ``concurrency`` in flight; the body serialised once) at concurrency 1,
  8 and 32: p50 / p99 latency (client side, so it includes the client's own httpx cost) and
  requests/s;
- 256-instance requests, sequential: p50 latency and instances/s;

then prints the ratios the targets are about: the server's overhead over the bare predictor
for a one-instance request at concurrency 1 (target <= 2 ms), three ways: within each request
(the ``Server-Timing`` header the server sets on each response gives the app's time, from the
request's arrival to its response, and the same request's smoothing and forward: the app's time
less those two, p50 over the requests); the in-app p50 less the paced bare p50; and the in-app
p50 (and the client's p50) less the back-to-back bare p50, which also counts the forward's
slow-down after an idle gap as overhead; 256-batch
instances/s over one-instance instances/s (target >= 20x); and the server process's memory
(RSS after loading, after the load, and its peak, VmHWM). On a shared machine wall times
carry other processes' load (every request wakes two processes); the server's CPU time per
request (/proc) against the bare predictor's CPU time per call is printed beside them, as the
load-insensitive figure of the server's own cost.

    .venv/bin/python benchmarks/serve.py            # 400 requests per leg
    .venv/bin/python benchmarks/serve.py --quick    # 60 requests per leg, a smoke run
    .venv/bin/python benchmarks/serve.py --loop asyncio --http h11   # uvicorn's pure-Python pair
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CACHE = REPO / "data" / "bench" / "serve"
MODELS = ("lstm_12", "lightgbm")


def build(root: Path) -> tuple[str, str]:
    """The cached store and registry (made on first use)."""
    store, models = root / "store", root / "models"
    if (models / "lightgbm").is_dir():
        return str(store), str(models)
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.synthetic.writer import write_world
    from training.config import TrainingConfig
    from training.session import TrainingSession

    write_world(root / "world", tars=1, segments_per_tar=2, frames=199, seed=5, image_width=160,
                cameras="FRONT")  # fmt: skip
    tars = [str(p) for p in sorted((root / "world").glob("*.tar"))]
    etl.run(ETLConfig(input=tars, store=str(store), cameras="none", previews=False))
    # Full-size models (what latency depends on), a few epochs (what it does not).
    cfg = TrainingConfig(store=str(store), models_dir=str(models), epochs=5, threads=1)
    session = TrainingSession(cfg)
    for name in MODELS:
        session.train(name)
    return str(store), str(models)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


async def load(url: str, name: str, body: bytes, n: int, concurrency: int) -> dict[str, float]:
    """``n`` requests with at most ``concurrency`` in flight; latencies in ms, requests/s."""
    import httpx

    from serving.client import AsyncClient, server_timing

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    lat: list[float] = []
    app: list[float] = []  # the server's own time (its Server-Timing header)
    model: list[float] = []  # of which the forward
    own: list[float] = []  # of which neither the smoothing nor the forward: the overhead
    failed = 0
    async with AsyncClient(url, limits=limits) as c:
        queue = iter(range(n))

        async def worker() -> None:
            nonlocal failed
            for _ in queue:
                t0 = time.perf_counter()
                r = await c.predict_raw(name, body)
                lat.append((time.perf_counter() - t0) * 1e3)
                timing = server_timing(r)
                app.append(timing["app"])
                model.append(timing.get("model", np.nan))
                own.append(timing["app"] - timing.get("model", np.nan)
                           - timing.get("smooth", np.nan))  # fmt: skip
                failed += r.status_code != 200

        for _ in range(min(10, n)):  # warm connections and the model's first calls
            await c.predict_raw(name, body)
        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - start
    return {"p50_ms": percentile(lat, 50), "p99_ms": percentile(lat, 99),
            "server_p50_ms": percentile(app, 50), "model_p50_ms": percentile(model, 50),
            "own_p50_ms": percentile(own, 50), "own_p99_ms": percentile(own, 99),
            "rps": n / wall, "failed": failed}  # fmt: skip


def bare(
    store: str, models: str, name: str, instance: dict, n: int, gap_s: float = 0.0
) -> tuple[float, float]:
    """(p50 ms, CPU ms per call) of the in-process predictor (smoothing + forward) on one
    instance: back to back, or ``gap_s`` idle between calls (as a server idles between one
    client's requests: on this machine an idle gap of a few ms makes the next call up to ~2x
    slower than back to back, likely cold caches and an idle vCPU waking)."""
    import torch

    from serving.predictor import load_predictor, smooth
    from training.registry import Registry

    torch.set_num_threads(1)
    reg = Registry(models)
    p = load_predictor(reg.versions(name)[-1], store, reg)
    series = np.array([instance[f] for f in p.inputs], np.float64).T[None]  # (1, L, F)
    for _ in range(min(n, 200)):  # warm: a freshly loaded model's first calls run slower
        p.forward(smooth(series, p.recipe))
    times, cpu = [], 0.0
    for _ in range(n):
        if gap_s:
            time.sleep(gap_s)
        c0, t0 = time.process_time(), time.perf_counter()
        p.forward(smooth(series, p.recipe))
        times.append((time.perf_counter() - t0) * 1e3)
        cpu += time.process_time() - c0
    return statistics.median(times), cpu * 1e3 / n


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def memory(pid: int) -> tuple[float, float]:
    """(RSS, peak RSS) of ``pid`` in MiB, from /proc."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--cache", default=str(DEFAULT_CACHE))
    ap.add_argument("--requests", type=int, default=400, help="requests per leg")
    ap.add_argument("--batch-requests", type=int, default=40, help="256-instance requests")
    ap.add_argument("--bare", type=int, default=300, help="bare predictor calls")
    ap.add_argument("--quick", action="store_true", help="60 requests per leg, 10 batches")
    ap.add_argument("--loop", default="auto", choices=("auto", "uvloop", "asyncio"),
                    help="the server's event loop (drivecast serve --loop)")  # fmt: skip
    ap.add_argument("--http", default="auto", choices=("auto", "httptools", "h11"),
                    help="the server's HTTP parser (drivecast serve --http)")  # fmt: skip
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.quick:
        args.requests, args.batch_requests, args.bare = 60, 10, 60
    # The bare predictor runs as the server does: one OpenMP thread (serving/cli.py).
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    sys.path.insert(0, str(REPO))
    if args.store and args.models:
        store, models = args.store, args.models
    else:
        store, models = build(Path(args.cache))

    from serving.client import Client, store_instance
    from serving.settings import Settings

    uv = Settings(loop=args.loop, http=args.http).uvicorn_options()

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "drivecast", "serve", "--store", store, "--models", models,
           "--port", str(port), "--loop", uv["loop"], "--http", uv["http"]]  # fmt: skip
    cmd += [a for m in MODELS for a in ("--model", m)]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    server = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    results: dict[str, dict] = {}
    try:
        with Client(url) as c:
            c.wait_ready(timeout_s=180)
            infos = {m: c.model(m) for m in MODELS}
        mem_start = memory(server.pid)
        for m in MODELS:
            inst = store_instance(store, infos[m])
            one = json.dumps({"instances": [inst]}).encode()
            batch = json.dumps({"instances": [inst] * 256}).encode()
            b50, bcpu = bare(store, models, m, inst, args.bare)
            r: dict = {"bare_p50_ms": b50, "bare_cpu_ms": bcpu}
            legs = [(f"c{c}", one, args.requests, c) for c in (1, 8, 32)]
            for leg, body, n, conc in legs + [("batch256", batch, args.batch_requests, 1)]:
                cpu0 = cpu_seconds(server.pid)
                r[leg] = asyncio.run(load(url, m, body, n, conc))
                # the server's CPU per request (warm-up requests included in the count)
                r[leg]["cpu_ms"] = (cpu_seconds(server.pid) - cpu0) * 1e3 / (n + min(10, n))
                if leg == "c1":  # the bare predictor paced as the server met those requests
                    gap_s = max(0.0, r["c1"]["p50_ms"] - r["c1"]["server_p50_ms"]) / 1e3
                    p50, cpu = bare(store, models, m, inst, args.bare, gap_s)
                    r.update(paced_p50_ms=p50, paced_cpu_ms=cpu, paced_gap_ms=gap_s * 1e3)
            results[m] = r
        mem_end = memory(server.pid)
    finally:
        server.terminate()
        server.wait(timeout=30)

    print(f"drivecast serve on loopback, torch 1 thread, uvicorn on {uv['loop']} and "
          f"{uv['http']} | load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"{'model':10} {'leg':9} {'p50 ms':>8} {'p99 ms':>8} {'in app':>8} {'forward':>8} "
          f"{'CPU ms':>7} {'req/s':>7} {'inst/s':>7} {'own':>6}")  # fmt: skip
    figures = {}
    for m, r in results.items():
        print(f"{m:10} {'bare':9} {r['bare_p50_ms']:8.2f} {'':8} {'':8} {'':8} "
              f"{r['bare_cpu_ms']:7.2f}   (back to back)")  # fmt: skip
        print(f"{m:10} {'bare':9} {r['paced_p50_ms']:8.2f} {'':8} {'':8} {'':8} "
              f"{r['paced_cpu_ms']:7.2f}   (paced: {r['paced_gap_ms']:.2f} ms idle between "
              "calls, as c1 left the server)")  # fmt: skip
        for leg in ("c1", "c8", "c32", "batch256"):
            x = r[leg]
            inst = x["rps"] * (256 if leg == "batch256" else 1)
            failed = f"  ({x['failed']} failed)" if x["failed"] else ""
            print(f"{m:10} {leg:9} {x['p50_ms']:8.2f} {x['p99_ms']:8.2f} {x['server_p50_ms']:8.2f} "
                  f"{x['model_p50_ms']:8.2f} {x['cpu_ms']:7.2f} {x['rps']:7.1f} {inst:7.0f} "
                  f"{x['own_p50_ms']:6.2f}{failed}")  # fmt: skip
        c1 = r["c1"]
        one_ips = 1e3 / c1["p50_ms"]
        batch_ips = 256e3 / r["batch256"]["p50_ms"]
        figures[m] = {
            "overhead_request_p50_ms": c1["own_p50_ms"],
            "overhead_request_p99_ms": c1["own_p99_ms"],
            "overhead_app_paced_p50_ms": c1["server_p50_ms"] - r["paced_p50_ms"],
            "overhead_app_p50_ms": c1["server_p50_ms"] - r["bare_p50_ms"],
            "overhead_cpu_paced_ms": c1["cpu_ms"] - r["paced_cpu_ms"],
            "overhead_cpu_ms": c1["cpu_ms"] - r["bare_cpu_ms"],
            "overhead_client_p50_ms": c1["p50_ms"] - r["bare_p50_ms"],
            "batch_over_one": batch_ips / one_ips,
        }  # fmt: skip
        f = figures[m]
        print(f"{m:10} server overhead over the bare predictor, one instance, c1 (target <= 2 ms):"
              f"\n{'':10}   {f['overhead_request_p50_ms']:.2f} ms at p50 within each request (in "
              f"app less its own smoothing and forward; p99 {f['overhead_request_p99_ms']:.2f})"
              f"\n{'':10}   {f['overhead_app_paced_p50_ms']:.2f} ms in app p50 - paced bare p50, "
              f"{f['overhead_cpu_paced_ms']:.2f} ms of server CPU a request - paced bare CPU"
              f"\n{'':10}   {f['overhead_app_p50_ms']:.2f} ms in app p50 - back-to-back bare p50, "
              f"{f['overhead_cpu_ms']:.2f} ms CPU; {f['overhead_client_p50_ms']:.2f} ms client "
              f"p50 - back-to-back bare"
              f"\n{'':10}   256-batch {batch_ips:.0f} inst/s = {batch_ips / one_ips:.1f}x "
              f"one-instance {one_ips:.0f} (target >= 20x)")  # fmt: skip
    print(f"server process memory: RSS {mem_start[0]:.0f} MiB after loading, {mem_end[0]:.0f} MiB "
          f"after the load, peak {mem_end[1]:.0f} MiB")  # fmt: skip
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    if args.json:
        out = {"results": results, "figures": figures, "uvicorn": uv,
               "memory_mib": {"rss_loaded": mem_start[0], "rss_end": mem_end[0],
                              "peak": mem_end[1]}}  # fmt: skip
        Path(args.json).write_text(json.dumps(out, indent=2))
    failed = sum(r[leg]["failed"] for r in results.values() for leg in ("c1", "c8", "c32"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
