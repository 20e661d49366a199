"""Platoons with stand-in models (simulation/platoon.py, no registry): the leader is the script,
the kinematics integrate, constant speed collides under a brake as a finding, a string that
copies its predecessor's acceleration amplifies exactly when its gain is above 1, the ratios,
a NaN ends only its own platoon, and the policy's window fills the straight road's inputs."""

from __future__ import annotations

import numpy as np
import pytest

from feature_store.recipes import CORRECTED_FEATURES, CORRECTED_TARGETS, get_recipe
from simulation import platoon as pl
from simulation.policy import ACCEL_BOUNDS_MPS2, GAP, LEAD_ACCEL, REL_SPEED, SPEED, Policy

RECIPE = get_recipe("corrected")
INPUTS = (*CORRECTED_FEATURES, *CORRECTED_TARGETS)
EGO_FRONT_M = 2.6


class Stub:
    """What Policy reads of a served Predictor, with ``rule(xs) -> (N,)`` accelerations from
    the smoothed window ``xs`` (N, past, F) as the model's forward."""

    name, version, recipe, inputs, targets = "stub", "v0", RECIPE, INPUTS, CORRECTED_TARGETS
    history = RECIPE.past + RECIPE.smoothing.preceding

    def __init__(self, rule):
        self.rule = rule
        self.calls: list[int] = []

    def forward(self, xs, steps=None):
        self.calls.append(len(xs))
        out = np.zeros((len(xs), steps or RECIPE.future, len(CORRECTED_TARGETS)), np.float32)
        out[:, :, 0] = np.asarray(self.rule(xs))[:, None]
        return out


def col(name):
    return INPUTS.index(name)


def run(rule, perturbations, followers=4):
    policy = Policy(Stub(rule))
    warm = pl.warm_up(policy, EGO_FRONT_M)
    return warm, pl.drive(policy, perturbations, followers, warm.start, EGO_FRONT_M,
                          pl.run_time_s())  # fmt: skip


def follow(xs):
    """A car-following rule with a gap and a closing-speed term (m/s^2)."""
    gap = xs[:, -1, col(GAP)] - EGO_FRONT_M
    return 0.08 * (gap - 20.0) + 0.6 * xs[:, -1, col(REL_SPEED)]


def copy(gain, delay=3):
    """The predecessor's acceleration ``delay`` frames before the last, times ``gain``."""
    return lambda xs: gain * xs[:, -1 - delay, col(LEAD_ACCEL)]


def test_the_leader_is_exactly_the_script():
    _, runs = run(lambda xs: np.zeros(len(xs)), list(pl.PERTURBATIONS), followers=1)
    t = runs[0].time_s
    assert t[0] == -pl.LEAD_IN_S and t[-1] == pytest.approx(pl.RUN_S)
    assert np.allclose(np.diff(t), pl.DT_S)
    want = {
        "dip": np.select([t < 0, t <= 2.5, t <= 7.5], [15.0, 15 - 2 * t, 10 + (t - 2.5)], 15.0),
        "brake": np.select([t < 0, t <= 2.5], [15.0, 15 - 6 * t], 0.0),
        "sine": np.where(t < 0, 15.0, 15 + 2 * np.sin(2 * np.pi * t / 10)),
    }
    for p in runs:
        v, a, x = p.speed_mps[0], p.accel_mps2[0], p.position_m[0]
        assert np.allclose(v, want[p.perturbation], atol=1e-9), p.perturbation
        assert np.allclose(a[1:], np.diff(v) / pl.DT_S)
        assert x[0] == 0 and np.allclose(np.diff(x), (v[1:] + v[:-1]) / 2 * pl.DT_S)
    dip = runs[0].accel_mps2[0]
    assert np.allclose(dip[(t > 0.05) & (t < 2.45)], -2)
    assert np.allclose(dip[(t > 2.55) & (t < 7.45)], 1)
    assert np.all(runs[1].speed_mps[0][t >= 2.5] == 0)


def test_positions_integrate_speeds_and_speeds_integrate_accelerations():
    warm, runs = run(follow, list(pl.PERTURBATIONS))
    assert warm.settled and warm.gap_m == pytest.approx(20.0, abs=0.05)
    lo, hi = ACCEL_BOUNDS_MPS2
    for p in runs:
        for i in range(1, p.followers + 1):
            e = p.end[i] + 1
            x, v, a = p.position_m[i, :e], p.speed_mps[i, :e], p.accel_mps2[i, :e]
            assert np.allclose(np.diff(x), (v[1:] + v[:-1]) / 2 * pl.DT_S)
            assert np.allclose(np.diff(v), a[1:] * pl.DT_S)
            assert np.all(v >= 0) and np.all((a >= lo - 1e-9) & (a <= hi + 1e-9))
            assert np.all(np.isnan(p.speed_mps[i, e:]))
            gap = p.position_m[i - 1, :e] - pl.CAR_LENGTH_M - x
            assert np.allclose(p.gap_m[i - 1, :e], gap)
        # The followers start at the warm-up's gap, one behind the other.
        assert np.allclose(p.gap_m[:, 0], warm.gap_m)
    brake = runs[1]
    assert not brake.collided.any() and np.all(brake.speed_mps[1:, -1] < 0.05)


def test_every_follower_of_every_perturbation_moves_in_one_forward_per_step():
    stub = Stub(follow)
    policy = Policy(stub)
    warm = pl.warm_up(policy, EGO_FRONT_M)
    stub.calls.clear()
    t = pl.run_time_s()
    pl.drive(policy, list(pl.PERTURBATIONS), 5, warm.start, EGO_FRONT_M, t)
    assert stub.calls == [3 * 5] * (len(t) - 1)


def test_constant_speed_collides_under_a_brake_as_a_finding():
    warm, (dip, brake) = run(lambda xs: np.zeros(len(xs)), ["dip", "brake"])
    assert warm.settled and warm.gap_m == pl.START_GAP_M
    for p in (dip, brake):
        for i in range(1, p.followers + 1):
            assert np.all(p.speed_mps[i, : p.end[i] + 1] == pl.CRUISE_MPS)
    assert not dip.collided.any()  # the dip loses 18.75 m of the 30
    assert brake.collided.all() and not brake.failed
    s = pl.stability(brake)
    assert s.collisions == brake.followers and not s.string_stable
    assert np.all(s.min_gap_m <= 0)
    # A collided car stays where it stopped: the one behind it hits it later.
    assert np.all(np.diff(brake.end[1:]) > 0)
    stable, why = pl.verdict(warm, brake)
    assert stable is False and "4 of 4 followers collided" in why


@pytest.mark.parametrize(("gain", "stable"), [(0.8, True), (1.0, True), (1.2, False)])
def test_a_string_copying_its_predecessors_acceleration_amplifies_by_its_gain(gain, stable):
    """Follower i's speed deviation is ``gain`` times a delayed moving average of its
    predecessor's, so its peak over the predecessor's is at most ``gain``, and close to it on a
    slow sine (the trailing average of 0.5 s barely damps a 10 s period)."""
    warm, (p,) = run(copy(gain), ["sine"])
    s = pl.stability(p)
    assert not s.collisions and not s.failed
    assert np.all(s.ratios <= gain + 1e-4) and np.all(s.ratios >= gain * 0.97)
    assert s.string_stable is stable
    assert pl.verdict(warm, p)[0] is stable


def test_the_ratios_on_a_hand_made_example():
    t = np.array([-1.0, 0.0, 1.0, 2.0])
    speed = np.array([
        [20.0, 15.0, 10.0, 15.0],  # before 0 not counted: 5
        [15.0, 15.0, 21.0, 15.0],  # 6
        [15.0, 18.0, 15.0, np.nan],  # 3 (NaN after its end)
        [15.0, 15.0, 15.0, 15.0],  # 0
        [15.0, 15.0, 15.0, 15.0],  # 0
        [15.0, 17.0, 15.0, 15.0],  # 2
    ])  # fmt: skip
    peak = pl.peak_deviations(speed, t)
    assert peak.tolist() == [5.0, 6.0, 3.0, 0.0, 0.0, 2.0]
    r = pl.amplification(peak)
    assert r[:3].tolist() == [1.2, 0.5, 0.0] and np.isnan(r[3]) and r[4] == np.inf
    none = np.zeros(4)
    assert not pl.Stability(peak, r, none, 0, False).string_stable  # 1.2 and inf
    ok = pl.amplification(np.array([5.0, 4.0, 4.0, 0.0, 0.0]))
    assert pl.Stability(peak, ok, none, 0, False).string_stable  # 0.8, 1, 0 and 0/0
    assert not pl.Stability(peak, ok, none, 1, False).string_stable  # a collision
    assert pl.Stability(peak, ok, none, 0, False).largest_ratio == 1.0


def test_a_nan_ends_its_own_platoon_as_a_failure_and_the_others_go_on():
    """NaN once a car is under 12 m/s: the brake gets there, the sine never does."""

    def rule(xs):
        a = follow(xs)
        return np.where(xs[:, -1, col(SPEED)] < 12.0, np.nan, a)

    warm, (brake, sine) = run(rule, ["brake", "sine"])
    assert not warm.problem
    assert brake.failed and not sine.failed
    assert np.all(brake.end[1:] == brake.failed_at)
    assert 0 < brake.time_s[brake.failed_at] < 5
    assert np.all(np.isnan(brake.speed_mps[1:, brake.failed_at + 1 :]))
    assert np.all(sine.end == len(sine.time_s) - 1)
    assert np.allclose(brake.speed_mps[0], pl.leader_speed("brake", brake.time_s))
    assert pl.verdict(warm, brake)[0] is False and pl.verdict(warm, sine)[0] is True


def test_a_warm_up_that_collides_gives_no_platoon():
    warm = pl.warm_up(Policy(Stub(lambda xs: np.full(len(xs), 1.0))), EGO_FRONT_M)
    assert warm.collided_s is not None and not warm.settled
    assert pl.verdict(warm, None) == (None, f"no platoon: {warm.problem}")


def test_the_window_fills_the_straight_roads_inputs():
    policy = Policy(Stub(follow))
    n, h = 3, policy.history
    given = {c: np.random.default_rng(0).normal(size=(n, h))
             for c in (SPEED, GAP, REL_SPEED, LEAD_ACCEL, "accel_long_mps2")}  # fmt: skip
    w = policy.window(given)
    assert w.shape == (n, h, len(INPUTS))
    for c, values in given.items():
        assert np.array_equal(w[:, :, col(c)], values)
    assert np.all(w[:, :, col("front_found")] == 1) and np.all(w[:, :, col("yaw_rate_rps")] == 0)
    assert np.all(w[:, :, col("num_v_labels")] == 10)
    with pytest.raises(KeyError, match="front_gap_m"):
        policy.window({c: v for c, v in given.items() if c != GAP})
