"""Scale-out figures: the ETL on a local dask cluster (1 and 2 workers) against the in-process
run, and a DuckDB query on an S3 store (a local moto_server) against the same store on disk.

ETL legs, each into a fresh local store, on the same synthetic world (cached under --cache):

- ``in-process``: Beam's FnApiRunner in this process (the default runner);
- ``dask 1 worker`` / ``dask 2 workers``: ``--runner dask`` against a cluster of a scheduler and
  N single-thread worker processes started before the legs; its start-up and a first warm-up
  run on one tar (the workers' imports) are reported apart, not in the legs' times:
  ``make cluster`` pays them once.

Figures: wall seconds (median over --repeats, legs alternated so that load from other
processes hits all alike), frames/s, the ratio of each leg to in-process, and the
distributed runner's per-unit overhead: (dask 1 worker - in-process) / units, where both do
the same work one unit at a time.

Query legs: ``catalog.connect`` + a grouped aggregate over ``frames`` on the local store and
on the same rows written by the ETL to ``s3://`` on moto_server (loopback, so this measures
the fsspec and request path, not a network), median over --query-repeats.

    .venv/bin/python benchmarks/scale.py              # 8 segments x 100 frames, FRONT 160 px
    .venv/bin/python benchmarks/scale.py --quick      # 4 x 30, 1 repeat
    .venv/bin/python benchmarks/scale.py --cameras FRONT   # with embeddings (resnet18, random)
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
# The S3 server launcher the tests use (moto[server] is a dev dependency).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "helpers"))

from etl import world_dir  # noqa: E402 (benchmarks/etl.py: the cached synthetic worlds)

QUERY = (
    "SELECT split, segment, count(*) AS frames, avg(speed_long_mps) AS v, "
    "max(abs(accel_long_mps2)) AS a FROM frames GROUP BY ALL ORDER BY ALL"
)


def etl_config(world: Path, store: str, cameras: str, **kw):
    from pipelines.config import ETLConfig

    embed = {"embedding_model": "resnet18", "weights": "random"} if cameras != "none" else {}
    return ETLConfig(input=[str(world / "*.tar")], store=store, cameras=cameras, **embed, **kw)


def run_leg(world: Path, root: str, leg: str, cameras: str, address: str | None) -> float:
    from pipelines import etl

    store = tempfile.mkdtemp(prefix="store-", dir=root)
    kw = {"runner": "dask", "dask_address": address} if address else {}
    t0 = time.perf_counter()
    summary = etl.run(etl_config(world, store, cameras, **kw))
    seconds = time.perf_counter() - t0
    if not summary.complete:
        raise SystemExit(f"{leg}: the run is incomplete")
    shutil.rmtree(store, ignore_errors=True)
    return seconds


def etl_legs(world: Path, root: str, repeats: int, cameras: str) -> dict[str, list[float]]:
    from pipelines.dask_cluster import LocalCluster

    times: dict[str, list[float]] = {"in-process": [], "dask 1 worker": [], "dask 2 workers": []}
    clusters = {}
    for n in (1, 2):
        t0 = time.perf_counter()
        clusters[n] = LocalCluster(workers=n, directory=os.path.join(root, f"cluster{n}")).start()
        print(f"  cluster of {n} worker(s) started in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)  # fmt: skip
    try:
        # A fresh worker's first unit imports Beam, pyarrow (and torch): paid once per cluster
        # (make cluster), so it is reported apart and not in the legs.
        first_tar = sorted(world.glob("*.tar"))[:1]
        for n, cluster in clusters.items():
            t0 = time.perf_counter()
            warm = etl_config(world, tempfile.mkdtemp(prefix="warm-", dir=root), cameras,
                              runner="dask", dask_address=cluster.address)  # fmt: skip
            from pipelines import etl

            etl.run(warm.model_copy(update={"input": [str(p) for p in first_tar]}))
            print(f"  warm-up of the {n}-worker cluster ({first_tar[0].name}): "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)  # fmt: skip
        for r in range(repeats):
            for leg, n in (("in-process", 0), ("dask 1 worker", 1), ("dask 2 workers", 2)):
                address = clusters[n].address if n else None
                seconds = run_leg(world, root, leg, cameras, address)
                times[leg].append(seconds)
                print(f"  repeat {r + 1} {leg}: {seconds:.1f} s", file=sys.stderr)
    finally:
        for c in clusters.values():
            c.stop()
    return times


def query_legs(world: Path, root: str, repeats: int) -> dict[str, list[float]]:
    from s3_server import moto_server

    from feature_store import catalog
    from pipelines import etl

    local = os.path.join(root, "query-store")
    etl.run(etl_config(world, local, "none", previews=False))
    times: dict[str, list[float]] = {}
    servers = moto_server(os.path.join(root, "moto.log"))
    server = next(servers)
    try:
        remote = server.bucket() + "/store"
        etl.run(etl_config(world, remote, "none", previews=False))
        answers = {}
        for _ in range(repeats):
            for leg, store in (("local", local), ("s3 (moto)", remote)):
                t0 = time.perf_counter()
                with catalog.connect(store) as con:
                    t1 = time.perf_counter()
                    answers[leg] = con.execute(QUERY).fetchall()
                    t2 = time.perf_counter()
                times.setdefault(f"{leg} connect (views)", []).append(t1 - t0)
                times.setdefault(f"{leg} query", []).append(t2 - t1)
        if answers["local"] != answers["s3 (moto)"]:
            raise SystemExit("the S3 store answers differently from the local one")
    finally:
        servers.close()
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default="data/bench")
    parser.add_argument("--tars", type=int, default=2)
    parser.add_argument("--segments-per-tar", type=int, default=2)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--cameras", choices=["none", "FRONT"], default="none",
                        help="none: numbers and previews; FRONT: also embeddings")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--query-repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.tars, args.segments_per_tar, args.frames, args.repeats = 1, 2, 30, 1
        args.query_repeats = 3
    world = world_dir(args.cache, args.tars, args.segments_per_tar, args.frames, args.width)
    units = 2 * args.tars * args.segments_per_tar
    frames = units * args.frames
    root = tempfile.mkdtemp(prefix="scale-bench-")
    try:
        print(f"ETL of {units} segments x {args.frames} frames (cameras={args.cameras}), "
              f"{args.repeats} repeats; load average {os.getloadavg()[0]:.1f}")  # fmt: skip
        etl_times = etl_legs(world, root, args.repeats, args.cameras)
        base = statistics.median(etl_times["in-process"])
        print(f"{'leg':<16} {'median s':>9} {'frames/s':>9} {'x in-process':>13}")
        for leg, ts in etl_times.items():
            m = statistics.median(ts)
            print(f"{leg:<16} {m:>9.2f} {frames / m:>9.1f} {base / m:>13.2f}")
        one = statistics.median(etl_times["dask 1 worker"])
        print(f"dask per-unit overhead (1 worker - in-process) / {units} units: "
              f"{(one - base) / units:.2f} s")  # fmt: skip
        q = query_legs(world, root, args.query_repeats)
        print(f"DuckDB: connect (one view per table) and a grouped aggregate over frames, "
              f"median of {args.query_repeats}:")  # fmt: skip
        for leg, ts in q.items():
            m = statistics.median(ts)
            local = statistics.median(q[leg.replace("s3 (moto)", "local")])
            print(f"{leg:<24} {m * 1000:>9.1f} ms {m / local:>6.2f}x local")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
