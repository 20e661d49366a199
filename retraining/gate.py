"""The promotion gate: whether a challenger replaces the champion, and every reason why.

Pure functions of evaluations on the frozen benchmark (retraining/frozen_set.py); no I/O. The
gate's number per model is the benchmark MAE averaged over targets and horizons (m/s^2), and
a challenger passes when

1. there is no champion yet, or its MAE is lower than the champion's with the 95 %
   segment-bootstrap interval of the paired difference (challenger - champion, on the windows
   both predicted; training/report.py's ``paired_difference``) entirely below zero, and
2. no judged slice is worse: for each slice (time of day, weather, location, with / without a
   front car) holding at least ``min_slice_windows`` benchmark windows, the challenger's MAE
   there exceeds the champion's by at most ``slice_bound_mps2``. Smaller slices are reported
   with their numbers but not judged (a handful of windows is noise).

3. the server can load it (``servable``, e.g. serving/predictor.py's ``load_predictor``): a
   champion that ``drivecast serve`` refuses would leave the old model serving while the
   registry names another.

Of the challengers that pass, the one with the lowest benchmark MAE is promoted. Each check
of each challenger, passed or not, is a sentence in its ``reasons``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from retraining.config import GateConfig
from retraining.frozen_set import pooled, subset
from training.evaluate import Evaluation
from training.report import paired_difference
from training.uncertainty import Interval, segment_bootstrap

# An evaluation's windows → {slice dimension: (W,) label of each window}
Labels = Callable[[Evaluation], dict[str, np.ndarray]]


def mae(ev: Evaluation) -> Interval:
    """The MAE over targets and horizons of ``ev``'s windows, with its interval (m/s^2)."""
    return segment_bootstrap(pooled(ev).window_errors(), ev.segment)[0]


def mae_by_target(ev: Evaluation) -> dict[str, Interval]:
    """Each target's MAE with its interval (m/s^2)."""
    cis = segment_bootstrap(ev.window_errors(), ev.segment)
    return dict(zip(ev.target_names, cis, strict=True))


def _ci(i: Interval | None) -> dict[str, float] | None:
    return None if i is None else {"value": i.value, "low": i.low, "high": i.high}


@dataclass
class SliceCheck:
    """One slice of the benchmark: both models' MAE there and the paired difference."""

    dimension: str
    value: str
    windows: int
    segments: int
    champion_mae: float
    challenger_mae: float
    difference: Interval
    judged: bool
    worse: bool

    def to_json(self) -> dict[str, Any]:
        return {"dimension": self.dimension, "value": self.value, "windows": self.windows,
                "segments": self.segments, "champion_mae": self.champion_mae,
                "challenger_mae": self.challenger_mae, "difference": _ci(self.difference),
                "judged": self.judged, "worse": self.worse}  # fmt: skip


@dataclass
class Verdict:
    """The gate's checks of one challenger."""

    ref: str
    windows: int
    mae: Interval
    mae_by_target: dict[str, Interval]
    difference: Interval | None = None
    difference_by_target: dict[str, Interval] | None = None
    slices: list[SliceCheck] = field(default_factory=list)
    passed: bool = False
    reasons: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "ref": self.ref,
            "windows": self.windows,
            "mae": _ci(self.mae),
            "mae_by_target": {k: _ci(v) for k, v in self.mae_by_target.items()},
            "difference": _ci(self.difference),
            "difference_by_target": None if self.difference_by_target is None
            else {k: _ci(v) for k, v in self.difference_by_target.items()},
            "slices": [s.to_json() for s in self.slices],
            "passed": self.passed,
            "reasons": self.reasons,
        }  # fmt: skip


@dataclass
class Decision:
    """What the gate decided: the version to promote (None: the champion stays), each
    challenger's verdict, the champion's benchmark MAE, and the reason in one paragraph."""

    promote: str | None
    verdicts: list[Verdict]
    champion_mae: Interval | None
    reason: str


def _slice_checks(
    champion: Evaluation, challenger: Evaluation, labels: Labels, cfg: GateConfig
) -> list[SliceCheck]:
    out = []
    lab_a, lab_b = labels(challenger), labels(champion)
    for dim in cfg.slices:
        for value in sorted(set(lab_a[dim].tolist())):
            a = pooled(subset(challenger, lab_a[dim] == value))
            b = pooled(subset(champion, lab_b[dim] == value))
            try:
                diff = paired_difference(a, b)[0]
            except ValueError:  # the champion predicted none of these windows
                continue
            judged = min(len(a.pred), len(b.pred)) >= cfg.min_slice_windows
            out.append(SliceCheck(dim, str(value), len(a.pred), len(set(a.segment.tolist())),
                                  mae(b).value, mae(a).value, diff, judged,
                                  judged and diff.value > cfg.slice_bound_mps2))  # fmt: skip
    return out


def verdict(
    ref: str,
    challenger: Evaluation,
    champion: tuple[str, Evaluation] | None,
    labels: Labels,
    cfg: GateConfig,
) -> Verdict:
    """The gate's checks of ``challenger`` (its benchmark windows) against ``champion``."""
    if not len(challenger.pred):
        nan = Interval(float("nan"), float("nan"), float("nan"))
        return Verdict(ref, 0, nan, {}, reasons=["no benchmark window: cannot be judged"])
    v = Verdict(ref, len(challenger.pred), mae(challenger), mae_by_target(challenger))
    if champion is None:
        v.passed = True
        v.reasons.append(f"benchmark MAE {v.mae.text()} m/s^2; no champion yet")
        return v
    champ_ref, champ = champion
    try:
        v.difference = paired_difference(pooled(challenger), pooled(champ))[0]
        by_target = paired_difference(challenger, champ)
    except ValueError:
        v.reasons.append(f"shares no benchmark window with the champion {champ_ref}")
        return v
    v.difference_by_target = dict(zip(challenger.target_names, by_target, strict=True))
    d = v.difference
    head = (f"benchmark MAE {v.mae.text()} vs champion {champ_ref} {mae(champ).text()} m/s^2, "
            f"difference {d.text(signed=True)}")  # fmt: skip
    if d.high < 0:
        v.reasons.append(f"{head}: lower, its 95 % interval below zero")
    elif d.low > 0:
        v.reasons.append(f"{head}: higher (worse)")
    else:
        v.reasons.append(f"{head}: not lower beyond noise (the interval includes zero)")
    v.slices = _slice_checks(champ, challenger, labels, cfg)
    worse = [s for s in v.slices if s.worse]
    for s in worse:
        v.reasons.append(
            f"slice {s.dimension}={s.value}: MAE {s.challenger_mae:.4f} vs {s.champion_mae:.4f}, "
            f"{s.difference.value:+.4f} m/s^2 worse than the champion (bound "
            f"{cfg.slice_bound_mps2:+.4f}, {s.windows} windows)"
        )
    small = [f"{s.dimension}={s.value}" for s in v.slices if not s.judged]
    if small:
        v.reasons.append(f"not judged, under {cfg.min_slice_windows} windows: {', '.join(small)}")
    if not worse and v.slices:
        v.reasons.append(
            f"no judged slice worse by more than {cfg.slice_bound_mps2:+.4f} m/s^2 "
            f"({sum(s.judged for s in v.slices)} slices judged)"
        )
    v.passed = d.high < 0 and not worse
    return v


def judge(
    challengers: list[tuple[str, Evaluation]],
    champion: tuple[str, Evaluation] | None,
    labels: Labels,
    cfg: GateConfig,
    servable: Callable[[str], str | None] | None = None,
) -> Decision:
    """Every challenger's verdict and the decision (module docstring). ``servable(ref)``: why
    the server cannot serve that version, or None when it can (asked only of those that pass
    the other checks)."""
    verdicts = [verdict(ref, ev, champion, labels, cfg) for ref, ev in challengers]
    for v in verdicts:
        if v.passed and servable is not None:
            problem = servable(v.ref)
            if problem:
                v.passed = False
                v.reasons.append(f"not promotable: the server cannot serve it ({problem})")
    champ_mae = mae(champion[1]) if champion is not None and len(champion[1].pred) else None
    passed = sorted((v for v in verdicts if v.passed), key=lambda v: v.mae.value)
    each = "; ".join(f"{v.ref}: {'; '.join(v.reasons)}" for v in verdicts)
    if passed:
        best = passed[0]
        why = "lowest benchmark MAE of those that passed" if len(passed) > 1 else "it passed"
        return Decision(best.ref, verdicts, champ_mae,
                        f"promoted {best.ref} ({why}). {each}")  # fmt: skip
    stays = f"champion {champion[0]} stays" if champion else "no champion"
    return Decision(None, verdicts, champ_mae, f"rejected, {stays}. {each}")
