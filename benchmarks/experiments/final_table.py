"""Train models once with the trainer's defaults, then their test MAE x against lstm_12 with a
95 % segment-bootstrap CI (2,000 resamples of the test segments): the report's own statistics
(training/report.py, training/uncertainty.py), printed for the models named.

    python benchmarks/experiments/final_table.py STORE MODELS_DIR lstm_12,lightgbm,lstm_front
    python benchmarks/experiments/final_table.py STORE MODELS_DIR lstm_12,lightgbm --no-train

``lstm_12`` must be among the models; ``--no-train`` reads the latest registered versions.
"""

import sys

from training.config import TrainingConfig
from training.report import collect, differences
from training.session import TrainingSession


def main() -> None:
    store, models_dir, names = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
    session = TrainingSession(
        TrainingConfig(store=store, models_dir=models_dir, threads=2, tree_jobs=2)
    )
    if "--no-train" not in sys.argv:
        session.train_all(tuple(names))
    _, rows = collect(session.registry, session.dataset.dataset_id)
    rows = [r for r in rows if r.model in names]
    vs = differences(rows)["lstm_12"]
    print("| model | MAE x | MAE y | MAE x - lstm_12 [95 % CI] |")
    for r in rows:
        mae = r.ev.window_errors().mean(axis=0)
        diff = vs[r.model][0].text(signed=True) if r.model in vs else "–"
        print(f"| {r.model} | {mae[0]:.4f} | {mae[1]:.4f} | {diff} |")


if __name__ == "__main__":
    main()
