"""Moving averages over time (axis 0) with shrinking windows at the edges.

Each output row is the mean of the rows of its window that exist: near the ends the window
shrinks instead of padding with zeros or repeating edge values. This is exactly what SQL
computes for

- centred:  ``AVG(x) OVER (ORDER BY timestamp_micros ROWS BETWEEN k PRECEDING AND k FOLLOWING)``
  with ``k = (window - 1) / 2``,
- trailing: ``AVG(x) OVER (ORDER BY timestamp_micros ROWS BETWEEN w - 1 PRECEDING AND CURRENT
  ROW)`` with ``w = window``,

so the dataset builder's SQL and these functions agree row for row. A NaN reaches only the
windows that contain it (as a NaN DOUBLE does in SQL AVG; SQL would skip a NULL instead).

The centred average is the paper's smoothing (9 points): it reads k future rows, so it leaks
the future into a model's inputs. The trailing (causal) average reads only the current and
past rows. Units and frame of reference are those of the input.
"""

from __future__ import annotations

import numpy as np


def _window_mean(x: np.ndarray, before: int, after: int) -> np.ndarray:
    """Mean over rows t - before .. t + after of ``x`` ``(T, ...)``, available rows only."""
    arr = np.asarray(x, dtype=float)
    n = arr.shape[0]
    if n == 0:
        return arr.copy()
    width = before + after + 1
    # Zero rows on both sides add nothing to the sums (the counts exclude them); summing the
    # window's shifted slices is ~8x faster than np.pad + sliding_window_view on a served
    # 14-frame window (the serving hot path), and gives the same sums in the same order.
    padded = np.zeros((n + width - 1, *arr.shape[1:]))
    padded[before : before + n] = arr
    total = padded[:n].copy()
    for k in range(1, width):
        total += padded[k : k + n]
    t = np.arange(n)
    count = np.minimum(t + after, n - 1) - np.maximum(t - before, 0) + 1
    return total / count.reshape((-1,) + (1,) * (arr.ndim - 1))


def centred_moving_average(x: np.ndarray, window: int = 9) -> np.ndarray:
    """Centred moving average of ``x`` ``(T, ...)`` over ``window`` (odd) rows of axis 0.

    Row t averages rows max(0, t - k) .. min(T - 1, t + k), k = (window - 1) // 2.
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"a centred window must be odd and >= 1, got {window}")
    k = (window - 1) // 2
    return _window_mean(x, k, k)


def trailing_moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Causal moving average of ``x`` ``(T, ...)`` over the current and ``window - 1`` past rows.

    Row t averages rows max(0, t - window + 1) .. t; no future row reaches row t.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    return _window_mean(x, window - 1, 0)
