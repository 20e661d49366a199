"""Replay throughput: ``simulation.replay`` (all events stepped together, one batched forward
per step) against the model's bare batched forward on the same windows.

Builds (once, under ``data/bench/simulate/``) a synthetic store of 2 x ``--segments`` segments
x 199 frames, numbers only, and a full-size ``lstm_12`` (3 epochs: the forward's cost depends
on the model's size, not on its training) and ``idm``, unless ``--store`` and ``--models``
name existing ones. Then, per model and per ``--copies`` (each test event replayed that many
times at once, so the batch is events x copies followers: a larger simulation's batch):

- the replay: best of ``--repeat`` runs, follower-steps per second (a follower-step: one
  follower moved one frame by the model);
- the bare forward: the replay's own smoothed windows of every step (kept by the replay)
  through ``Predictor.forward`` in the same batches, of the first predicted step as the replay
  asks it (``steps=1``), best of ``--repeat`` (the legs alternate);
- the ratio replay time / bare forward time: the replay's overhead (the smoothing, the
  gathers, the kinematics, the bookkeeping);
- the full forward (all 5 predicted steps, what the replay ran before it asked for one) over
  the same windows, and its time over the bare forward's: what asking for one step saves.

    .venv/bin/python benchmarks/simulate.py             # copies 1 and 64
    .venv/bin/python benchmarks/simulate.py --quick     # 2 segments per split, copies 1 and 8
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CACHE = REPO / "data" / "bench" / "simulate"
MODELS = ("lstm_12", "idm")


def build(root: Path, segments: int) -> tuple[str, str]:
    """The cached store and registry (made on first use)."""
    store, models = root / "store", root / "models"
    if (models / "idm").is_dir():
        return str(store), str(models)
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.synthetic.writer import write_world
    from training.config import TrainingConfig
    from training.session import TrainingSession

    write_world(root / "world", tars=1, segments_per_tar=segments, frames=199, seed=0,
                image_width=160, cameras="FRONT")  # fmt: skip
    tars = [str(p) for p in sorted((root / "world").glob("*.tar"))]
    etl.run(ETLConfig(input=tars, store=str(store), cameras="none", previews=False))
    cfg = TrainingConfig(store=str(store), models_dir=str(models), epochs=3, threads=1)
    session = TrainingSession(cfg)
    for name in MODELS:
        session.train(name)
    return str(store), str(models)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store")
    ap.add_argument("--models")
    ap.add_argument("--cache", default=str(DEFAULT_CACHE))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--segments", type=int, default=None, help="per split (default 6; quick 2)")
    ap.add_argument("--copies", type=int, nargs="+", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--min-event-s", type=float, default=5.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args(argv)
    import numpy as np
    import torch

    from feature_store.datasets import find_dataset
    from serving.predictor import load_predictor
    from simulation.replay import replay
    from simulation.store_io import load_events
    from training.registry import Registry

    torch.set_num_threads(args.threads)
    segments = args.segments or (2 if args.quick else 6)
    copies = args.copies or ([1, 8] if args.quick else [1, 64])
    if args.store and args.models:
        store, models = args.store, args.models
    else:
        store, models = build(Path(args.cache) / f"s{segments}", segments)
    registry = Registry(models)
    for name in MODELS:
        p = load_predictor(registry.resolve(name), store, registry)
        keys = find_dataset(p.entry.meta(), store).frame_keys()
        tests = sorted({s for s, d in zip(keys.column("segment").to_pylist(),
                                          keys.column("dataset_split").to_pylist(), strict=True)
                        if d == "test"})  # fmt: skip
        events = load_events(store, tests, list(p.inputs), args.min_event_s, p.history + 1)
        for k in copies:
            batch = events * k
            best = bare = full = float("inf")
            for _ in range(args.repeat):  # the legs alternate, so load hits all alike
                t0 = time.perf_counter()
                out = replay(p, batch, 2.6, keep_windows=True)
                best = min(best, time.perf_counter() - t0)
                t0 = time.perf_counter()
                for xs in out.windows:
                    p.forward(xs, steps=1)
                bare = min(bare, time.perf_counter() - t0)
                t0 = time.perf_counter()
                for xs in out.windows:
                    p.forward(xs)
                full = min(full, time.perf_counter() - t0)
            sizes = [len(w) for w in out.windows]
            print(
                f"{name}: {len(events)} events x {k} copies, {out.follower_steps} follower-steps "
                f"in {len(sizes)} batched forwards (mean batch {np.mean(sizes):.1f}): replay "
                f"{out.follower_steps / best:,.0f} steps/s ({best * 1e3:.1f} ms), bare forward "
                f"{out.follower_steps / bare:,.0f} steps/s ({bare * 1e3:.1f} ms), "
                f"ratio {best / bare:.2f}x; full forward {out.follower_steps / full:,.0f} "
                f"steps/s ({full / bare:.2f}x the bare); load {os.getloadavg()[0]:.1f}"
            )


if __name__ == "__main__":
    main()
