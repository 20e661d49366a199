"""95 % segment-bootstrap intervals for MAEs and for MAE differences between models.

Windows of one segment are strongly correlated (overlapping windows, one driver, one road), so
the unit of resampling is the segment, not the window: each of ``n_boot`` draws takes the test
segments with replacement (as many as there are) and recomputes the statistic over all windows
of the drawn segments. The interval is the 2.5th and 97.5th percentile of the draws.

Differences are paired: both models' errors on the same windows (joined by their keys), so the
segment-to-segment spread they share cancels. ``Interval.sign`` is the one reading of such an
interval (-1 below zero, 1 above, 0 holding zero); ``ordering`` states an order only when the
difference's interval excludes zero, and says "within noise" otherwise.

Implementation: per-segment sums of the window errors and window counts, then one matrix
product of the draws' segment counts with them: no Python loop over draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_BOOT = 2000
SEED = 0
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A statistic and its bootstrap interval (same unit as the statistic)."""

    value: float
    low: float
    high: float

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0 or self.high < 0

    @property
    def sign(self) -> int:
        """-1 when the whole interval is below zero, 1 when above, 0 when it holds zero (or is
        NaN): of an error difference a - b, -1 reads "a beats b", 0 "within noise"."""
        return -1 if self.high < 0 else 1 if self.low > 0 else 0

    def text(self, digits: int = 4, signed: bool = False) -> str:
        f = f"{{:{'+' if signed else ''}.{digits}f}}"
        return f"{f.format(self.value)} [{f.format(self.low)}, {f.format(self.high)}]"


def _draws(n_segments: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, G) how often each segment is drawn in each resample."""
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n_segments, size=(n_boot, n_segments))
    counts = np.zeros((n_boot, n_segments), np.float64)
    np.add.at(counts, (np.arange(n_boot)[:, None], picks), 1.0)
    return counts


def _segment_sums(values: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(G, K) the sum of ``values`` (W, K) over each segment's windows (segments sorted)."""
    names, index = np.unique(np.asarray(segments, dtype=str), return_inverse=True)
    sums = np.zeros((len(names), values.shape[1]))
    np.add.at(sums, index, values)
    return sums


def _intervals(point: np.ndarray, boot: np.ndarray) -> list[Interval]:
    """Each column's point value with the LEVEL interval of its resamples ``boot`` (B, K)."""
    tail = (1 - LEVEL) / 2 * 100
    lo, hi = np.percentile(boot, [tail, 100 - tail], axis=0)
    return [Interval(float(m), float(a), float(b)) for m, a, b in zip(point, lo, hi, strict=True)]


def segment_bootstrap(
    values: np.ndarray, segments: np.ndarray, n_boot: int = N_BOOT, seed: int = SEED
) -> list[Interval]:
    """The mean of ``values`` (W, K) over windows, per column, with its segment-bootstrap
    interval; ``segments`` (W,) names each window's segment."""
    values = np.asarray(values, np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if len(values) != len(segments):
        raise ValueError(f"{len(values)} windows but {len(segments)} segment names")
    if len(values) == 0:
        nan = float("nan")
        return [Interval(nan, nan, nan) for _ in range(values.shape[1])]
    sums = _segment_sums(values, segments)  # (G, K)
    counts = _segment_sums(np.ones((len(values), 1)), segments)[:, 0]  # (G,)
    draws = _draws(len(sums), n_boot, seed)  # (B, G)
    boot = (draws @ sums) / (draws @ counts)[:, None]  # (B, K)
    return _intervals(values.mean(axis=0), boot)


def segment_bootstrap_ratio(
    a: np.ndarray, b: np.ndarray, segments: np.ndarray, n_boot: int = N_BOOT, seed: int = SEED
) -> list[Interval]:
    """mean(``a``) / mean(``b``) per column, ``a`` and ``b`` (W, K) of the same windows (one
    model's errors over another's), with the interval of the ratio under the segment bootstrap
    (the same resamples for both)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or len(a) != len(segments):
        raise ValueError(f"{a.shape} and {b.shape} errors for {len(segments)} windows")
    sums_a, sums_b = _segment_sums(a, segments), _segment_sums(b, segments)  # (G, K)
    draws = _draws(len(sums_a), n_boot, seed)  # (B, G)
    return _intervals(a.sum(axis=0) / b.sum(axis=0), (draws @ sums_a) / (draws @ sums_b))


def ordering(name_a: str, name_b: str, diff: Interval, what: str = "MAE") -> str:
    """A sentence about ``diff`` = a - b of an error (lower is better), claiming an order only
    when its interval excludes zero."""
    d = diff.text(signed=True)
    if diff.sign == 0:
        return f"{name_a} vs {name_b}: within noise ({what} difference {d} m/s^2)"
    better, worse = (name_a, name_b) if diff.sign < 0 else (name_b, name_a)
    return f"{better} beats {worse} ({what} {name_a} - {name_b}: {d} m/s^2)"
