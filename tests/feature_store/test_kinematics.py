"""Time handling and kinematics: real dt, a_0 = 0, duplicates, gaps, yaw rate, curvature."""

import numpy as np
import pytest

from feature_store import geometry as g
from feature_store import kinematics as k


def test_constant_acceleration_recovered_with_jittered_dt():
    rng = np.random.default_rng(0)
    dt_micros = rng.integers(90_000, 110_001, size=20)  # 0.1 s +- 10 ms, never a gap
    t = np.concatenate([[1_000_000], 1_000_000 + np.cumsum(dt_micros)]).astype(np.int64)
    ts = (t - t[0]) * 1e-6
    a_true = np.array([0.8, -1.5, 0.1])
    v = np.array([10.0, 2.0, 0.0]) + ts[:, None] * a_true
    a = k.acceleration_from_velocity(t, v)
    np.testing.assert_allclose(a[0], 0.0)  # the paper's a_0 = 0
    np.testing.assert_allclose(a[1:], np.broadcast_to(a_true, (20, 3)), atol=1e-9)
    # A nominal dt would get it wrong: the real dt is what recovers the acceleration.
    assert not np.allclose(np.diff(v, axis=0) / 0.1, a_true, atol=1e-3)


def test_dt_seconds_and_sorting():
    t = np.array([5_000_000, 5_100_000, 5_250_000], dtype=np.int64)
    np.testing.assert_allclose(k.dt_seconds(t), [0.0, 0.1, 0.15])
    with pytest.raises(ValueError):
        k.dt_seconds(np.array([0, 200_000, 100_000]))


def test_duplicate_timestamp_is_flagged_and_finite():
    t = np.array([0, 100_000, 100_000, 200_000], dtype=np.int64)
    v = np.array([0.0, 1.0, 2.0, 3.0])
    a = k.acceleration_from_velocity(t, v)
    np.testing.assert_array_equal(k.duplicate_timestamp(t), [False, False, True, False])
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(a, [0.0, 10.0, 0.0, 10.0])
    np.testing.assert_array_equal(k.run_start(t), [True, False, True, False])
    np.testing.assert_array_equal(k.run_index(t), [0, 0, 1, 1])


def test_time_gap_starts_a_new_run_with_zero_acceleration():
    t = np.array([0, 100_000, 250_000, 400_001, 500_001], dtype=np.int64)  # 0.15 s: no gap
    v = np.array([[0.0], [1.0], [2.5], [5.0], [6.0]])
    np.testing.assert_array_equal(k.time_gap(t), [False, False, False, True, False])
    a = k.acceleration_from_velocity(t, v)
    np.testing.assert_allclose(a[:, 0], [0.0, 10.0, 10.0, 0.0, 10.0])
    np.testing.assert_array_equal(k.run_index(t), [0, 0, 0, 1, 1])
    # A looser threshold keeps the run.
    np.testing.assert_array_equal(k.time_gap(t, gap_factor=2.0), [False] * 5)


def test_yaw_rate_from_pose_wraps_and_fills_frame_0():
    t = np.array([0, 100_000, 200_000, 200_000, 300_000], dtype=np.int64)
    yaw = np.array([0.0, 0.1, 0.25, 0.25, 0.35])
    rate = k.yaw_rate_from_pose(t, g.pose_from_yaw(yaw))
    # Frame 0 takes frame 1's rate; the duplicate takes the one before it.
    np.testing.assert_allclose(rate, [1.0, 1.0, 1.5, 1.5, 1.0], atol=1e-9)
    across_pi = k.yaw_rate_from_pose(np.array([0, 100_000]), g.pose_from_yaw(np.array([3.1, -3.1])))
    np.testing.assert_allclose(across_pi, [2 * np.pi - 6.2] * 2 / np.float64(0.1), atol=1e-9)


def test_resolve_yaw_rate_prefers_given_values():
    t = np.array([0, 100_000, 200_000], dtype=np.int64)
    pose = g.pose_from_yaw(np.array([0.0, 0.05, 0.1]))
    np.testing.assert_allclose(
        k.resolve_yaw_rate(t, pose, np.array([0.2, np.nan, 0.3])), [0.2, 0.5, 0.3], atol=1e-9
    )
    np.testing.assert_allclose(k.resolve_yaw_rate(t, pose, None), [0.5, 0.5, 0.5], atol=1e-9)


def test_path_curvature_guards_low_speed_and_clamps():
    kappa = k.path_curvature(
        np.array([10.0, 0.5, -5.0, 2.0, 20.0]), np.array([0.1, 0.3, 0.2, 1.0, -0.4])
    )
    np.testing.assert_allclose(kappa, [0.01, 0.0, 0.0, 0.1, -0.02])


def test_velocity_from_pose_over_the_real_dt_fills_frame_0_and_duplicates():
    t = np.array([0, 100_000, 100_000, 300_000])
    pose = np.tile(np.eye(4), (4, 1, 1))
    pose[:, 0, 3] = [0.0, 1.0, 1.0, 2.0]
    v = k.velocity_from_pose(t, pose)
    np.testing.assert_allclose(v[:, 0], [10.0, 10.0, 10.0, 5.0])  # 1 m in 0.1 s, 1 m in 0.2 s
    np.testing.assert_allclose(v[:, 1:], 0.0)
    assert np.isnan(k.velocity_from_pose(np.array([0]), pose[:1])).all()
