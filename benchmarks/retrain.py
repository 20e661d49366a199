"""A retraining cycle after one new tar against the first full cycle (``drivecast retrain``).

Every cycle goes through the real command line in a subprocess, so start-up and imports count.
The first cycle ETLs a fresh store (FRONT embedded with resnet18 and seeded RANDOM weights: no
download, and throughput does not depend on weight values), builds the dataset, trains the
default challengers (``lstm_12`` and ``lightgbm``, ``--quick``), makes the frozen benchmark and
promotes the first champion. Then one new world (a training and a validation tar) arrives and
the second cycle runs: its ETL must read only the new tar's segments and embed only their
images (read back from the ``runs`` table: segments, frames and embeddings added), then it
trains the champion's kind and ``lightgbm`` on the whole new dataset (training is not
incremental: the model is refit) and judges them on the frozen benchmark. A third cycle
finds nothing new. Printed: each cycle's wall time and steps, and the ratios to the first.

    .venv/bin/python benchmarks/retrain.py            # 4 tars x 4 segments x 199 frames, + 1 tar
    .venv/bin/python benchmarks/retrain.py --quick    # 3 tars x 2 segments x 40 frames, + 1 tar

(per split: each tar of the initial world and the new one is a training and a validation tar)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def write(out: Path, tars: int, segments: int, frames: int, seed: int) -> None:
    from pipelines.synthetic.writer import write_world

    write_world(out, tars=tars, segments_per_tar=segments, frames=frames, seed=seed,
                image_width=160, cameras="FRONT")  # fmt: skip


def cycle(config: Path, n: int) -> float:
    """Wall seconds of one ``drivecast retrain --config`` in a subprocess (its log beside the
    config, ``cycle-<n>.log``)."""
    cmd = [sys.executable, "-m", "drivecast", "retrain", "--config", str(config)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    seconds = time.perf_counter() - t0
    config.with_name(f"cycle-{n}.log").write_text(proc.stderr)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 tars x 2 segments x 40 frames")
    ap.add_argument("--tars", type=int, default=4, help="initial tars per split")
    ap.add_argument("--segments-per-tar", type=int, default=4)
    ap.add_argument("--frames", type=int, default=199)
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args()
    if args.quick:
        args.tars, args.segments_per_tar, args.frames = 3, 2, 40
    from retraining.runs import read_runs

    tmp = Path(tempfile.mkdtemp(prefix="bench-retrain-"))
    try:
        write(tmp / "in" / "w0", args.tars, args.segments_per_tar, args.frames, seed=0)
        config = tmp / "cycle.yaml"
        config.write_text(yaml.safe_dump({
            "input": [str(tmp / "in" / "*" / "*.tar")], "store": str(tmp / "store"),
            "models_dir": str(tmp / "models"),
            "etl": {"cameras": "FRONT", "embedding_model": "resnet18", "weights": "random"},
            "training": {"quick": True, "threads": 1},
        }))  # fmt: skip
        first = cycle(config, 1)
        write(tmp / "in" / "w1", 1, args.segments_per_tar, args.frames, seed=1)  # the new tar
        second = cycle(config, 2)
        third = cycle(config, 3)
        runs = read_runs(str(tmp / "store"))
        load = os.getloadavg()[0]
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"retraining cycles, {args.tars} tar(s) per split x {args.segments_per_tar} segments x "
          f"{args.frames} frames, then 1 new tar per split (FRONT resnet18 random, --quick "
          f"models, 1 torch thread); load average {load:.1f}")  # fmt: skip
    print(f"{'cycle':<22}{'wall s':>8}{'ratio':>7}{'+segments':>10}{'+frames':>8}"
          f"{'+embeddings':>12}  decision   steps (s)")  # fmt: skip
    for name, wall, r in zip(("first (full)", "after one new tar", "nothing new"),
                             (first, second, third), runs, strict=True):  # fmt: skip
        steps = " ".join(f"{k} {v:.1f}" for k, v in r.steps.items())
        print(f"{name:<22}{wall:>8.1f}{wall / first:>7.2f}{r.segments_added:>10}"
              f"{r.frames_added:>8}{r.embeddings_added:>12}  {r.decision:<10} {steps}")  # fmt: skip
    new_frames = 2 * args.segments_per_tar * args.frames
    ok = runs[1].frames_added == new_frames and runs[1].embeddings_added == new_frames
    print(f"second cycle read and embedded only the new tar's {new_frames} frames: "
          f"{'yes' if ok else 'NO'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
