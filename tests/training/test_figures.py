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


def _shown(monkeypatch) -> list:
    shown: list = []
    monkeypatch.setattr(figures, "save", lambda fig, path: shown.append(fig) or [path])
    return shown


def test_one_far_model_does_not_squeeze_the_others_and_the_legend_hides_nothing(monkeypatch):
    """Issue 20: a quick ``stacked`` (~12 m/s²) squeezed every other curve of
    mae_by_horizon into the bottom band, and the legend sat over points."""
    shown = _shown(monkeypatch)
    rng = np.random.default_rng(0)
    true = rng.normal(size=200)
    evals = [(f"m{i}", _evaluation(f"m{i}", true, true + 0.2 + 0.05 * i)) for i in range(6)]
    evals.append(("stacked", _evaluation("stacked", true, true + 12.0)))
    figures.mae_by_horizon(evals, "x.png")
    (fig,) = shown
    fig.canvas.draw()
    (ax, *_) = fig.axes
    low, high = ax.get_ylim()
    assert high < 2 * 0.45  # the others' peak is 0.45: they fill the axis
    labels = ax.get_legend_handles_labels()[1]
    assert "stacked (off scale: 12 to 12)" in labels
    assert max(line.get_ydata().max() for line in ax.get_lines()) < high  # drawn on the axis
    legend = ax.get_legend().get_window_extent(fig.canvas.get_renderer())
    for line in ax.get_lines():
        for x, y in ax.transData.transform(line.get_xydata()):
            assert not legend.contains(x, y), line.get_label()


def test_close_models_keep_an_unclipped_axis(monkeypatch):
    shown = _shown(monkeypatch)
    true = np.linspace(-1, 1, 50)
    evals = [("a", _evaluation("a", true, true + 0.3)), ("b", _evaluation("b", true, true + 0.6))]
    figures.mae_by_horizon(evals, "x.png")
    (ax,) = shown[0].axes
    assert "off scale" not in " ".join(ax.get_legend_handles_labels()[1])
    assert ax.get_ylim()[1] >= 0.6 and "clipped" not in ax.get_title()


def test_the_time_plot_keeps_the_papers_axis_when_the_data_fit_and_widens_it_when_not():
    """Issue 20: the world's braking (often below -2 m/s²) was clipped at the paper's fixed
    ±2 m/s²."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.arange(30)
    fit = np.sin(frames / 5.0)
    fig, (a, b) = plt.subplots(1, 2)
    figures.plot_time_series(a, frames, fit, 0.9 * fit, "x", "lstm_12, s")
    assert a.get_ylim() == (-2.0, 2.0) and "widened" not in a.get_title()
    braking = fit.copy()
    braking[10] = -3.4
    figures.plot_time_series(b, frames, braking, fit, "x", "lstm_12, s")
    low, high = b.get_ylim()
    assert low < -3.4 and high >= 2.0 and "widened" in b.get_title()
    plt.close(fig)


def _bootstrap_bands(evals) -> dict:
    from training.uncertainty import segment_bootstrap

    return {name: [segment_bootstrap(ev.horizon_errors(0), ev.segment)] for name, ev in evals}


def test_persist_is_drawn_black_and_dashed_with_every_model_banded(monkeypatch):
    """Issue 22: every model of mae_by_horizon reads against persist, each with its interval."""
    shown = _shown(monkeypatch)
    rng = np.random.default_rng(1)
    true = rng.normal(size=120)
    evals = [(name, _evaluation(name, true, true + rng.normal(scale=s, size=120)))
             for name, s in (("nn", 0.5), ("persist", 0.4), ("lstm_12", 0.2))]  # fmt: skip
    for _, ev in evals:
        ev.segment = np.repeat([f"s{g}" for g in range(12)], 10)
    figures.mae_by_horizon(evals, "x.png", _bootstrap_bands(evals))
    (ax,) = shown[0].axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert lines["persist"].get_color() == "black" and lines["persist"].get_linestyle() == "--"
    assert all(lines[m].get_linestyle() == "-" for m in ("nn", "lstm_12"))
    assert len(ax.collections) == 3  # one band per model
    assert "95 %" in ax.get_title()


def test_persist_stays_on_scale_when_a_model_is_far_below_it(monkeypatch):
    """A good model three times below persist must not push persist (the reference) off
    scale: only curves above persist are clipped."""
    shown = _shown(monkeypatch)
    true = np.linspace(-1, 1, 50)
    evals = [("persist", _evaluation("persist", true, true + 0.9)),
             ("lstm_12", _evaluation("lstm_12", true, true + 0.1))]  # fmt: skip
    figures.mae_by_horizon(evals, "x.png")
    (ax,) = shown[0].axes
    assert "off scale" not in " ".join(ax.get_legend_handles_labels()[1])
    assert ax.get_ylim()[1] >= 0.9


def test_the_learning_curve_has_a_log_axis_ticked_at_the_datasets(monkeypatch):
    from training.uncertainty import Interval

    shown = _shown(monkeypatch)
    curves = [
        ("persist", [(10, Interval(0.3, 0.28, 0.32)), (100, Interval(0.3, 0.29, 0.31))]),
        ("lstm_12", [(10, Interval(0.4, 0.35, 0.45)), (100, Interval(0.2, 0.18, 0.22))]),
    ]
    figures.learning_curve(curves, "x.png", "x (accel_long_mps2)")
    (ax,) = shown[0].axes
    assert ax.get_xscale() == "log"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["10", "100"]
    persist = next(c for c in ax.containers if c.get_label() == "persist")
    line = persist.lines[0]
    assert line.get_color() == "black" and line.get_linestyle() == "--"
