"""Linear probes of the store's embeddings for the camera-only cues: does an encoder's FRONT
vector tell whether each cue is on?

    python docs/experiments/cue_probe.py STORE WORLD [--folds 5]

For every embedding model id in STORE (the ETL's, e.g. the seeded random ResNet18, full
512-d; and ``storecnn-...``, the encoder ``lstm_front-cnnenc`` trained on the store, once it
has been trained), it joins the FRONT vectors of the *non-test* segments (those of WORLD's
``training`` tars) with the truth sidecar's per-frame flags (``cue_light``, ``cue_far_queue``,
``cue_indicator``, ``cue_brake_light``) and fits, per cue, a logistic regression (standardised
inputs, balanced classes) by grouped K-fold over the segments. It prints, per model and cue,
the out-of-fold ROC AUC, the number of positive frames and the segments holding them. The
store-trained encoder saw these segments in training, so its probe measures what it encodes,
not how it generalises.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from feature_store import catalog
from pipelines.synthetic.policy import CUES
from pipelines.synthetic.writer import read_truth


def vectors(store: str, model_id: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(segment, timestamp_micros, vector) of every FRONT embedding of ``model_id``."""
    mid = model_id.replace("'", "''")
    t = catalog.query(
        store,
        "SELECT segment, timestamp_micros, embedding FROM embeddings "
        f"WHERE camera = 'FRONT' AND model_id = '{mid}' ORDER BY segment, timestamp_micros",
    )
    seg = t.column("segment").to_pylist()
    ts = t.column("timestamp_micros").to_numpy()
    vec = np.asarray(t.column("embedding").to_pylist(), np.float32)
    return seg, ts, vec


def probe_auc(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int) -> float:
    """Out-of-fold ROC AUC of a balanced logistic regression on standardised ``x``."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    score = np.zeros(len(y))
    for fit, held in GroupKFold(n_splits=folds).split(x, y, groups):
        if y[fit].all() or not y[fit].any():
            score[held] = y[fit].mean()
            continue
        model = make_pipeline(
            StandardScaler(), LogisticRegression(C=0.1, class_weight="balanced", max_iter=500)
        )
        model.fit(x[fit], y[fit])
        score[held] = model.predict_proba(x[held])[:, 1]
    return float(roc_auc_score(y, score))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("world", type=Path)
    ap.add_argument("--folds", type=int, default=5)
    args = ap.parse_args(argv)
    truth = read_truth(args.world).to_pydict()
    key = {
        (s, int(ts)): i
        for i, (s, ts) in enumerate(zip(truth["segment"], truth["timestamp_micros"], strict=True))
    }
    non_test = {s for s, sp in zip(truth["segment"], truth["split"], strict=True)
                if sp == "training"}  # fmt: skip
    flags = {c: np.asarray(truth[f"cue_{c}"], bool) for c in CUES}
    ids = catalog.query(args.store, "SELECT DISTINCT model_id FROM embeddings ORDER BY 1")
    heads = " | ".join(f"cue_{c} AUC (positive frames)" for c in CUES)
    print(f"| embedding model | dims | frames | {heads} |")
    print("|---|---|---|" + "---|" * len(CUES))
    for model_id in ids.column(0).to_pylist():
        seg, ts, vec = vectors(args.store, model_id)
        keep = np.array(
            [s in non_test and (s, int(t)) in key for s, t in zip(seg, ts, strict=True)]
        )
        rows = np.array([key[(s, int(t))] for s, t, k in zip(seg, ts, keep, strict=True) if k])
        x, groups = vec[keep], np.asarray(seg)[keep]
        cells = []
        for c in CUES:
            y = flags[c][rows]
            if not y.any():
                cells.append("– (0)")
                continue
            auc = probe_auc(x, y, groups, args.folds)
            cells.append(f"{auc:.3f} ({int(y.sum())}, {len(set(groups[y]))} seg)")
        print(f"| {model_id} | {x.shape[1]} | {len(x)} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
