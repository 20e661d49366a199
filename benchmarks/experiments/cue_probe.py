"""Linear probes of the store's embeddings for the camera-only cues: does an encoder's FRONT
vector tell whether each cue is on?

    python benchmarks/experiments/cue_probe.py STORE WORLD [WORLD ...] [--models-dir M] [--folds 5]
        [--regions lead,ahead]

For every embedding model id in STORE (the ETL's, e.g. the seeded random ResNet18, full
512-d; and ``storecnn-...`` vectors if the store holds any) and, with ``--models-dir``, the
latest store-trained encoder registered there (``cnn_encoder``, the body of the ``cnn`` model
that ``lstm_front-cnnenc`` uses, run here on STORE's FRONT previews as the trainer runs it,
and, with ``--regions``, ``crop_encoder``, the one ``lstm_front-roienc`` uses, run on STORE's
crops of those regions),
it joins the FRONT vectors of the segments of the WORLDs' ``training`` tars with the truth
sidecar's per-frame flags (``cue_light``, ``cue_far_queue``, ``cue_indicator``,
``cue_brake_light``) and fits, per cue, a logistic regression (standardised inputs, balanced
classes) by grouped K-fold over the segments. It prints, per model and cue, the out-of-fold
ROC AUC (the mean over folds, and the pooled one), the number of positive frames and the
segments holding them.

With ``--regions``, the vectors of those regions' crops are probed too (the ``embeddings``
table's ``FRONT.<region>`` partitions under the crops' model id: an ETL run with ``--regions``
and an embedding model), beside the whole-image vectors, by the same protocol. A region probes only
the frames that have its crop (the lead: frames with a front car in the FRONT image), so its
row says how many frames and positives it covers.

A cue lives in few segments of a small world (a 24-segment world has one to three training
segments per cue), too few for grouped folds, so the documented run probes a separate world
(another seed, short segments, its training tars only): the encoder trained on the main store
never saw it, so its probe measures what it encodes on new segments.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from feature_store import catalog
from feature_store.embeddings import region_camera
from feature_store.regions import REGIONS
from pipelines.synthetic.policy import CUES
from pipelines.synthetic.writer import read_truth


def vectors(
    store: str, model_id: str, camera: str = "FRONT"
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(segment, timestamp_micros, vector) of every ``camera`` embedding of ``model_id`` (a
    region's crops: ``region_camera("FRONT", region)``)."""
    with catalog.connect(store) as con:
        t = con.sql(
            "SELECT segment, timestamp_micros, embedding FROM embeddings "
            "WHERE camera = ? AND model_id = ? ORDER BY segment, timestamp_micros",
            params=[camera, model_id],
        ).to_arrow_table()
    seg = t.column("segment").to_pylist()
    ts = t.column("timestamp_micros").to_numpy()
    vec = np.asarray(t.column("embedding").to_pylist(), np.float32)
    return seg, ts, vec


def encoder_vectors(store: str, models_dir: Path) -> tuple[str, list[str], np.ndarray, np.ndarray]:
    """(model id, segment, timestamp_micros, vector) of the latest ``cnn_encoder`` in
    ``models_dir`` run on every FRONT preview of ``store``."""
    from training.checkpoint import load_checkpoint
    from training.encoder import StoreCNN
    from training.registry import Registry
    from training.specs import CNN_ENCODER

    versions = Registry(str(models_dir)).versions(CNN_ENCODER)
    if not versions:
        raise SystemExit(f"no {CNN_ENCODER} in {models_dir}: train lstm_front-cnnenc first")
    entry = versions[-1]
    encoder, _, _ = load_checkpoint(entry.checkpoint)
    model = StoreCNN(encoder, tuple(entry.meta()["image_hw"]))
    t = catalog.query(
        store,
        "SELECT segment, timestamp_micros, preview_jpeg FROM images "
        "WHERE camera = 'FRONT' ORDER BY segment, timestamp_micros",
    )
    vec = model.embed_jpegs(t.column("preview_jpeg").to_pylist())
    seg = t.column("segment").to_pylist()
    return model.model_id, seg, t.column("timestamp_micros").to_numpy(), vec


def crop_encoder_vectors(
    store: str, models_dir: Path, region: str
) -> tuple[str, list[str], np.ndarray, np.ndarray]:
    """(model id [region], segment, timestamp_micros, vector) of the latest ``crop_encoder``
    in ``models_dir`` (training/crop_encoder.py) run on every ``region`` crop of ``store``."""
    from training.checkpoint import load_checkpoint
    from training.encoder import CropCNN
    from training.registry import Registry
    from training.specs import CROP_ENCODER

    versions = Registry(str(models_dir)).versions(CROP_ENCODER)
    if not versions:
        raise SystemExit(f"no {CROP_ENCODER} in {models_dir}: train lstm_front-roienc first")
    encoder, _, _ = load_checkpoint(versions[-1].checkpoint)
    model = CropCNN(encoder)
    t = catalog.query(
        store,
        f"SELECT segment, timestamp_micros, jpeg FROM regions WHERE camera = 'FRONT' "
        f"AND region = '{region}' ORDER BY segment, timestamp_micros",
    )
    got = model.try_embed_jpegs(t.column("jpeg").to_pylist(), [region] * t.num_rows)
    seg = np.asarray(t.column("segment").to_pylist(), dtype=object)[got.indices].tolist()
    ts = t.column("timestamp_micros").to_numpy()[got.indices]
    name = f"{model.model_id} [{region_camera('FRONT', region)}]"
    return name, seg, ts, got.vectors


def probe_auc(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int) -> tuple:
    """ROC AUC of a balanced logistic regression on standardised ``x``, grouped K-fold:
    ``(mean over the folds whose held-out segments hold both classes, how many such folds,
    AUC of the pooled out-of-fold scores)``. The fold mean is the figure to read: pooling
    scores of differently fitted folds biases the AUC down when positives are few (Airola et
    al. 2011, "An experimental comparison of cross-validation techniques for estimating the
    area under the ROC curve"), below 0.5 for a cue held by a handful of segments."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import GroupKFold
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    score, per_fold = np.zeros(len(y)), []
    for fit, held in GroupKFold(n_splits=folds).split(x, y, groups):
        if y[fit].all() or not y[fit].any():
            score[held] = y[fit].mean()
            continue
        model = make_pipeline(
            StandardScaler(), LogisticRegression(C=0.1, class_weight="balanced", max_iter=500)
        )
        model.fit(x[fit], y[fit])
        score[held] = model.predict_proba(x[held])[:, 1]
        if 0 < y[held].sum() < len(held):
            per_fold.append(roc_auc_score(y[held], score[held]))
    mean = float(np.mean(per_fold)) if per_fold else float("nan")
    return mean, len(per_fold), float(roc_auc_score(y, score))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("world", type=Path, nargs="+", help="the worlds the store was built from")
    ap.add_argument(
        "--models-dir", type=Path,
        help="also probe its latest cnn_encoder (and, with --regions, crop_encoder)",
    )  # fmt: skip
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument(
        "--regions", default="", metavar="lead,ahead,...",
        help="also probe these regions' crop vectors of each model id (ETL --regions)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    regions = [r for r in args.regions.split(",") if r]
    unknown = sorted(set(regions) - set(REGIONS))
    if unknown:
        ap.error(f"unknown regions {unknown}; regions are {list(REGIONS)}")
    parts = [read_truth(w).to_pydict() for w in args.world]
    truth = {k: [v for p in parts for v in p[k]] for k in parts[0]}
    key = {
        (s, int(ts)): i
        for i, (s, ts) in enumerate(zip(truth["segment"], truth["timestamp_micros"], strict=True))
    }
    non_test = {s for s, sp in zip(truth["segment"], truth["split"], strict=True)
                if sp == "training"}  # fmt: skip
    flags = {c: np.asarray(truth[f"cue_{c}"], bool) for c in CUES}
    ids = catalog.query(args.store, "SELECT DISTINCT model_id FROM embeddings ORDER BY 1")
    heads = " | ".join(f"cue_{c} AUC: fold mean, pooled (frames, segments)" for c in CUES)
    print(f"| embedding model | dims | frames | {heads} |")
    print("|---|---|---|" + "---|" * len(CUES))
    cameras = ["FRONT"] + [region_camera("FRONT", r) for r in regions]
    loads = [
        lambda m=m, c=c: (m if c == "FRONT" else f"{m} [{c}]", *vectors(args.store, m, c))
        for m in ids.column(0).to_pylist()
        for c in cameras
    ]
    if args.models_dir is not None:
        from training.registry import Registry
        from training.specs import CNN_ENCODER

        if Registry(str(args.models_dir)).versions(CNN_ENCODER) or not regions:
            loads.append(lambda: encoder_vectors(args.store, args.models_dir))
        loads += [lambda r=r: crop_encoder_vectors(args.store, args.models_dir, r)
                  for r in regions]  # fmt: skip
    for load in loads:
        model_id, seg, ts, vec = load()
        if not seg:  # the crops' id has no whole-image vectors, the images' none of crops
            continue
        keep = np.array(
            [s in non_test and (s, int(t)) in key for s, t in zip(seg, ts, strict=True)]
        )
        rows = np.array([key[(s, int(t))] for s, t, k in zip(seg, ts, keep, strict=True) if k])
        x, groups = vec[keep], np.asarray(seg)[keep]
        cells = []
        for c in CUES:
            y = flags[c][rows]
            n_seg = len(set(groups[y]))
            if n_seg < 2:  # a held-out fold would hold every positive frame: no probe
                cells.append(f"– ({int(y.sum())}, {n_seg} seg)")
                continue
            auc, n_folds, pooled = probe_auc(x, y, groups, args.folds)
            cells.append(
                f"{auc:.3f} over {n_folds} folds, pooled {pooled:.3f} ({int(y.sum())}, {n_seg} seg)"
            )
        print(f"| {model_id} | {x.shape[1]} | {len(x)} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
