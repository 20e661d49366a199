"""The report's figures: what they show must stay visible."""

from __future__ import annotations

import numpy as np

from training import figures
from training.evaluate import Evaluation


def _evaluation(model: str, true: np.ndarray, pred: np.ndarray) -> Evaluation:
    w = len(true)
    return Evaluation(
        model=model,
        version="v0001",
        dataset_id="d",
        target_names=["accel_long_mps2"],
        pred=pred.reshape(w, 1, 1).astype(np.float32),
        true=true.reshape(w, 1, 1).astype(np.float32),
        segment=np.array(["s"] * w),
        timestamp_micros=np.arange(w, dtype=np.int64),
        frame_index=np.arange(w, dtype=np.int32),
    )


def test_pred_vs_true_mae_label_hides_no_point(tmp_path, monkeypatch):
    """A model predicting 0 for negative truths puts its points in the panel's top-left
    corner: the MAE must not be written over them (it was, in a white box)."""
    shown = []
    monkeypatch.setattr(figures, "save", lambda fig, path: shown.append(fig) or [path])
    true = np.linspace(-0.36, -0.22, 40)
    figures.pred_vs_true([("zero", _evaluation("zero", true, np.zeros_like(true)))], "x.png")
    (fig,) = shown
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    (ax,) = fig.axes
    points = ax.transData.transform(np.column_stack([true, np.zeros_like(true)]))
    for text in ax.texts:
        box = text.get_window_extent(renderer).expanded(1.05, 1.2)
        assert not any(box.contains(x, y) for x, y in points), text.get_text()
    assert "MAE 0.290 m/s²" in ax.get_title()
