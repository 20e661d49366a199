"""The evaluation's test windows of a registered model, and the store's raw values for them.

Until the store's ``predictions`` table carries each window's keys, the windows come from the
evaluation code itself (training/jobs.py's ``evaluate_entry`` path): the same tensors, the same
kept windows, and the predictions it wrote (``predictions.npz``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feature_store import catalog
from feature_store.datasets import load_dataset
from feature_store.registry import Recipe


@dataclass
class EvalWindows:
    pred: np.ndarray  # (W, P, K) what evaluation predicted
    segment: np.ndarray  # (W,)
    frame_index: np.ndarray  # (W, past) observed frames
    run_index: np.ndarray  # (W,)
    timestamp_micros: np.ndarray  # (W,) the last observed frame's
    recipe: Recipe


def eval_windows(entry, store: str) -> EvalWindows:
    from training.checkpoint import load_checkpoint
    from training.data import EmbeddingPrep, build_tensors

    _, norms, meta = load_checkpoint(entry.checkpoint)
    ds = load_dataset(meta["dataset_path"])
    prep = EmbeddingPrep.from_state_dict(meta["emb_prep"]) if meta.get("emb_prep") else None
    t = build_tensors(ds, store, meta.get("embedding_model_id"), len(meta.get("cameras") or []),
                      emb_prep=prep, x_norm=norms["x"])  # fmt: skip
    obs = t.splits["test"].obs.numpy()  # (W, T) rows of frame_keys
    keys = ds.frame_keys()
    seg = np.asarray(keys.column("segment").to_pylist(), object)
    fi = keys.column("frame_index").to_numpy()
    run = keys.column("run_index").to_numpy()
    ts = keys.column("timestamp_micros").to_numpy()
    pred, _ = entry.predictions()
    assert len(pred) == len(obs) > 0
    return EvalWindows(pred, seg[obs[:, 0]], fi[obs], run[obs[:, 0]], ts[obs[:, -1]], ds.recipe)


def store_instances(store: str, w: EvalWindows, features: list[str], model_id: str | None = None,
                    cameras: tuple[str, ...] = ()) -> list[dict]:  # fmt: skip
    """One ``:predict`` instance per window from the store's raw frames: the window and the
    frames of its run before it that the smoothing reads (fewer at the run's start)."""
    cols = ", ".join(f'"{c}"' for c in features)
    with catalog.connect(store) as con:
        frames = con.execute(
            f"SELECT segment, frame_index, run_index, timestamp_micros, {cols} FROM frames "
            "ORDER BY segment, frame_index"
        ).fetchall()
        vectors = {}
        for cam in cameras:
            for seg, ts, vec in con.execute(
                "SELECT segment, timestamp_micros, embedding FROM embeddings "
                "WHERE model_id = ? AND camera = ?",
                [model_id, cam],
            ).fetchall():
                vectors[(seg, ts, cam)] = list(vec)
    by_key = {(r[0], r[1]): r for r in frames}
    before = w.recipe.smoothing.preceding
    out = []
    for seg, fis, run in zip(w.segment, w.frame_index, w.run_index, strict=True):
        first = int(fis[0])
        rows = [by_key[(seg, i)] for i in range(first - before, int(fis[-1]) + 1)
                if (seg, i) in by_key and by_key[(seg, i)][2] == run]  # fmt: skip
        inst = {c: [r[4 + j] for r in rows] for j, c in enumerate(features)}
        if cameras:
            obs = [by_key[(seg, int(i))][3] for i in fis]
            inst["embeddings"] = {c: [vectors[(seg, t, c)] for t in obs] for c in cameras}
        out.append(inst)
    return out
