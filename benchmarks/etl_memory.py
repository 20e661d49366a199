"""Peak memory of ``drivecast etl`` on 4 and on 16 segments: it must be flat (16 within 1.25x of 4).

Each run is the real command line in a subprocess, embeddings on (FRONT, resnet18, seeded
RANDOM weights: no download, memory does not depend on weight values), into a fresh store.

How memory is measured:
- ``peak RSS``: ``ru_maxrss`` from ``os.wait4`` on the child, the kernel's exact high-water mark
  of resident memory of the largest single process in the child's tree (Linux reports the max
  over the child and its waited-for descendants, not their sum). For the default in-process
  runner that is the whole ETL.
- ``tree RSS`` / ``tree PSS``: the child and every descendant, sampled from /proc every 0.1 s,
  summed; the peak of the sums is reported. This is the figure for the multi-process
  DirectRunner (``--multi``), whose SDK workers are separate processes. RSS counts pages shared
  between processes (libraries, copy-on-write) once per process, PSS divides them among the
  sharers, so PSS sums to the real footprint; sampling can miss a spike shorter than 0.1 s.

    .venv/bin/python benchmarks/etl_memory.py             # 4 and 16 segments x 199 frames
    .venv/bin/python benchmarks/etl_memory.py --multi     # also DirectRunner, 2 worker processes
    .venv/bin/python benchmarks/etl_memory.py --quick     # 4 and 16 segments x 10 frames
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from etl import DEFAULT_CACHE, world_dir  # benchmarks/etl.py: the cached synthetic input

DRIVECAST = str(Path(sys.executable).with_name("drivecast"))
MULTI = [
    "--",
    "--runner=DirectRunner",
    "--direct_running_mode=multi_processing",
    "--direct_num_workers=2",
]
_PAGE = os.sysconf("SC_PAGE_SIZE")


def tree_pids(root: int) -> list[int]:
    """``root`` and all its live descendants (from /proc/PID/task/TID/children)."""
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except OSError:  # exited meanwhile
            continue
    return out


def rss_pss(pid: int) -> tuple[int, int]:
    """(RSS, PSS) bytes of one process; (0, 0) when it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            rss = int(f.read().split()[1]) * _PAGE
        pss = 0
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    pss = int(line.split()[1]) * 1024
                    break
        return rss, pss
    except (OSError, ValueError, IndexError):
        return 0, 0


def measured_run(cmd: list[str], interval_s: float = 0.1) -> dict[str, float]:
    """Run ``cmd``; its wall time, exact peak RSS (wait4) and sampled peak tree RSS/PSS sums."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    peak = {"tree_rss": 0, "tree_pss": 0, "processes": 0}
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            pids = tree_pids(proc.pid)
            sizes = [rss_pss(p) for p in pids]
            peak["tree_rss"] = max(peak["tree_rss"], sum(r for r, _ in sizes))
            peak["tree_pss"] = max(peak["tree_pss"], sum(p for _, p in sizes))
            peak["processes"] = max(peak["processes"], len(pids))
            done.wait(interval_s)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    # Drain the pipes on threads so a chatty child never blocks, then reap it with wait4
    # (its own rusage, not the sum over every child this process has had).
    out: dict[str, bytes] = {}
    readers = [
        threading.Thread(target=lambda k=k, s=s: out.__setitem__(k, s.read()))
        for k, s in (("stdout", proc.stdout), ("stderr", proc.stderr))
    ]
    for r in readers:
        r.start()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    done.set()
    sampler.join()
    for r in readers:
        r.join()
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} exited {proc.returncode}:\n{out['stderr'].decode()[-3000:]}"
        )
    return {
        "seconds": seconds,
        "maxrss": usage.ru_maxrss * 1024,  # Linux reports KiB
        "tree_rss": peak["tree_rss"],
        "tree_pss": peak["tree_pss"],
        "processes": peak["processes"],
    }


def inputs_for(world: Path, tars_per_split: int) -> list[str]:
    return [
        str(world / f"{split}_{t:04d}.tar")
        for split in ("training", "validation")
        for t in range(tars_per_split)
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE)
    p.add_argument("--frames", type=int, default=199)
    p.add_argument("--image-width", type=int, default=480)
    p.add_argument("--model", default="resnet18")
    p.add_argument("--multi", action="store_true", help="also the multi-process DirectRunner")
    p.add_argument("--quick", action="store_true", help="smoke run: 10 frames per segment")
    args = p.parse_args(argv)
    if args.quick:
        args.frames = 10

    # 8 tars of 2 segments: 4 segments = the two *_0000 tars, 16 = all of them.
    world = world_dir(args.cache, 4, 2, args.frames, args.image_width)
    sizes = {4: inputs_for(world, 1), 16: inputs_for(world, 4)}
    runners = {"in-process (FnApiRunner)": []}
    if args.multi:
        runners["DirectRunner multi_processing x2"] = MULTI
    scratch = tempfile.mkdtemp(prefix="bench-mem-", dir=args.cache)
    results: dict[tuple[str, int], dict[str, float]] = {}
    try:
        for runner, extra in runners.items():
            for n, inputs in sizes.items():
                store = os.path.join(scratch, f"store-{len(results)}")
                cmd = [DRIVECAST, "etl", "--input", *inputs, "--store", store]
                cmd += ["--cameras", "FRONT", "--embedding-model", args.model]
                cmd += ["--weights", "random", *extra]
                results[runner, n] = measured_run(cmd)
                shutil.rmtree(store, ignore_errors=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    mib = 1 << 20
    print(
        f"input: {world} (segments x {args.frames} frames, FRONT {args.image_width} px) | "
        f"{args.model}, weights RANDOM (seeded) | load average {os.getloadavg()[0]:.2f}"
    )
    for runner in runners:
        a, b = results[runner, 4], results[runner, 16]
        print(f"  {runner}:")
        for n, r in ((4, a), (16, b)):
            print(
                f"    {n:2d} segments: {r['seconds']:6.1f} s | peak RSS (largest process) "
                f"{r['maxrss'] / mib:7.0f} MiB | tree peak RSS {r['tree_rss'] / mib:7.0f} MiB, "
                f"PSS {r['tree_pss'] / mib:7.0f} MiB ({r['processes']} processes)"
            )
        key = "maxrss" if runner.startswith("in-process") else "tree_pss"
        label = "peak RSS" if key == "maxrss" else "tree peak PSS"
        print(f"    16 / 4 {label}: {b[key] / a[key]:.3f}  (target <= 1.25)")
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
