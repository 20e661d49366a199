"""Metrics on the test split: MAE and RMSE of the x (longitudinal) and y (lateral) accelerations.

``metrics(pred, true)`` takes (W, P, K) arrays in m/s^2 and averages over every window and
every predicted frame: ``mae_x = mean |pred[..., 0] - true[..., 0]|`` (the paper's "MAE of x
acceleration"), ``rmse_x = sqrt(mean (pred - true)^2)``, likewise for y (component 1). A third
component (the paper recipe's z) is reported as ``mae_z`` / ``rmse_z`` but is not in the
paper's table. ``mae_by_step_x`` / ``_y`` give the MAE per predicted frame (1..P).

``check_disjoint`` is the guard every evaluation runs: the test windows' segments must share
nothing with the segments the model was trained or early-stopped on.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

AXES = ("x", "y", "z")


def metrics(pred: np.ndarray, true: np.ndarray) -> dict[str, float | int | list[float]]:
    """MAE / RMSE per component of (W, P, K) predictions against truth (m/s^2)."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if pred.shape != true.shape or pred.ndim != 3:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must be equal (W, P, K)")
    err = pred - true  # (W, P, K)
    out: dict[str, float | int | list[float]] = {"n_windows": int(len(err))}
    for k, axis in enumerate(AXES[: err.shape[2]]):
        e = err[..., k]
        out[f"mae_{axis}"] = float(np.abs(e).mean()) if e.size else float("nan")
        out[f"rmse_{axis}"] = float(np.sqrt((e**2).mean())) if e.size else float("nan")
        if axis in ("x", "y"):
            out[f"mae_by_step_{axis}"] = np.abs(e).mean(axis=0).tolist() if e.size else []
    return out


def check_disjoint(test_segments: Iterable[str], seen_segments: Iterable[str]) -> None:
    """ValueError when a test segment is also a training or validation segment."""
    shared = sorted(set(test_segments) & set(seen_segments))
    if shared:
        raise ValueError(f"test windows come from training segments: {shared[:5]}")
