"""Time of a dataset build against a plain read of the same columns from the store.

Writes a store of ``--segments`` x ``--frames`` frames (every FRAMES column, synthetic values,
through feature_store.store.write_table; half the segments ``training``, half ``validation``),
then times, alternating so that load from other processes hits both alike:

- build: ``build_dataset(store, recipe, force=True)``: the windowed, smoothed SQL, the fetch,
  the numpy gather and the writing of the arrays and manifest;
- baseline: ``SELECT <the recipe's columns and keys> FROM frames`` fetched to numpy.

Medians of ``--repeat`` runs are printed with their ratio.

    .venv/bin/python benchmarks/dataset_build.py --segments 500 --frames 200 --recipe corrected
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np
import pyarrow as pa

from feature_store import catalog, kinematics, store
from feature_store.datasets import build_dataset, source_columns
from feature_store.recipes import get_recipe
from feature_store.schema import FRAMES

STEP_MICROS = 100_000


def segment_rows(segment: str, split: str, n: int, rng: np.random.Generator) -> pa.Table:
    """``n`` frames of one segment: every FRAMES column, a smooth random drive."""
    t = STEP_MICROS * np.arange(n, dtype=np.int64)
    cols: dict[str, pa.Array] = {}
    for c in FRAMES.columns:
        if pa.types.is_floating(c.type):
            cols[c.name] = pa.array(np.cumsum(rng.normal(0.0, 0.1, n)))
        elif pa.types.is_boolean(c.type):
            cols[c.name] = pa.array(rng.random(n) < 0.8)
        elif pa.types.is_integer(c.type):
            cols[c.name] = pa.array(rng.integers(0, 30, n).astype(np.int32))
        elif pa.types.is_string(c.type):
            cols[c.name] = pa.array(["x"] * n)
        else:  # pose: 16 doubles
            flat = pa.array(np.tile(np.eye(4).ravel(), n))
            cols[c.name] = pa.FixedSizeListArray.from_arrays(flat, 16)
    cols["segment"] = pa.array([segment] * n)
    cols["split"] = pa.array([split] * n)
    cols["timestamp_micros"] = pa.array(t)
    cols["frame_index"] = pa.array(np.arange(n, dtype=np.int32))
    cols["run_index"] = pa.array(kinematics.run_index(t).astype(np.int32))
    return pa.table(cols)


def write_store(root: str, segments: int, frames: int) -> None:
    rng = np.random.default_rng(0)
    for i in range(segments):
        seg = f"segment-{i:05d}"
        split = "training" if i % 2 == 0 else "validation"
        store.write_table(root, FRAMES, seg, segment_rows(seg, split, frames, rng))


def baseline(root: str, columns: list[str]) -> int:
    """``SELECT columns FROM frames`` to numpy arrays; returns the row count."""
    sql = "SELECT " + ", ".join(columns) + " FROM frames"
    with catalog.connect(root) as con:
        table = con.sql(sql).to_arrow_table()
    arrays = [table.column(c).to_numpy(zero_copy_only=False) for c in columns]
    return len(arrays[0])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--segments", type=int, default=500)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--recipe", default="corrected")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--store", help="reuse (or create) this store instead of a temporary one")
    args = p.parse_args(argv)
    recipe = get_recipe(args.recipe)
    with tempfile.TemporaryDirectory(prefix="drivecast-bench-") as tmp:
        root = args.store or os.path.join(tmp, "store")
        if not store.table_files(root, FRAMES):
            t0 = time.perf_counter()
            write_store(root, args.segments, args.frames)
            took = time.perf_counter() - t0
            print(f"wrote {args.segments} x {args.frames} frames in {took:.1f}s")
        out_dir = os.path.join(tmp, "datasets")
        columns = source_columns(recipe)
        build_s, base_s = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            ds = build_dataset(root, recipe, out_dir=out_dir, force=True)
            build_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            n_rows = baseline(root, columns)
            base_s.append(time.perf_counter() - t0)
        b, s = statistics.median(build_s), statistics.median(base_s)
        print(f"recipe {recipe.name}: {n_rows} frames, {len(columns)} columns, windows "
              f"{ds.counts}")  # fmt: skip
        print(f"build    median {b:.3f}s  runs {[round(x, 3) for x in build_s]}")
        print(f"baseline median {s:.3f}s  runs {[round(x, 3) for x in base_s]}")
        print(f"ratio build / baseline {b / s:.2f}")


if __name__ == "__main__":
    main()
