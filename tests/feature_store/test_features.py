"""The segment-level composition on a 3-frame hand example: the paper's 12 and the corrected."""

import numpy as np
import pytest

from feature_store import features as F
from feature_store.geometry import pose_from_yaw

CAR = [4.0, 2.0, 1.5]


def three_frames(yaw_rate=None):
    """A car heading north (yaw 90 deg) speeding up; vehicle A ahead in frames 0 and 1.

    Frame 0: A at (20, 0) moving 8 m/s forward; B in the next lane; a pedestrian ahead.
    Frame 1: A at (19, 0.5), speed (9, 1, 0.5). Frame 2: only a pedestrian.
    """
    t = np.array([0, 100_000, 200_000], dtype=np.int64)
    pose = pose_from_yaw(np.full(3, np.pi / 2), [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.1, 0.0]])
    velocity = np.array([[0.0, 10.0, 0.0], [0.0, 11.0, 0.0], [0.0, 12.5, 0.0]])
    return F.SegmentInputs(
        timestamp_micros=t,
        pose=pose,
        velocity_global=velocity,
        label_frame=np.array([0, 0, 0, 1, 2]),
        label_id=np.array(["A", "B", "ped", "A", "ped"], dtype=object),
        label_type=np.array([1, 1, 2, 1, 2]),
        box_center=np.array(
            [[20.0, 0.0, 0.0], [10.0, 5.0, 0.0], [5.0, 0.0, 0.0], [19.0, 0.5, 0.0], [5.0, 0, 0]]
        ),
        box_size=np.array([CAR, CAR, [0.5, 0.5, 1.8], CAR, [0.5, 0.5, 1.8]]),
        box_heading=np.zeros(5),
        label_speed=np.array(
            [[8.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 0, 0], [9.0, 1.0, 0.5], [1.0, 0, 0]]
        ),
        label_accel=np.array(
            [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0, 0], [0.5, 0.2, 0.0], [0.0, 0, 0]]
        ),
        yaw_rate=yaw_rate,
    )


def test_paper_12_features_by_hand():
    out = F.paper_features(three_frames())
    assert set(F.PAPER_FEATURES) <= set(out)
    np.testing.assert_allclose(out["vx"], [0, 0, 0])
    np.testing.assert_allclose(out["vy"], [10, 11, 12.5])
    np.testing.assert_allclose(out["dx"], [20, 19, 0])
    np.testing.assert_allclose(out["dy"], [0, 0.5, 0])
    # Frame 0: R(90) (8, 0, 0) = (0, 8, 0), minus own (0, 10, 0). Frame 1: R(90) (9, 1, 0.5) =
    # (-1, 9, 0.5), minus (0, 11, 0). Frame 2: no front car, 0.
    np.testing.assert_allclose(out["vfx"], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(out["vfy"], [-2, -2, 0], atol=1e-12)
    np.testing.assert_allclose(out["vfz"], [0, 0.5, 0], atol=1e-12)
    # (vf_1 - vf_0) / 0.1 s; a_0 = 0; 0 where no front car.
    np.testing.assert_allclose(out["afx"], [0, -10, 0], atol=1e-9)
    np.testing.assert_allclose(out["afy"], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(out["afz"], [0, 5, 0], atol=1e-9)
    np.testing.assert_array_equal(out["num_v_labels"], [2, 1, 0])
    np.testing.assert_array_equal(out["paper_front_found"], [True, True, False])
    assert list(out["paper_front_id"]) == ["A", "A", ""]


def test_kinematics_in_both_frames():
    k = F.kinematic_columns(three_frames())
    np.testing.assert_allclose(k["dt_s"], [0, 0.1, 0.1])
    np.testing.assert_allclose(k["ay"], [0, 10, 15], atol=1e-9)  # global, the paper's target
    np.testing.assert_allclose(k["ax"], [0, 0, 0], atol=1e-9)
    # Heading north: global +y is forward.
    np.testing.assert_allclose(k["speed_long_mps"], [10, 11, 12.5], atol=1e-12)
    np.testing.assert_allclose(k["speed_lat_mps"], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(k["accel_long_mps2"], [0, 10, 15], atol=1e-9)
    np.testing.assert_allclose(k["accel_lat_mps2"], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(k["yaw_rate_rps"], [0, 0, 0], atol=1e-12)
    np.testing.assert_array_equal(k["time_gap"] | k["duplicate_timestamp"], [False] * 3)


def test_corrected_features_by_hand():
    out = F.corrected_features(three_frames())
    np.testing.assert_array_equal(out["front_found"], [True, True, False])
    assert list(out["front_id"]) == ["A", "A", ""]
    np.testing.assert_allclose(out["front_dx_m"], [20, 19, 0])
    np.testing.assert_allclose(out["front_gap_m"], [18, 17, 0])  # centre minus half length
    np.testing.assert_allclose(out["front_rel_speed_long_mps"], [-2, -2, 0], atol=1e-12)
    np.testing.assert_allclose(out["front_rel_speed_lat_mps"], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(out["front_accel_long_mps2"], [1, 0.5, 0])
    np.testing.assert_allclose(out["front_rel_accel_long_mps2"], [1, -9.5, 0], atol=1e-9)
    offset = F.corrected_features(three_frames(), F.FeatureParams(ego_front_offset_m=3.0))
    np.testing.assert_allclose(offset["front_gap_m"], [15, 14, 0])


def test_segment_features_on_a_curve_uses_the_yaw_rate():
    # 10 m/s with w_z = 0.1 rad/s: radius 100 m. A car 40 m along the arc in the own lane.
    phi = 0.4
    base = three_frames(yaw_rate=np.array([0.1, np.nan, 0.1]))
    center = base.box_center.copy()
    center[0] = [100 * np.sin(phi), 100 * (1 - np.cos(phi)), 0.0]
    heading = base.box_heading.copy()
    heading[0] = phi
    inputs = F.SegmentInputs(**{**vars(base), "box_center": center, "box_heading": heading})
    out = F.segment_features(inputs)
    np.testing.assert_allclose(out["path_curvature_per_m"][[0, 2]], [0.01, 0.1 / 12.5])
    assert out["front_found"][0] and out["front_id"][0] == "A"
    assert not out["paper_front_found"][0]
    for name, col in out.items():
        assert col.shape == (3,), name
        if col.dtype.kind == "f":
            assert np.all(np.isfinite(col)), name


def test_duplicate_timestamp_gives_finite_flagged_rows():
    base = three_frames()
    t = np.array([0, 100_000, 100_000], dtype=np.int64)
    out = F.segment_features(F.SegmentInputs(**{**vars(base), "timestamp_micros": t}))
    np.testing.assert_array_equal(out["duplicate_timestamp"], [False, False, True])
    np.testing.assert_array_equal(out["run_index"], [0, 0, 1])
    np.testing.assert_allclose(out["ay"], [0, 10, 0], atol=1e-9)
    assert all(np.all(np.isfinite(c)) for c in out.values() if c.dtype.kind == "f")


def test_inputs_are_validated():
    base = three_frames()
    with pytest.raises(ValueError, match="box_size"):
        F.SegmentInputs(**{**vars(base), "box_size": np.zeros((4, 3))})
    with pytest.raises(ValueError, match="label_frame"):
        F.SegmentInputs(**{**vars(base), "label_frame": np.array([0, 0, 0, 1, 3])})
