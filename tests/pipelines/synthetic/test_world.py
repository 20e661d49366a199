"""Tests of the synthetic world's simulation (world.py) and hidden policy (policy.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipelines.synthetic import policy
from pipelines.synthetic.scene import TYPE_CYCLIST, TYPE_VEHICLE, Segment
from pipelines.synthetic.world import (
    EGO_CENTER_AHEAD_M,
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    FRAME_DT_S,
    context_name,
    make_road,
    object_id,
    simulate_segment,
)

N_FRAMES = 120
# Seeds and scenarios that cover every lead behaviour, curves and lights. A scripted cut-in or
# cut-out waits for room in the target lane, so some seeds never see one: these do.
CASES = [
    (0, None),
    (3, "cut_in"),
    (2, "hard_brake"),
    (1, "cut_out"),
    (4, "stop_and_go"),
    (3, "slow_down"),
    (6, "light_change"),
    (7, "far_queue"),
]


@pytest.fixture(scope="module")
def segments() -> list[Segment]:
    return [simulate_segment(seed, N_FRAMES, scenario=scen) for seed, scen in CASES]


def _corners(center: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of an oriented footprint."""
    fwd = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-fwd[1], fwd[0]])
    return np.array(
        [
            center + sx * length / 2 * fwd + sy * width / 2 * left
            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))
        ]
    )


def _intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals."""
    for box in (a, b):
        for e in range(2):
            edge = box[e + 1] - box[e]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _ego_box(pose: np.ndarray) -> np.ndarray:
    heading = math.atan2(pose[1, 0], pose[0, 0])
    center = pose[:2, 3] + EGO_CENTER_AHEAD_M * np.array([math.cos(heading), math.sin(heading)])
    return _corners(center, heading, EGO_LENGTH_M, EGO_WIDTH_M)


def test_separating_axis_helper_detects_overlap() -> None:
    a = _corners(np.zeros(2), 0.0, 4.0, 2.0)
    assert _intersect(a, _corners(np.array([3.9, 0.0]), 0.3, 4.0, 2.0))
    assert not _intersect(a, _corners(np.array([4.5, 0.0]), 0.0, 4.0, 2.0))
    assert not _intersect(a, _corners(np.array([0.0, 2.1]), 0.0, 4.0, 2.0))


def test_roads_mix_straights_and_arcs_of_80_to_400_m() -> None:
    radii = []
    straight = 0.0
    headings = []
    for seed in range(6):
        road = make_road(np.random.default_rng(seed), 1500.0, 15.6, 2, 2, 3.6)
        k = np.abs(road.curvature_per_m)
        straight += np.mean(k < 1e-6)
        radii.append(1.0 / k.max())
        headings.append(road.heading_rad[0])
        step = np.diff(road.xy, axis=0)
        # Samples ~1 m apart; the heading is the direction of the centreline.
        np.testing.assert_allclose(np.hypot(*step.T), 1.0, atol=1e-3)
        direction = np.arctan2(step[:, 1], step[:, 0])
        dh = (direction - road.heading_rad[:-1] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(dh).max() < 0.01
    assert straight > 0.5  # at least some straight road on average in every segment
    assert min(radii) >= 80.0 - 1e-6 and max(radii) <= 400.0 * 1.5
    assert np.ptp(headings) > 1.0  # start headings vary


@pytest.mark.slow
def test_segment_shape_and_timestamps(segments: list[Segment]) -> None:
    for seg in segments:
        assert len(seg.frames) == N_FRAMES
        ts = np.array([f.timestamp_micros for f in seg.frames])
        dt = np.diff(ts)
        assert (dt > 95_000).all() and (dt < 105_000).all()
        assert len(set(dt.tolist())) > 1  # jitter
        assert seg.time_of_day in ("Day", "Dawn/Dusk", "Night")
        assert seg.weather in ("sunny", "rain")
        head, start, ms, end, ms2 = seg.context_name.split("_")
        assert len(head) == 19 and int(end) - int(start) == 20 and ms == ms2 and len(ms) == 3
        assert seg.road.n_lanes in (2, 3)
        for arr in (seg.truth.accel_long_mps2, seg.truth.speed_mps, seg.truth.curvature_per_m):
            assert arr.shape == (N_FRAMES,)


@pytest.mark.slow
def test_accelerations_within_8_mps2(segments: list[Segment]) -> None:
    for seg in segments:
        assert np.abs(seg.truth.accel_long_mps2).max() <= 8.0
        assert np.abs(seg.truth.accel_lat_mps2).max() <= 8.0
        for f in seg.frames:
            assert np.linalg.norm(f.ego_accel) <= 8.0
            for a in f.actors:
                assert np.linalg.norm(a.accel) <= 8.0, (seg.context_name, a.id)


@pytest.mark.slow
def test_no_two_vehicles_overlap(segments: list[Segment]) -> None:
    for seg in segments:
        for f in seg.frames:
            boxes = [_ego_box(f.ego_pose)]
            boxes += [
                _corners(a.center[:2], a.heading_rad, a.length_m, a.width_m)
                for a in f.actors
                if a.type in (TYPE_VEHICLE, TYPE_CYCLIST)
            ]
            centers = np.array([b.mean(axis=0) for b in boxes])
            dist = np.hypot(*(centers[:, None] - centers[None]).transpose(2, 0, 1))
            for i, j in zip(*np.nonzero(np.triu(dist < 14.0, 1)), strict=True):
                assert not _intersect(boxes[i], boxes[j]), (seg.context_name, f.timestamp_micros)


@pytest.mark.slow
def test_ego_velocity_matches_pose_motion(segments: list[Segment]) -> None:
    seg = segments[0]
    poses = np.array([f.ego_pose for f in seg.frames])
    ts = np.array([f.timestamp_micros for f in seg.frames]) / 1e6
    heading = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    center = poses[:, :2, 3] + EGO_CENTER_AHEAD_M * np.stack([np.cos(heading), np.sin(heading)], 1)
    vel = np.diff(center, axis=0) / np.diff(ts)[:, None]
    mean_v = 0.5 * (
        np.array([f.ego_velocity[:2] for f in seg.frames[1:]])
        + np.array([f.ego_velocity[:2] for f in seg.frames[:-1]])
    )
    np.testing.assert_allclose(vel, mean_v, atol=0.05)
    speed = np.hypot(*np.array([f.ego_velocity[:2] for f in seg.frames]).T)
    np.testing.assert_allclose(speed, seg.truth.speed_mps, atol=1e-9)
    # Longitudinal truth is the speed's backward difference (the paper's a_t).
    np.testing.assert_allclose(
        np.diff(seg.truth.speed_mps) / np.diff(ts), seg.truth.accel_long_mps2[1:], atol=1e-5
    )


@pytest.mark.slow
def test_lead_is_ahead_in_the_ego_lane(segments: list[Segment]) -> None:
    n_with_lead = 0
    for seg in segments:
        for f, lead in zip(seg.frames, seg.truth.lead_id, strict=True):
            if not lead:
                continue
            n_with_lead += 1
            (actor,) = [a for a in f.actors if a.id == lead]
            local = f.ego_pose[:3, :3].T @ (actor.center - f.ego_pose[:3, 3])
            assert local[0] > EGO_LENGTH_M / 2
            assert actor.type == TYPE_VEHICLE
        has = np.array([bool(x) for x in seg.truth.lead_id])
        offs = np.abs(seg.truth.lead_lane_offset_m[has])
        assert (offs < (EGO_WIDTH_M + 2.6) / 2 + 0.3).all()
        assert np.isnan(seg.truth.lead_gap_m[~has]).all()
    assert n_with_lead > 0.5 * len(segments) * N_FRAMES


@pytest.mark.slow
def test_cut_in_and_cut_out_change_the_lead(segments: list[Segment]) -> None:
    # A cut-in puts a new lead close in front; a cut-out reveals the car ahead of the lead.
    for seg in segments:
        t = seg.truth
        if t.scenario in ("cut_in", "cut_out"):
            new_close = [
                f
                for f in range(1, len(t.lead_id))
                if t.lead_id[f] and t.lead_id[f] != t.lead_id[f - 1] and t.lead_gap_m[f] < 45.0
            ]
            assert new_close, t.scenario


@pytest.mark.slow
def test_curved_roads_give_lateral_acceleration(segments: list[Segment]) -> None:
    curved = [s for s in segments if s.truth.on_curve.mean() > 0.3]
    assert curved
    for seg in curved:
        on = seg.truth.on_curve & (seg.truth.speed_mps > 3.0)
        expected = seg.truth.speed_mps**2 * seg.truth.curvature_per_m
        # Lateral acceleration follows the road's curvature (the ego keeps its lane).
        assert np.corrcoef(seg.truth.accel_lat_mps2[on], expected[on])[0, 1] > 0.9


def test_brake_lights_come_on_before_the_deceleration(segments) -> None:
    # The lead's brake lights are lit at the first frame of each braking manoeuvre; its
    # deceleration passes 1 m/s^2 only frames later.
    seg = segments[CASES.index((2, "hard_brake"))]
    assert seg.truth.scenario == "hard_brake"
    lead = next(x for x in seg.truth.lead_id if x)
    lit, decel = [], []
    for f in seg.frames:
        a = next((a for a in f.actors if a.id == lead), None)
        if a is not None:
            fwd = np.array([math.cos(a.heading_rad), math.sin(a.heading_rad), 0.0])
            lit.append(a.brake_light)
            decel.append(float(a.accel @ fwd) < -1.0)
    lit, decel = np.array(lit), np.array(decel)
    assert decel.any()
    first_decel = int(np.argmax(decel))
    first_lit = int(np.argmax(lit[: first_decel + 1]))
    assert lit[first_lit] and first_decel - first_lit >= 1


@pytest.mark.slow
def test_red_light_stops_the_car_before_the_line() -> None:
    # Actuated reds are short (1.5-4 s), so the car often reaches the line as it turns green.
    # Within a metre of the line at red it is stopping at a crawl: a red is never run (the
    # distance to a line already passed is no longer in the truth, so speed is the check).
    stopped_at_red = 0
    for seed in range(6):
        for scenario in ("free", "light_change"):
            t = simulate_segment(seed, 199, scenario=scenario).truth
            red = np.array([s == "red" for s in t.light_state_ahead])
            at_line = red & (t.light_distance_m < 1.0)
            assert (t.speed_mps[at_line] < 2.0).all(), (seed, scenario)
            stopped = red & (t.speed_mps < 0.5)
            stopped_at_red += stopped.sum()
            assert (t.light_distance_m[stopped] >= -0.5).all()
            assert (t.light_distance_m[red] <= policy.LIGHT_RANGE_M).all()
    assert stopped_at_red > 0


def test_same_seed_same_segment_other_seed_other_segment() -> None:
    a = simulate_segment([7, 1, 0, 0], 30)
    b = simulate_segment([7, 1, 0, 0], 30)
    c = simulate_segment([7, 1, 0, 1], 30)
    assert a.context_name == b.context_name != c.context_name
    assert [len(f.actors) for f in a.frames] == [len(f.actors) for f in b.frames]
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.ego_pose, fb.ego_pose)
        assert [x.id for x in fa.actors] == [x.id for x in fb.actors]
    np.testing.assert_array_equal(a.truth.accel_long_mps2, b.truth.accel_long_mps2)


def test_ids_look_like_waymo_and_context_names_are_distinct() -> None:
    rng = np.random.default_rng(0)
    ids = {object_id(rng) for _ in range(200)}
    assert len(ids) == 200 and all(len(i) == 22 for i in ids)
    names = {context_name(rng) for _ in range(50)}
    assert len(names) == 50


def test_pedal_lags_and_lights_lead() -> None:
    a = np.zeros(1)
    lit = np.zeros(1, dtype=bool)
    cmd = np.array([-5.0])
    lit = policy.brake_light_step(lit, cmd, np.array([10.0]))
    a = policy.pedal_step(a, cmd, FRAME_DT_S, np.array([0.3]), np.array([6.0]))
    assert lit[0] and -1.0 < a[0] < 0.0  # lights at once, deceleration building up
    for _ in range(10):
        a = policy.pedal_step(a, cmd, FRAME_DT_S, np.array([0.3]), np.array([6.0]))
    assert a[0] == pytest.approx(-5.0, abs=0.3)


def test_policy_brakes_earlier_when_the_lead_brake_lights_are_on() -> None:
    p = policy.sample_ego_params(np.random.default_rng(0), 15.0)

    def command(**seen) -> float:
        return policy.ego_command(p, 12.0, 99.0, policy.Seen(**seen), 0.0)

    dark = command(lead_gap_m=25.0, lead_speed_mps=12.0)
    lit = command(lead_gap_m=25.0, lead_speed_mps=12.0, lead_brake_light=True)
    assert lit < dark - 0.2
    far = command(lead_gap_m=500.0, lead_speed_mps=0.0)
    assert far == command()  # beyond the perception range a lead does not matter
    assert command(stop_line_gap_m=30.0) < -1.0
