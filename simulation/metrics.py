"""Replay metrics per event and per model, with 95 % event-bootstrap intervals.

Per event (over the steps the model drove, step 1 on; step 0 is the log's start state):
squared spacing and speed errors against the log, whether it collided (a bumper-to-bumper gap
<= 0) or failed (a non-finite prediction), the steps with time-to-collision under
``TTC_THRESHOLD_S`` (TTC = gap / closing speed while closing, closing = follower speed - leader
speed > 0) and the smallest TTC, and the squared jerk (the acceleration's change over dt, from
step 0 on); the log's own TTC and jerk over the same steps beside them.

Per model, each figure pools the events' sums (spacing MSE = all squared errors / all steps,
RMSE its square root, collisions per 1,000 events, ...). The interval: ``N_BOOT`` draws of the
events with replacement (the events are the units: the steps of one event are strongly
correlated), the figure recomputed on each, the 2.5th and 97.5th percentiles. Differences
between two models are paired: the same draws of the same events for both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulation.replay import Rollout
from training.uncertainty import LEVEL, N_BOOT, SEED, Interval

TTC_THRESHOLD_S = 1.5
# One event resampled is always itself: its "interval" has no width and would claim any order.
MIN_EVENTS = 2
# The per-event sums every figure is a function of, in this order.
SUMS = ("steps", "gap_se", "speed_se", "collided", "failed", "ttc_under", "jerk_sq",
        "jerk_n", "log_ttc_under", "log_jerk_sq", "log_jerk_n")  # fmt: skip
_I = {name: i for i, name in enumerate(SUMS)}


def ttc_s(gap_m: np.ndarray, follower_mps: np.ndarray, leader_mps: np.ndarray) -> np.ndarray:
    """Time-to-collision (s) per step: bumper gap / closing speed while closing, inf otherwise
    (0 at a gap <= 0 while closing)."""
    closing = np.asarray(follower_mps) - np.asarray(leader_mps)
    safe = np.where(closing > 0, closing, 1.0)
    return np.where(closing > 0, np.maximum(gap_m, 0.0) / safe, np.inf)


def jerk_mps3(accel_mps2: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """``(n - 1,)`` m/s^3: the acceleration's difference over each step's dt."""
    return np.diff(accel_mps2) / dt_s[1:]


@dataclass(frozen=True)
class EventMetrics:
    """One rollout's sums (``SUMS``) and its smallest TTCs (s, inf when never closing)."""

    sums: np.ndarray
    min_ttc_s: float
    log_min_ttc_s: float

    def value(self, name: str) -> float:
        return float(self.sums[_I[name]])


def event_metrics(r: Rollout) -> EventMetrics:
    """The metrics of one rollout (module docstring)."""
    d = slice(1, None)  # the steps the model drove
    ttc = ttc_s(r.gap_m[d], r.speed_mps[d], r.leader_speed_mps[d])
    log_ttc = ttc_s(r.logged_gap_m[d], r.logged_speed_mps[d], r.leader_speed_mps[d])
    jerk = jerk_mps3(r.accel_mps2, r.dt_s)
    log_jerk = jerk_mps3(r.logged_accel_mps2, r.dt_s)
    sums = np.array([
        r.steps - 1,
        np.sum((r.gap_m[d] - r.logged_gap_m[d]) ** 2),
        np.sum((r.speed_mps[d] - r.logged_speed_mps[d]) ** 2),
        float(r.collided), float(r.failed),
        np.sum(ttc < TTC_THRESHOLD_S), np.sum(jerk**2), jerk.size,
        np.sum(log_ttc < TTC_THRESHOLD_S), np.sum(log_jerk**2), log_jerk.size,
    ], dtype=np.float64)  # fmt: skip
    low = float(ttc.min()) if ttc.size else float("inf")
    log_low = float(log_ttc.min()) if log_ttc.size else float("inf")
    return EventMetrics(sums, low, log_low)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _gap(s, n):
    return _ratio(s[..., _I["gap_se"]], s[..., _I["steps"]])


# figure name -> (unit, function of the pooled sums (..., len(SUMS)) and the number of events
# pooled (...) -> the figure (...))
FIGURES = {
    "spacing_rmse_m": ("m", lambda s, n: np.sqrt(_gap(s, n))),
    "spacing_mse_m2": ("m^2", _gap),
    "speed_rmse_mps": ("m/s", lambda s, n: np.sqrt(_ratio(s[..., _I["speed_se"]],
                                                          s[..., _I["steps"]]))),
    "collisions_per_1000": ("", lambda s, n: 1000 * _ratio(s[..., _I["collided"]], n)),
    "ttc_under_share": ("", lambda s, n: _ratio(s[..., _I["ttc_under"]], s[..., _I["steps"]])),
    "rms_jerk_mps3": ("m/s^3", lambda s, n: np.sqrt(_ratio(s[..., _I["jerk_sq"]],
                                                           s[..., _I["jerk_n"]]))),
    "log_ttc_under_share": ("", lambda s, n: _ratio(s[..., _I["log_ttc_under"]],
                                                    s[..., _I["steps"]])),
    "log_rms_jerk_mps3": ("m/s^3", lambda s, n: np.sqrt(_ratio(s[..., _I["log_jerk_sq"]],
                                                               s[..., _I["log_jerk_n"]]))),
}  # fmt: skip
# Figures compared between models (lower is better for each).
COMPARED = ("spacing_rmse_m", "speed_rmse_mps", "collisions_per_1000", "ttc_under_share",
            "rms_jerk_mps3")  # fmt: skip


def draws(n_events: int, n_boot: int = N_BOOT, seed: int = SEED) -> np.ndarray:
    """``(n_boot, E)`` how often each event is drawn in each resample."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n_events, size=(n_boot, n_events))
    counts = np.zeros((n_boot, n_events))
    np.add.at(counts, (np.arange(n_boot)[:, None], picks), 1.0)
    return counts


def _interval(value: float, boot: np.ndarray) -> Interval:
    """``value`` with the percentile interval of its draws ``boot`` ``(B,)``; no interval
    (NaN bounds, so no order is claimed) from fewer than ``MIN_EVENTS`` events."""
    tail = (1 - LEVEL) / 2 * 100
    boot = boot[np.isfinite(boot)]
    if not boot.size:
        return Interval(value, float("nan"), float("nan"))
    lo, hi = np.percentile(boot, [tail, 100 - tail])
    return Interval(float(value), float(lo), float(hi))


def _figure(name: str, events: list[EventMetrics], weights: np.ndarray) -> np.ndarray:
    """Figure ``name`` over the events weighted by ``weights`` ``(E,)`` or ``(B, E)``."""
    sums = np.stack([e.sums for e in events])  # (E, S)
    return FIGURES[name][1](weights @ sums, weights.sum(axis=-1))


def pooled(name: str, events: list[EventMetrics]) -> float:
    """Figure ``name`` pooled over ``events`` (no interval): the value ``summarise`` reports,
    for a caller that needs it many times (the IDM's calibration, simulation/calibrate.py)."""
    return float(_figure(name, events, np.ones(len(events))))


@dataclass(frozen=True)
class Summary:
    """One model's figures (``FIGURES``) with intervals, and its counts."""

    label: str
    events: int
    figures: dict[str, Interval]
    collisions: int
    failures: int
    min_ttc_s: float
    log_min_ttc_s: float


def summarise(label: str, events: list[EventMetrics], w: np.ndarray) -> Summary:
    """The figures of one model over its events; ``w`` the draws (``draws(len(events))``)."""
    if len(events) < MIN_EVENTS:
        w = np.full((1, len(events)), np.nan)
    figs = {n: _interval(pooled(n, events), _figure(n, events, w)) for n in FIGURES}
    return Summary(
        label, len(events), figs,
        int(sum(e.value("collided") for e in events)),
        int(sum(e.value("failed") for e in events)),
        min((e.min_ttc_s for e in events), default=float("inf")),
        min((e.log_min_ttc_s for e in events), default=float("inf")),
    )  # fmt: skip


def paired_difference(
    name: str, a: list[EventMetrics], b: list[EventMetrics], w: np.ndarray
) -> Interval:
    """Figure ``name`` of model a minus model b on the same events, paired draws ``w``."""
    ones = np.ones(len(a))
    if len(a) < MIN_EVENTS:
        w = np.full((1, len(a)), np.nan)
    value = float(_figure(name, a, ones) - _figure(name, b, ones))
    return _interval(value, _figure(name, a, w) - _figure(name, b, w))


def ordering(a: str, b: str, name: str, diff: Interval) -> str:
    """A sentence about ``diff`` = a - b of ``name`` (lower is better), an order claimed only
    when its interval excludes zero."""
    unit = FIGURES[name][0]
    text = f"{name} {a} - {b}: {diff.text(3, signed=True)}{' ' + unit if unit else ''}"
    if not diff.excludes_zero:
        return f"{a} vs {b}: within noise ({text})"
    better, worse = (a, b) if diff.high < 0 else (b, a)
    return f"{better} beats {worse} ({text})"
