"""The ETL with every camera embedded, this tree against another checkout (before/after).

Both legs run ``drivecast etl --cameras all --embedding-model resnet18 --weights random`` on
the same cached synthetic world into a fresh store, in a fresh interpreter (``python -m
drivecast``) whose ``PYTHONPATH`` is the tree under test, so start-up and imports count as a
user meets them. The baseline is the code of ``--against`` (a checkout, e.g. ``git worktree
add /tmp/base <commit>``); run from the repository root. Repetitions alternate which leg goes
first, so that load from other processes hits both alike; medians and the median of the
per-repetition ratios are reported, of wall time and of the run's CPU time (user + system of
the child, from ``getrusage``: less sensitive to other processes' load than wall time). Each
run's summary must show the same frames and embeddings, and the two stores' frames are checked
to agree.

    .venv/bin/python benchmarks/etl_cameras.py --against /tmp/base       # 4 x 40 frames, 480 px
    .venv/bin/python benchmarks/etl_cameras.py --against /tmp/base --quick  # 4 x 8, 1 repeat
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from etl import DEFAULT_CACHE, world_dir  # benchmarks/etl.py: the cached synthetic input

HERE = str(Path(__file__).resolve().parent.parent)


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_etl(tree: str, inputs: list[str], store: str) -> tuple[float, float, dict[str, str]]:
    """(wall seconds, CPU seconds, summary rows) of one ETL run of ``tree``'s code."""
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", *inputs, "--store", store,
           "--cameras", "all", "--embedding-model", "resnet18", "--weights", "random"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": tree}
    c0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    seconds, cpu = time.perf_counter() - t0, _children_cpu() - c0
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: etl exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return seconds, cpu, dict(re.findall(r"^  (\S.*?)\s{2,}(\S+)$", proc.stdout, flags=re.M))


def frames_of(store: str) -> list[tuple]:
    import duckdb

    glob = os.path.join(store, "frames", "*", "*.parquet")
    sql = f"SELECT segment, timestamp_micros, speed_long_mps FROM '{glob}' ORDER BY 1, 2"
    return duckdb.sql(sql).fetchall()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", required=True, help="a checkout of the baseline code")
    p.add_argument("--cache", default=DEFAULT_CACHE)
    p.add_argument("--frames", type=int, default=40, help="frames per segment (4 segments)")
    p.add_argument("--image-width", type=int, default=480)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="smoke run: 4 x 8 frames, 1 repeat")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats = 8, 1
    trees = {"after": HERE, "before": str(Path(args.against).resolve())}
    world = world_dir(args.cache, 1, 2, args.frames, args.image_width, cameras="all")
    inputs = [str(world / "*.tar")]
    scratch = tempfile.mkdtemp(prefix="bench-etl-cameras-", dir=args.cache)
    times: dict[str, list[float]] = {leg: [] for leg in trees}
    cpus: dict[str, list[float]] = {leg: [] for leg in trees}
    rows: dict[str, dict[str, str]] = {}
    try:
        for rep in range(args.repeats):
            order = list(trees) if rep % 2 == 0 else list(reversed(trees))
            for leg in order:
                store = os.path.join(scratch, f"{leg}-{rep}")
                seconds, cpu, rows[leg] = run_etl(trees[leg], inputs, store)
                times[leg].append(seconds)
                cpus[leg].append(cpu)
            same = frames_of(os.path.join(scratch, f"after-{rep}")) == frames_of(
                os.path.join(scratch, f"before-{rep}")
            )
            for leg in trees:
                shutil.rmtree(os.path.join(scratch, f"{leg}-{rep}"), ignore_errors=True)
            if not same:
                raise RuntimeError("the two trees' stores hold different frames")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    keys = ("frames written this run", "embeddings written this run", "camera images (previews)")
    for key in keys:
        if rows["after"].get(key) != rows["before"].get(key):
            raise RuntimeError(f"{key}: after {rows['after'].get(key)}, before "
                               f"{rows['before'].get(key)}")  # fmt: skip
    images = rows["after"]["embeddings written this run"]
    print(
        f"input: {world} (4 segments x {args.frames} frames, 5 cameras at {args.image_width} px, "
        f"{images} images embedded with resnet18 random) | load average "
        f"{os.getloadavg()[0]:.2f} | {args.repeats} repetitions, alternating"
    )
    for what, values in (("wall", times), ("CPU", cpus)):
        for leg, tree in trees.items():
            ts = values[leg]
            print(f"  {what:<4} {leg:<7} {statistics.median(ts):7.2f} s median "
                  f"({' '.join(f'{t:.2f}' for t in ts)})  {tree}")  # fmt: skip
        ratios = [a / b for a, b in zip(values["after"], values["before"], strict=True)]
        print(f"  {what:<4} after / before  {statistics.median(ratios):.3f} (median of "
              f"per-repetition ratios {' '.join(f'{r:.3f}' for r in ratios)})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
