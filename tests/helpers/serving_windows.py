"""A model version's evaluated test windows, read back from the store's ``predictions`` table,
and the store's raw ``frames`` values a client would send for each of them.

The table has one row per window, horizon and target, keyed by the window's segment and the
``timestamp_micros`` of its last observed frame. The instance of a window is the frames of its
run up to that last one, at most ``history`` of them (the window and what the smoothing reads
before it; fewer where the run started later), raw as the ``frames`` table holds them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feature_store import catalog
from feature_store.recipes import RECIPES


@dataclass
class Windows:
    """Evaluated test windows of one model version, in the table's key order."""

    segment: np.ndarray  # (W,) str
    timestamp_micros: np.ndarray  # (W,) int64, the last observed frame
    pred: np.ndarray  # (W, P, K) the table's ``predicted``, targets in the model's order

    def __len__(self) -> int:
        return len(self.segment)

    def take(self, idx) -> Windows:
        return Windows(self.segment[idx], self.timestamp_micros[idx], self.pred[idx])


def table_windows(store: str, entry) -> Windows:
    """The ``predictions`` rows of ``entry`` on its own dataset as windows (W, P, K)."""
    meta = entry.meta()
    targets = meta["target_names"]
    with catalog.connect(store) as con:
        rows = con.execute(
            "SELECT segment, timestamp_micros, horizon, target, predicted FROM predictions "
            "WHERE model = ? AND version = ? AND dataset_id = ? "
            "ORDER BY segment, timestamp_micros, horizon, target",
            [entry.name, entry.version, meta["dataset_id"]],
        ).fetchall()
    keys = sorted({(r[0], r[1]) for r in rows})
    index = {k: i for i, k in enumerate(keys)}
    pred = np.full((len(keys), int(meta["future"]), len(targets)), np.nan)
    for seg, ts, horizon, target, value in rows:
        pred[index[(seg, ts)], horizon - 1, targets.index(target)] = value
    assert keys and not np.isnan(pred).any(), "every window has every horizon and target"
    segment = np.array([k[0] for k in keys], object)
    return Windows(segment, np.array([k[1] for k in keys], np.int64), pred)


def window_sizes(entry) -> tuple[int, int]:
    """``(past, history)`` of a model's recipe: observed frames, and frames an instance carries
    (the observed ones plus those the recipe's trailing smoothing reads before them)."""
    recipe = RECIPES[entry.meta()["recipe"]]
    return recipe.past, recipe.past + recipe.smoothing.preceding


def store_instances(store: str, w: Windows, entry) -> list[dict]:
    """One ``:predict`` instance per window from the store's raw frames (camera models: the
    store's vectors of the observed frames under the model's embedding model id)."""
    meta = entry.meta()
    features, cameras = meta["feature_names"], tuple(meta["cameras"] or ())
    obs = observed_frames(store, w, entry)
    cols = ", ".join(f'"{c}"' for c in features)
    with catalog.connect(store) as con:
        values = {
            (r[0], r[1]): r[2:]
            for r in con.execute(f"SELECT segment, timestamp_micros, {cols} FROM frames").fetchall()
        }
        vectors = {}
        for cam in cameras:
            for seg, ts, vec in con.execute(
                "SELECT segment, timestamp_micros, embedding FROM embeddings "
                "WHERE model_id = ? AND camera = ?",
                [meta["embedding_model_id"], cam],
            ).fetchall():
                vectors[(seg, ts, cam)] = list(vec)
    past = window_sizes(entry)[0]
    out = []
    for seg, times in zip(w.segment, obs, strict=True):
        inst = {c: [values[(seg, t)][j] for t in times] for j, c in enumerate(features)}
        if cameras:
            inst["embeddings"] = {c: [vectors[(seg, t, c)] for t in times[-past:]]
                                  for c in cameras}  # fmt: skip
        out.append(inst)
    return out


def observed_frames(store: str, w: Windows, entry) -> list[list[int]]:
    """Per window, the ``timestamp_micros`` of the frames its instance carries, oldest first:
    its run's frames up to the last observed one, at most ``history``."""
    _, history = window_sizes(entry)
    with catalog.connect(store) as con:
        frames = con.execute(
            "SELECT segment, run_index, timestamp_micros FROM frames ORDER BY segment, frame_index"
        ).fetchall()
    by_run: dict[tuple, list[int]] = {}
    where: dict[tuple, tuple] = {}
    for seg, run, ts in frames:
        times = by_run.setdefault((seg, run), [])
        where[(seg, ts)] = ((seg, run), len(times))
        times.append(ts)
    out = []
    for seg, ts in zip(w.segment, w.timestamp_micros, strict=True):
        run, i = where[(seg, int(ts))]
        out.append(by_run[run][max(0, i + 1 - history) : i + 1])
    return out
