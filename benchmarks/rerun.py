"""A rerun of ``drivecast etl`` on unchanged input against the first run (target >= 20x faster).

Both runs go through the real command line in a subprocess (``.venv/bin/drivecast etl ...``),
so interpreter start-up and imports count. The first run embeds FRONT images with resnet18 and
seeded RANDOM weights (no download; throughput does not depend on weight values) into a fresh
store; the rerun on the same input and store must find nothing to do. The images embedded by
the rerun are read from its summary ("images embedded this run") and the store's embedding
count is checked unchanged. The rerun is repeated (cheap) and its median reported.

    .venv/bin/python benchmarks/rerun.py              # 4 segments x 199 frames, FRONT 480 px
    .venv/bin/python benchmarks/rerun.py --quick      # 4 segments x 10 frames
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from etl import DEFAULT_CACHE, world_dir  # benchmarks/etl.py: the cached synthetic input

DRIVECAST = str(Path(sys.executable).with_name("drivecast"))


def etl_command(inputs: list[str], store: str, model: str) -> list[str]:
    return [
        DRIVECAST,
        "etl",
        "--input",
        *inputs,
        "--store",
        store,
        "--cameras",
        "FRONT",
        "--embedding-model",
        model,
        "--weights",
        "random",
    ]


def timed_cli(cmd: list[str]) -> tuple[float, dict[str, str]]:
    """(wall seconds, summary rows) of one CLI run; raises when it fails."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    rows = dict(re.findall(r"^  (\S.*?)\s{2,}(\S+)$", proc.stdout, flags=re.M))
    return seconds, rows


def store_embeddings(store: str) -> int:
    from feature_store.catalog import connect

    return connect(store).execute("SELECT count(*) FROM embeddings").fetchall()[0][0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE)
    p.add_argument("--frames", type=int, default=199)
    p.add_argument("--image-width", type=int, default=480)
    p.add_argument("--model", default="resnet18")
    p.add_argument("--repeats", type=int, default=3, help="reruns (the first run is done once)")
    p.add_argument("--quick", action="store_true", help="smoke run: 4 segments x 10 frames")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats = 10, 1

    # The world of etl_memory.py (8 tars of 2 segments); its two *_0000 tars: 4 segments.
    world = world_dir(args.cache, 4, 2, args.frames, args.image_width)
    inputs = [str(world / f"{split}_0000.tar") for split in ("training", "validation")]
    scratch = tempfile.mkdtemp(prefix="bench-rerun-", dir=args.cache)
    store = os.path.join(scratch, "store")
    try:
        cmd = etl_command(inputs, store, args.model)
        first, first_rows = timed_cli(cmd)
        in_store = store_embeddings(store)
        reruns = []
        for _ in range(args.repeats):
            seconds, rows = timed_cli(cmd)
            reruns.append(seconds)
            embedded_again = int(rows.get("images embedded this run", "-1"))
            processed_again = int(rows.get("processed this run", "-1"))
        after = store_embeddings(store)
        # Floor: the same interpreter's start-up with the CLI's light imports (no ETL run).
        t0 = time.perf_counter()
        subprocess.run([DRIVECAST, "--help"], capture_output=True, check=True)
        help_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    rerun = statistics.median(reruns)
    n_seg = 4
    print(
        f"input: {world} ({n_seg} segments x {args.frames} frames, FRONT {args.image_width} px) | "
        f"{args.model}, weights RANDOM (seeded) | load average {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  first run  {first:7.2f} s  (images embedded "
        f"{first_rows.get('images embedded this run')}, "
        f"embeddings in store {in_store})"
    )
    print(
        f"  rerun      {rerun:7.2f} s  median of {len(reruns)} "
        f"({' '.join(f'{x:.2f}' for x in reruns)}); `drivecast --help` alone {help_s:.2f} s"
    )
    print(f"  ratio      {first / rerun:7.1f}x  (target >= 20x)")
    print(
        f"  rerun: images embedded {embedded_again}, segments processed {processed_again}, "
        f"embeddings in store {after} (was {in_store})"
    )
    ok = embedded_again == 0 and processed_again == 0 and after == in_store
    print("  zero work on rerun: " + ("yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
