"""The segment bootstrap: intervals around the mean, resampling whole segments, honest orders."""

import numpy as np
import pytest

from training.uncertainty import Interval, ordering, segment_bootstrap


def test_interval_brackets_the_mean_and_resamples_segments_not_windows():
    rng = np.random.default_rng(1)
    seg = np.repeat([f"s{i}" for i in range(20)], 50)  # 20 segments x 50 windows
    offsets = rng.normal(0, 1.0, 20)  # a per-segment error level dominates
    err = np.repeat(offsets, 50) + rng.normal(0, 0.01, len(seg))
    (ci,) = segment_bootstrap(err, seg)
    assert ci.low < ci.value < ci.high
    # The spread is that of 20 segment levels, not of 1,000 independent windows.
    (by_window,) = segment_bootstrap(err, np.arange(len(err)).astype(str))
    assert ci.high - ci.low > 3 * (by_window.high - by_window.low)
    sd = offsets.std(ddof=1) / np.sqrt(20)
    assert 0.7 * 3.92 * sd < ci.high - ci.low < 1.3 * 3.92 * sd


def test_columns_are_separate_and_seeded():
    seg = np.repeat(["a", "b", "c", "d"], 3)
    v = np.stack([np.arange(12.0), np.zeros(12)], axis=1)
    a, b = segment_bootstrap(v, seg)
    assert b == Interval(0.0, 0.0, 0.0) and a.value == pytest.approx(5.5)
    assert segment_bootstrap(v, seg) == [a, b]  # same seed, same draws


def test_one_segment_gives_no_spread_and_mismatches_are_refused():
    (ci,) = segment_bootstrap(np.array([1.0, 3.0]), np.array(["a", "a"]))
    assert (ci.low, ci.value, ci.high) == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="3 windows but 2"):
        segment_bootstrap(np.zeros(3), np.array(["a", "b"]))


def test_ordering_is_stated_only_outside_the_noise():
    assert "within noise" in ordering("a", "b", Interval(-0.01, -0.03, 0.01))
    assert ordering("a", "b", Interval(-0.02, -0.03, -0.01)).startswith("a beats b")
    assert ordering("a", "b", Interval(0.02, 0.01, 0.03)).startswith("b beats a")


def test_sign_reads_an_interval_as_ordering_does():
    nan = float("nan")
    assert Interval(-0.02, -0.03, -0.01).sign == -1
    assert Interval(0.02, 0.01, 0.03).sign == 1
    assert Interval(-0.01, -0.03, 0.01).sign == 0
    assert Interval(0.0, 0.0, 0.0).sign == 0  # identical errors: no order
    assert Interval(nan, nan, nan).sign == 0  # no window: no order either


def test_the_ratio_of_two_error_means_and_its_interval():
    """Twice the errors is a ratio of exactly 2 in every resample; a noisy ratio's interval
    holds its point value and narrows with more segments."""
    from training.uncertainty import segment_bootstrap_ratio

    rng = np.random.default_rng(0)
    b = rng.uniform(0.1, 1.0, (400, 2))
    seg = np.repeat(np.arange(40), 10).astype(str)
    exact = segment_bootstrap_ratio(2 * b, b, seg)
    assert all(i.value == pytest.approx(2) and i.low == pytest.approx(2) for i in exact)
    a = b * rng.uniform(0.3, 0.9, b.shape)
    (r, _) = segment_bootstrap_ratio(a, b, seg)
    assert r.low < r.value < r.high and r.value == pytest.approx(a[:, 0].sum() / b[:, 0].sum())
    few = segment_bootstrap_ratio(a[:40], b[:40], seg[:40])[0]
    assert few.high - few.low > r.high - r.low
    with pytest.raises(ValueError):
        segment_bootstrap_ratio(a, b[:10], seg)
