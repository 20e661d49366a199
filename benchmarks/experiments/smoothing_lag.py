"""How much of persistence's error is the inputs' smoothing lag (issue 22), on validation only.

The corrected recipe smooths its inputs with a trailing 5-point average (causal, 2 frames of
lag) and its targets with a centred one. So ``persist`` holds a value from 0.2 s in the past,
and a learned model must undo the lag before it predicts anything. This builds the recipe's
windows with trailing windows of 1 (no smoothing), 3 and 5 frames, the targets unchanged, and
gives the validation MAE x (m/s^2, every horizon, 95 % segment-bootstrap interval) of persist
and of the ridge regression of the change over persistence on the flattened window (the
highway's start, training.models.Highway). Datasets go to ``--out`` (never the store's own
datasets folder)::

    python benchmarks/experiments/smoothing_lag.py --store S --out /tmp/lag
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from feature_store.datasets import build_dataset
from feature_store.recipes import CORRECTED_RECIPE, Smoothing
from training.data import build_tensors
from training.forms import residual_tensors
from training.models import Highway
from training.trivial import persistence
from training.uncertainty import segment_bootstrap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True, help="folder for the datasets built here")
    ap.add_argument("--windows", default="1,3,5", help="trailing input windows, frames")
    args = ap.parse_args()
    print("| input smoothing | persist val MAE x | ridge (residual) val MAE x |")
    print("|---|---|---|")
    for w in (int(v) for v in args.windows.split(",")):
        recipe = dataclasses.replace(CORRECTED_RECIPE, smoothing=Smoothing("trailing", w))
        t = build_tensors(build_dataset(args.store, recipe, out_dir=args.out), args.store)
        va, y = t.splits["val"], t.splits["val"].y.numpy()
        base = persistence(t.feature_names, t.target_names, y.shape[1], va.x_raw)
        rt = residual_tensors(t)
        tr = rt.splits["train"]
        ridge = Highway(tr.x.shape[1], tr.x.shape[2], y.shape[1], y.shape[2])
        ridge.init_ridge(tr.x, tr.y)
        with torch.no_grad():
            pred = ridge(va.x).numpy() + base
        cells = []
        for p in (base, pred):
            err = np.abs(p - y)[..., 0].mean(axis=1)  # per window, x, every horizon
            cells.append(segment_bootstrap(err, va.segment)[0].text(3))
        print(f"| trailing {w} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
