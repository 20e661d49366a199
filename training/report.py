"""The report: the paper's MAE table with our figures beside, training times, and plots.

``write_report(registry, out_dir)`` reads the newest version of every model in the registry
and writes to ``out_dir`` (default ``data/reports``)::

    report.md           MAE table (paper layout, paper figures beside ours), timing table,
                        the comparisons the issue asks about, links to the plots
    mae.csv, timing.csv the same tables as CSV
    learning_curves.png train / validation loss per epoch of each torch model
    pred_vs_true.png    predicted against true x and y acceleration on the test split
"""

from __future__ import annotations

import csv
import os
from typing import Any

import numpy as np

from training.registry import Registry

DEFAULT_OUT = os.path.join("data", "reports")
# (our model name, the paper's row label, paper MAE x, paper MAE y, paper training hours)
PAPER_ROWS: list[tuple[str, str, float | None, float | None, float | None]] = [
    ("nn", "NN", 0.4014, 0.4312, None),
    ("cnn", "CNN", 0.3272, 0.3123, None),
    ("nn_cnn", "NN+CNN", 0.2985, 0.2802, None),
    ("xgboost", "XGBoost", 0.3502, 0.3537, None),
    ("lightgbm", "LightGBM", 0.3459, 0.3444, None),
    ("stacked", "Stacked linear", 0.3623, 0.3222, None),
    ("lstm_12", "LSTM 12 features", 0.3179, 0.3088, 1.8),
    ("lstm_front", "LSTM + front camera", 0.1379, 0.1278, 9.0),
    ("lstm_all", "LSTM + all cameras", 0.1327, 0.1363, 37.8),
    ("lstm_front-cnnenc", "LSTM + front camera (store-trained encoder)", 0.1379, 0.1278, 9.0),
    ("lstm_all-cnnenc", "LSTM + all cameras (store-trained encoder)", 0.1327, 0.1363, 37.8),
    ("idm", "IDM (not in the paper)", None, None, None),
]


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def collect(registry: Registry) -> list[dict[str, Any]]:
    """One row per model of ``PAPER_ROWS`` with a registered version (newest)."""
    rows = []
    for name, label, px, py, ph in PAPER_ROWS:
        e = registry.latest(name)
        if e is None:
            continue
        meta, m = e.meta(), e.metrics()
        tm = meta.get("timing", {})
        rows.append({
            "model": name, "paper_label": label, "version": e.version,
            "paper_mae_x": px, "paper_mae_y": py, "paper_hours": ph,
            "mae_x": m.get("mae_x"), "mae_y": m.get("mae_y"),
            "rmse_x": m.get("rmse_x"), "rmse_y": m.get("rmse_y"),
            "test_windows": m.get("n_windows"), "dataset_id": meta.get("dataset_id"),
            "embedding_model_id": meta.get("embedding_model_id"),
            "fit_seconds": tm.get("fit_seconds"), "epochs": tm.get("epochs"),
            "seconds_per_epoch": tm.get("seconds_per_epoch"),
            "embedding_seconds": tm.get("embedding_seconds"),
            "data_seconds": tm.get("data_seconds"),
            "history": meta.get("history"), "entry": e,
        })  # fmt: skip
    return rows


def comparisons(rows: list[dict[str, Any]]) -> list[str]:
    """The orderings the issue asks about, stated from the MAE (mean of x and y)."""
    mae = {r["model"]: (r["mae_x"] + r["mae_y"]) / 2 for r in rows if r["mae_x"] is not None}
    out = []

    def cmp(a: str, b: str) -> None:
        if a in mae and b in mae:
            verdict = "beats" if mae[a] < mae[b] else "does not beat"
            out.append(f"- {a} {verdict} {b}: mean MAE {mae[a]:.4f} vs {mae[b]:.4f} m/s^2")

    for a in ("lstm_front", "lstm_front-cnnenc"):
        cmp(a, "lstm_12")
    for b in ("nn", "xgboost", "lightgbm", "stacked", "idm"):
        cmp("lstm_12", b)
    return out


def _table(header: list[str], body: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in body]


def _write_csv(path: str, header: list[str], body: list[list[Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(body)


def plot_learning_curves(rows: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [r for r in rows if r["history"]]
    n = max(len(curves), 1)
    cols = min(n, 4)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), squeeze=False)
    for ax, r in zip(axes.flat, curves, strict=False):
        h = r["history"]
        ax.plot(h["train_loss"], label="train")
        ax.plot(h["val_loss"], label="validation")
        if h["best_epoch"] >= 0:
            ax.axvline(h["best_epoch"], color="grey", ls=":", lw=1)
        ax.set_title(r["model"], fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_ylabel("MSE (standardised)")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(curves) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_pred_vs_true(rows: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(7, 3 * len(rows)), squeeze=False)
    for i, r in enumerate(rows):
        pred, true = r["entry"].predictions()  # (W, P, K)
        for k, axis in enumerate(("x", "y")):
            ax = axes[i, k]
            ax.scatter(true[..., k].ravel(), pred[..., k].ravel(), s=2, alpha=0.3)
            lim = [-2, 2]
            ax.plot(lim, lim, color="grey", lw=1)
            ax.set_xlim(lim)
            ax.set_ylim(lim)
            ax.set_title(f"{r['model']}: {axis} acc (m/s^2)", fontsize=9)
            ax.set_xlabel("true")
            ax.set_ylabel("predicted")
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def write_report(registry: Registry, out_dir: str = DEFAULT_OUT) -> str:
    """Write the report files to ``out_dir``; returns the markdown path."""
    rows = collect(registry)
    if not rows:
        raise FileNotFoundError(f"no trained models under {registry.root!r}: run drivecast train")
    os.makedirs(out_dir, exist_ok=True)
    mae_h = ["model", "paper row", "paper MAE x", "paper MAE y", "MAE x", "MAE y",
             "RMSE x", "RMSE y", "test windows", "embedding model"]  # fmt: skip
    mae_b = [[r["model"], r["paper_label"], _fmt(r["paper_mae_x"]), _fmt(r["paper_mae_y"]),
              _fmt(r["mae_x"]), _fmt(r["mae_y"]), _fmt(r["rmse_x"]), _fmt(r["rmse_y"]),
              _fmt(r["test_windows"]), r["embedding_model_id"] or ""] for r in rows]  # fmt: skip
    time_h = ["model", "wall s (fit)", "epochs", "s / epoch", "embedding s (once)",
              "tensor build s", "paper hours"]  # fmt: skip
    time_b = [[r["model"], _fmt(r["fit_seconds"], 1), _fmt(r["epochs"]),
               _fmt(r["seconds_per_epoch"], 3), _fmt(r["embedding_seconds"], 1),
               _fmt(r["data_seconds"], 1), _fmt(r["paper_hours"], 1)] for r in rows]  # fmt: skip
    _write_csv(os.path.join(out_dir, "mae.csv"), mae_h, mae_b)
    _write_csv(os.path.join(out_dir, "timing.csv"), time_h, time_b)
    plot_learning_curves(rows, os.path.join(out_dir, "learning_curves.png"))
    plot_pred_vs_true(rows, os.path.join(out_dir, "pred_vs_true.png"))
    datasets = sorted({r["dataset_id"] for r in rows if r["dataset_id"]})
    t12 = next((r for r in rows if r["model"] == "lstm_12"), None)
    tall = next((r for r in rows if r["model"] == "lstm_all"), None)
    lines = [
        "# drivecast: the paper's table, rerun",
        "",
        f"Dataset(s): {', '.join(datasets)}. **The data differ**: the paper's figures come from "
        "the Waymo Open Dataset v1 (32 training tars, 8 validation tars as test); ours from the "
        "store these models were trained on, so the columns are not comparable one to one.",
        "",
        "## Test MAE (m/s^2), x = longitudinal, y = lateral",
        "",
        *_table(mae_h, mae_b),
        "",
        "## Orderings",
        "",
        *comparisons(rows),
        "",
        "## Training time",
        "",
        "Wall seconds of the fit (early-stopped); embedding seconds are the one-off computation "
        "of missing embeddings into the store's cache, shown apart; tensor build is the join of "
        "the dataset with embeddings or images, once per kind of input.",
        "",
        *_table(time_h, time_b),
        "",
    ]
    if t12 and tall and t12["seconds_per_epoch"] and tall["seconds_per_epoch"]:
        ratio = tall["seconds_per_epoch"] / t12["seconds_per_epoch"]
        lines += [f"lstm_all / lstm_12 per epoch: {ratio:.2f}x (the paper: 21x).", ""]
    lines += ["![learning curves](learning_curves.png)", "",
              "![predicted against true](pred_vs_true.png)", ""]  # fmt: skip
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path
