"""Train models once with the trainer's defaults, then their test MAE x against lstm_12 with a
95 % segment-bootstrap CI (2,000 resamples of the test segments).

    python docs/experiments/final_table.py STORE MODELS_DIR lstm_12,lightgbm,lstm_front
    python docs/experiments/final_table.py STORE MODELS_DIR lstm_12,lightgbm --no-train

``lstm_12`` must be among the models; ``--no-train`` reads the latest registered versions.
"""

import sys

import numpy as np

from training.jobs import Options, Session


def main() -> None:
    store, models_dir, names = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
    session = Session(Options(store=store, models_dir=models_dir, threads=2, tree_jobs=2))
    entries = {}
    for name in names:
        if "--no-train" in sys.argv:
            entries[name] = session.registry.latest(name, session.dataset.dataset_id)
        else:
            entries[name] = session.train(name)
    t, _, _ = session.tensors(0)
    seg = np.asarray(t.splits["test"].segment)
    err = {}
    for name, entry in entries.items():
        pred, true = entry.predictions()
        if len(pred) != len(seg):
            raise SystemExit(f"{name}: {len(pred)} test windows, lstm_12's tensors {len(seg)}")
        err[name] = np.abs(pred - true).mean(axis=1)  # (W, K)
    rng = np.random.default_rng(0)
    segments = np.unique(seg)
    rows = {g: np.flatnonzero(seg == g) for g in segments}
    boots = [
        np.concatenate([rows[g] for g in rng.choice(segments, len(segments))]) for _ in range(2000)
    ]
    base = err["lstm_12"][:, 0]
    print("| model | MAE x | MAE y | MAE x - lstm_12 [95 % CI] |")
    for name in names:
        ex = err[name][:, 0]
        diff = np.array([ex[b].mean() - base[b].mean() for b in boots])
        lo, hi = np.percentile(diff, [2.5, 97.5])
        print(
            f"| {name} | {ex.mean():.4f} | {err[name][:, 1].mean():.4f} | "
            f"{ex.mean() - base.mean():+.4f} [{lo:+.3f}, {hi:+.3f}] |"
        )


if __name__ == "__main__":
    main()
