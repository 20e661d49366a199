"""The replay metrics (simulation/metrics.py) on hand-made rollouts: TTC, jerk, the pooled
figures, and the bootstrap's refusal to order what one event or equal models cannot."""

from __future__ import annotations

import numpy as np

from simulation import metrics as m
from simulation.events import Event
from simulation.replay import Rollout


def _rollout(gap, speed, leader=10.0, logged_gap=None, collided=False) -> Rollout:
    n = len(gap)
    gap, speed = np.asarray(gap, float), np.asarray(speed, float)
    accel = np.concatenate([[0.0], np.diff(speed) / 0.1])
    logged_gap = np.asarray(gap if logged_gap is None else logged_gap, float)
    return Rollout(
        Event("s", 0, n - 1, "a", (n - 1) * 0.1), np.arange(n) * 100_000, np.full(n, 0.1),
        np.zeros(n), speed, accel, gap, np.zeros(n), np.full(n, 10.0), np.zeros(n), logged_gap,
        np.full(n, leader), collided,
    )  # fmt: skip


def test_ttc_is_the_gap_over_the_closing_speed_while_closing():
    ttc = m.ttc_s(np.array([10.0, 10.0, 3.0, -1.0]), np.array([12.0, 9.0, 13.0, 11.0]), 10.0)
    assert ttc.tolist() == [5.0, np.inf, 1.0, 0.0]


def test_an_events_sums_and_a_models_pooled_figures():
    r = _rollout([20, 19, 18, 17], [10, 12, 12, 12], logged_gap=[20, 20, 20, 20])
    e = m.event_metrics(r)
    assert e.value("steps") == 3
    assert e.value("gap_se") == 1 + 4 + 9
    assert e.value("speed_se") == 3 * 4
    assert e.value("ttc_under") == 0 and e.min_ttc_s == 17 / 2
    assert np.allclose(m.jerk_mps3(r.accel_mps2, r.dt_s), [200.0, -200.0, 0.0])
    s = m.summarise("x", [e, e], m.draws(2))
    assert np.isclose(s.figures["spacing_mse_m2"].value, 14 / 3)
    assert np.isclose(s.figures["spacing_rmse_m"].value, np.sqrt(14 / 3))
    assert s.figures["collisions_per_1000"].value == 0 and s.collisions == 0


def test_one_event_gives_no_interval_and_no_order():
    good, bad = (
        m.event_metrics(_rollout([20, 20], [10, 10])),
        m.event_metrics(_rollout([20, 5], [10, 10], logged_gap=[20, 20])),
    )
    diff = m.paired_difference("spacing_rmse_m", [good], [bad], m.draws(1))
    assert np.isnan(diff.low) and "within noise" in m.ordering("a", "b", "spacing_rmse_m", diff)


def test_an_order_is_claimed_only_where_the_paired_interval_excludes_zero():
    rng = np.random.default_rng(0)
    a, b = [], []
    for _ in range(20):
        truth = 20 + rng.normal(size=5)
        a.append(m.event_metrics(_rollout(truth + 0.1 * rng.normal(size=5), [10] * 5,
                                          logged_gap=truth)))  # fmt: skip
        b.append(m.event_metrics(_rollout(truth + 2 * rng.normal(size=5), [10] * 5,
                                          logged_gap=truth)))  # fmt: skip
    w = m.draws(20)
    diff = m.paired_difference("spacing_rmse_m", a, b, w)
    assert diff.high < 0 and m.ordering("a", "b", "spacing_rmse_m", diff).startswith("a beats b")
    same = m.paired_difference("spacing_rmse_m", a, a, w)
    assert same.value == 0 and "within noise" in m.ordering("a", "a", "spacing_rmse_m", same)
