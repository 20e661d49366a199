"""Throughput of ``drivecast synth``: frames per second of the whole path on one core.

Simulate + render (five cameras) + Frame serialisation + tfrecord/tar/sidecar writing, as
``write_world`` does it, with OpenCV and BLAS held to one thread and the process pinned to one
CPU. The renderer is wrapped to time it, so the share spent rendering and the per-frame cost of
everything else are reported beside the total.

    .venv/bin/python benchmarks/synth.py --frames 199 --segments 1 --width 480
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402

from pipelines.synthetic.render import render_frame  # noqa: E402
from pipelines.synthetic.writer import write_world  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=199, help="frames per segment")
    parser.add_argument("--segments", type=int, default=1, help="segments per tar (x2 splits)")
    parser.add_argument("--width", type=int, default=480, help="image width in pixels")
    parser.add_argument("--cameras", default="all", choices=("all", "FRONT"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    render_s = 0.0

    def timed_render(*a, **kw):
        nonlocal render_s
        t = time.perf_counter()
        out = render_frame(*a, **kw)
        render_s += time.perf_counter() - t
        return out

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_world(
            tmp,
            tars=1,
            segments_per_tar=args.segments,
            frames=args.frames,
            seed=args.seed,
            image_width=args.width,
            cameras=args.cameras,
            render=timed_render,
        )
        total_s = time.perf_counter() - t0
        size_mb = sum(p.stat().st_size for p in os.scandir(tmp) if p.is_file()) / 1e6
    n = 2 * args.segments * args.frames
    print(
        f"synth: {n} frames ({args.cameras} cameras, {args.width} px) in {total_s:.2f} s on one "
        f"core: {n / total_s:.1f} frames/s; rendering {100 * render_s / total_s:.0f}% "
        f"({1e3 * render_s / n:.2f} ms/frame), the rest {1e3 * (total_s - render_s) / n:.2f} "
        f"ms/frame (simulate, labels, serialise, write); tars {size_mb:.1f} MB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
