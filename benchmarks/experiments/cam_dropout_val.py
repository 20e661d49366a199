"""Camera-channel dropout against lstm_12, judged on the validation split only (never test).

    python benchmarks/experiments/cam_dropout_val.py STORE MODELS_DIR resnet,cnnenc 0,0.3,0.6 0,1,2

For each seed: lstm_12, then lstm_front on each embedding kind at each dropout rate, trained
with the trainer's own ``fit`` (early-stopped on val) and scored by ``predict`` on val. The
``cnnenc`` kind trains and registers the ``cnn`` baseline in MODELS_DIR first if it is not
there (that registration evaluates the cnn on test, as every registration does).
"""

import sys
import time

import numpy as np
import torch

from training.config import TrainingConfig
from training.models import build_model
from training.session import TrainingSession
from training.train import fit, predict
from training.trainers import arch_for


def val_mae(session: TrainingSession, base: str, t, seed: int, **over) -> str:
    o = session.config.model_copy(update={"train_seed": seed, **over})
    torch.manual_seed(seed)
    model = build_model(base, **arch_for(base, t, o))
    t0 = time.perf_counter()
    y_norm, h = fit(model, t, o.fit_config())
    mae = np.abs(predict(model, t, "val", y_norm) - t.splits["val"].y.numpy()).mean(axis=(0, 1))
    return (
        f"val MAE x {mae[0]:.4f} y {mae[1]:.4f} | best epoch {h.best_epoch}/{h.epochs} "
        f"val loss {min(h.val_loss):.3f} train loss {h.train_loss[h.best_epoch]:.3f} "
        f"({time.perf_counter() - t0:.0f} s)"
    )


def main() -> None:
    store, models_dir, kinds, rates, seeds = sys.argv[1:6]
    session = TrainingSession(TrainingConfig(store=store, models_dir=models_dir, threads=2))
    t12, _, _ = session.tensors()
    for seed in map(int, seeds.split(",")):
        print(f"lstm_12 seed {seed}:", val_mae(session, "lstm_12", t12, seed), flush=True)
    for kind in kinds.split(","):
        t, _, _ = session.tensors(("FRONT",), False, kind)
        for p in map(float, rates.split(",")):
            for seed in map(int, seeds.split(",")):
                line = val_mae(session, "lstm_front", t, seed, cam_dropout=p)
                print(f"lstm_front {kind} dropout {p} seed {seed}:", line, flush=True)


if __name__ == "__main__":
    main()
