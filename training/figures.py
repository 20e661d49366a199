"""The report's figures, each written as PNG (150 dpi) and PDF, accelerations in m/s^2.

- ``learning_curves``: train and validation loss per epoch of each torch model, integer epoch
  ticks (epochs counted from 1), a labelled line at the best epoch (the weights kept).
- ``pred_vs_true``: predicted against true acceleration per model and target, all horizons,
  axes scaled to the data (equal on both axes), the identity line, the panel's MAE in its
  title.
- ``mae_by_horizon``: MAE against the horizon (1..P frames after the last observed one), one
  line per model with its 95 % band, one panel per target, persist black and dashed; a model
  far above the others is drawn off scale (marked, its range in the legend), the legend beside
  the panel.
- ``learning_curve``: test MAE against the number of training segments (log axis) of datasets
  of one recipe, one line per model with 95 % error bars, persist black and dashed.
- ``time_plot``: the paper's figure: predicted and true acceleration against frame index for a
  few test segments, the y axis [-2, 2] m/s^2 as in the paper when the data fit, widened (and
  saying so) when they do not.

``plot_time_series(ax, ...)`` draws one panel of the time plot on any matplotlib Axes and
``segment_series`` extracts its arrays from an Evaluation, so other figures (the browser's
video) draw the same thing.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np

from training.evaluate import Evaluation
from training.uncertainty import Interval

DPI = 150
TIME_PLOT_YLIM = (-2.0, 2.0)  # m/s^2, the paper's time plot only
UNIT = "m/s²"


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display here or in CI): every
    figure of the project, the report's, the simulations' and the benchmarks', is drawn with it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def style(i: int) -> dict:
    """Line style of the i-th model: 20 colours, then other markers (14 models must differ)."""
    import matplotlib

    return {"color": matplotlib.colormaps["tab20"](i % 20), "marker": "osD^v"[i // 20 % 5]}


def save(fig, path_png: str) -> list[str]:
    """Write ``fig`` as PNG (``DPI``) and as PDF beside it; returns both paths."""
    pdf = os.path.splitext(path_png)[0] + ".pdf"
    fig.savefig(path_png, dpi=DPI, bbox_inches="tight")
    fig.savefig(pdf, bbox_inches="tight")
    pyplot().close(fig)
    return [path_png, pdf]


def axis_label(target: str, index: int) -> str:
    """``x (accel_long_mps2)``: the paper's component letter and the column."""
    return f"{'xyz'[index]} ({target})" if index < 3 else target


def _grid(n: int, cols: int, w: float, h: float):
    plt = pyplot()
    cols = max(1, min(n, cols))
    rows = max(1, (n + cols - 1) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(w * cols, h * rows), squeeze=False)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    return fig, list(axes.flat)


def learning_curves(curves: Sequence[tuple[str, dict]], path: str) -> list[str]:
    """``curves``: (model, history dict of training/train.py) per torch model."""
    from matplotlib.ticker import MaxNLocator

    fig, axes = _grid(len(curves), 4, 4.0, 3.0)
    for ax, (name, h) in zip(axes, curves, strict=False):
        epochs = np.arange(1, len(h["train_loss"]) + 1)
        ax.plot(epochs, h["train_loss"], marker=".", label="train")
        if h.get("validation", True) and any(v is not None for v in h["val_loss"]):
            val = [np.nan if v is None else v for v in h["val_loss"]]
            ax.plot(epochs, val, marker=".", label="validation")
        if h["best_epoch"] >= 0:
            best = h["best_epoch"] + 1
            ax.axvline(best, color="grey", ls=":", lw=1, label=f"best epoch {best}")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_ylabel("MSE of standardised targets")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def pred_vs_true(evals: Sequence[tuple[str, Evaluation]], path: str) -> list[str]:
    """Predicted against true per model (rows) and target (columns), every horizon."""
    plt = pyplot()
    k = max(len(ev.target_names) for _, ev in evals)
    fig, axes = plt.subplots(len(evals), k, figsize=(3.4 * k, 3.2 * len(evals)), squeeze=False)
    for i, (name, ev) in enumerate(evals):
        for j, target in enumerate(ev.target_names):
            ax = axes[i, j]
            true, pred = ev.true[..., j].ravel(), ev.pred[..., j].ravel()
            ax.scatter(true, pred, s=2, alpha=0.3, rasterized=True)
            both = np.concatenate([true, pred])
            lo, hi = (float(both.min()), float(both.max())) if both.size else (-1.0, 1.0)
            pad = 0.05 * (hi - lo or 1.0)
            lim = (lo - pad, hi + pad)
            ax.plot(lim, lim, color="grey", lw=1)
            ax.set_xlim(lim)
            ax.set_ylim(lim)
            ax.set_aspect("equal")
            mae = float(np.abs(pred - true).mean()) if true.size else float("nan")
            # In the title, not inside the axes: a box there hid the points of a model
            # whose predictions sit in that corner (zero on negative truths).
            ax.set_title(f"{name}: {axis_label(target, j)}\nMAE {mae:.3f} {UNIT}", fontsize=9)
            ax.set_xlabel(f"true ({UNIT})")
            ax.set_ylabel(f"predicted ({UNIT})")
        for j in range(len(ev.target_names), k):
            axes[i, j].axis("off")
    fig.tight_layout()
    return save(fig, path)


OFF_SCALE = 3.0  # a curve whose peak is this many times the next one's is drawn off scale
REFERENCE = "persist"  # the baseline every model is read against: drawn black and dashed
REFERENCE_STYLE = {"color": "black", "ls": "--", "marker": "s", "lw": 1.6, "zorder": 3}
BAND_ALPHA = 0.15


def off_scale(peaks: Sequence[float]) -> set[int]:
    """Indices of the curves drawn off scale: from the highest peak down, one whose peak is
    more than ``OFF_SCALE`` times the next highest (at least one curve stays on scale)."""
    order = sorted(range(len(peaks)), key=lambda i: -peaks[i])
    out: set[int] = set()
    for a, b in zip(order, order[1:], strict=False):
        if not peaks[a] > OFF_SCALE * peaks[b]:
            break
        out.add(a)
    return out


def _line_style(i: int, name: str) -> dict:
    """The i-th model's style; the reference (persist) black and dashed whatever its place."""
    return dict(REFERENCE_STYLE) if name == REFERENCE else style(i)


def _draw_curves(ax, curves: Sequence[tuple[int, str, np.ndarray, np.ndarray | None, np.ndarray]],
                 bands: bool) -> float | None:  # fmt: skip
    """Draw ``(i, name, x, y, (2, n) interval or None)`` curves on ``ax``, a band (or error
    bars: ``bands`` False) per interval. A curve whose peak is ``off_scale`` is drawn at the
    clipped axis's top edge with ``^`` markers, its range in the legend, and no interval.
    The reference (persist) is never drawn off scale, nor any curve below it: the axis holds
    what every model is read against. Returns the axis top when clipped (None when not)."""
    peaks = [float(np.nanmax(y)) if np.isfinite(y).any() else 0.0 for _, _, _, y, _ in curves]
    ref = [peaks[k] for k, c in enumerate(curves) if c[1] == REFERENCE]
    far = {k for k in off_scale(peaks) if not ref or peaks[k] > ref[0]}
    top = None
    if far:
        highs = [max(peaks[k], float(np.nanmax(ci[1])) if ci is not None else 0.0)
                 for k, (_, _, _, _, ci) in enumerate(curves) if k not in far]  # fmt: skip
        top = 1.15 * max(highs)
    for k, (i, name, x, y, ci) in enumerate(curves):
        st = _line_style(i, name)
        if k in far:
            label = f"{name} (off scale: {np.nanmin(y):.3g} to {peaks[k]:.3g})"
            ax.plot(x, np.minimum(y, 0.98 * top), ms=5, label=label, **(st | {"marker": "^"}))
            continue
        if ci is not None and bands:
            ax.fill_between(x, ci[0], ci[1], color=st["color"], alpha=BAND_ALPHA, lw=0)
        if ci is not None and not bands:
            yerr = np.abs(np.vstack([y - ci[0], ci[1] - y]))
            ax.errorbar(x, y, yerr=yerr, ms=4, capsize=3, label=name, **st)
        else:
            ax.plot(x, y, ms=3, label=name, **st)
    if top is not None:
        ax.set_ylim(0.0, top)
    return top


def _interval_array(intervals: Sequence[Interval]) -> np.ndarray:
    """(2, n) low and high of a sequence of Intervals."""
    return np.array([[c.low for c in intervals], [c.high for c in intervals]], np.float64)


def mae_by_horizon(
    evals: Sequence[tuple[str, Evaluation]],
    path: str,
    cis: Mapping[str, Sequence[Sequence[Interval]]] | None = None,
) -> list[str]:
    """MAE against horizon (1..P), a line per model, a panel per target. ``cis`` (model ->
    per target a list of P Intervals, training/uncertainty.py) draws each model's 95 % band;
    persist (``REFERENCE``) is drawn black and dashed so every model reads against it. A model
    far above the others (``off_scale``) would squeeze them into the bottom band: the axis is
    clipped above the others, its curve drawn at the top edge with ``^`` markers and its range
    in the legend. The legend sits beside the panel, never over a curve."""
    plt = pyplot()
    targets = max((ev.target_names for _, ev in evals), key=len)
    fig, axes = plt.subplots(1, len(targets), figsize=(6.0 * len(targets), 3.5), squeeze=False)
    for j, target in enumerate(targets):
        ax = axes[0, j]
        curves = []
        for i, (name, ev) in enumerate(evals):
            if j >= len(ev.target_names):
                continue
            per = ev.horizon_errors(j).mean(axis=0)  # (P,)
            ci = _interval_array(cis[name][j]) if cis and name in cis else None
            curves.append((i, name, np.arange(1, len(per) + 1), per, ci))
        top = _draw_curves(ax, curves, bands=True)
        ax.set_xticks(np.arange(1, max(len(c[2]) for c in curves) + 1))
        ax.set_xlabel("horizon (frames after the last observed, 0.1 s each)")
        ax.set_ylabel(f"test MAE ({UNIT})")
        clipped = f", axis clipped at {top:.3g}: ^ off scale" if top is not None else ""
        bands = "; bands: 95 % segment bootstrap" if cis else ""
        ax.set_title(axis_label(target, j) + clipped + bands, fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save(fig, path)


DODGE = 0.012  # decades between neighbouring models' points on the learning curve's log axis


def learning_curve(
    curves: Sequence[tuple[str, Sequence[tuple[int, Interval]]]], path: str, target: str
) -> list[str]:
    """Test MAE of ``target`` against the number of training segments (log axis): ``curves``
    holds (model, [(training segments, Interval), ...]) per model, a line with 95 % error
    bars each, persist (``REFERENCE``) black and dashed. The models' points are dodged
    sideways by ``DODGE`` decades each so their bars do not hide one another; the ticks are
    the datasets' segment counts. A model far above the others is drawn off scale as in
    ``mae_by_horizon``."""
    from matplotlib.ticker import NullFormatter, NullLocator

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    drawn = []
    for i, (name, points) in enumerate(curves):
        pts = sorted(points, key=lambda p: p[0])
        shift = 10 ** (DODGE * (i - (len(curves) - 1) / 2))
        x = np.array([n for n, _ in pts], np.float64) * shift
        y = np.array([c.value for _, c in pts], np.float64)
        drawn.append((i, name, x, y, _interval_array([c for _, c in pts])))
    top = _draw_curves(ax, drawn, bands=False)
    ax.set_xscale("log")
    ticks = sorted({n for _, pts in curves for n, _ in pts})
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xticks(ticks, [str(n) for n in ticks])
    ax.set_xlabel("training segments (log scale; points dodged sideways)")
    ax.set_ylabel(f"test MAE ({UNIT})")
    clipped = f"; axis clipped at {top:.3g}: ^ off scale" if top is not None else ""
    ax.set_title(f"{target}: 95 % segment-bootstrap intervals{clipped}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return save(fig, path)


def segment_series(
    ev: Evaluation, segment: str, target: int, horizon: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frame_index, true, predicted)`` of one segment, in frame order: the prediction made
    ``horizon`` frames ahead, placed at the frame it predicts (last observed + ``horizon``)."""
    sel = np.flatnonzero(ev.segment == segment)
    order = sel[np.argsort(ev.frame_index[sel], kind="stable")]
    frames = ev.frame_index[order].astype(np.int64) + horizon
    return frames, ev.true[order, horizon - 1, target], ev.pred[order, horizon - 1, target]


def plot_time_series(
    ax,
    frames: np.ndarray,
    true: np.ndarray,
    pred: np.ndarray,
    ylabel: str,
    title: str = "",
    ylim: tuple[float, float] | None = TIME_PLOT_YLIM,
    label: str = "predicted",
) -> None:
    """One panel of the paper's time plot on ``ax``: true and predicted acceleration (m/s^2)
    against frame index. The y axis is ``ylim`` (the paper's ±2 m/s^2) when the data fit in
    it; values beyond it widen the axis to hold them, and the title says so."""
    ax.plot(frames, true, color="black", lw=1.2, label="true")
    ax.plot(frames, pred, color="tab:red", lw=1.0, ls="--", label=label)
    if ylim is not None:
        values = np.concatenate([np.ravel(true), np.ravel(pred)])
        values = values[np.isfinite(values)]
        lo, hi = ylim
        if len(values) and (values.min() < lo or values.max() > hi):
            pad = 0.05 * (max(hi, values.max()) - min(lo, values.min()))
            lo, hi = min(lo, values.min() - pad), max(hi, values.max() + pad)
            title = (f"{title}: " if title else "") + (
                f"y widened to [{lo:.1f}, {hi:.1f}] (the paper's {ylim[0]:g} to {ylim[1]:g} "
                "would clip the data)"
            )
        ax.set_ylim(lo, hi)
    ax.set_xlabel("frame index")
    ax.set_ylabel(f"{ylabel} ({UNIT})")
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")


def time_plot(
    name: str, ev: Evaluation, path: str, n_segments: int = 3, horizon: int = 1
) -> list[str]:
    """The paper's time plot of model ``name``: ``n_segments`` test segments (the ones with
    the most windows) × the first two targets (x and y)."""
    plt = pyplot()
    segs, counts = np.unique(ev.segment.astype(str), return_counts=True)
    chosen = [segs[i] for i in np.argsort(-counts, kind="stable")[:n_segments]]
    k = min(2, len(ev.target_names))
    fig, axes = plt.subplots(len(chosen), k, figsize=(6.0 * k, 2.6 * len(chosen)), squeeze=False)
    for i, seg in enumerate(chosen):
        for j in range(k):
            frames, true, pred = segment_series(ev, seg, j, horizon)
            short = seg if len(seg) <= 28 else seg[:25] + "..."
            plot_time_series(
                axes[i, j],
                frames,
                true,
                pred,
                axis_label(ev.target_names[j], j),
                f"{name}, {short}",
                label=f"predicted ({horizon} ahead)",
            )
    fig.tight_layout()
    return save(fig, path)
