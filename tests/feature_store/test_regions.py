"""The regions' geometry (feature_store/regions.py) against the synthetic world's truth: the
renderer's own pixels of the lead car and its own projection of the traffic lights."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

from feature_store import regions
from feature_store.camera import Calibrations, box_corners, project_boxes
from pipelines.synthetic.cameras import camera_spec
from pipelines.synthetic.render import project_to_image, render_arrays
from pipelines.synthetic.scene import TYPE_VEHICLE
from pipelines.synthetic.world import simulate_segment

WIDTH = 480  # the camera world's FRONT images (drivecast synth --image-width 480)


def front_calibration(width: int = WIDTH) -> tuple[Calibrations, object]:
    spec = camera_spec("FRONT", width)
    cal = Calibrations(
        camera=np.array(["FRONT"], dtype=object),
        intrinsic=np.array([spec.intrinsic]),
        extrinsic=spec.extrinsic[None],
        width=np.array([spec.width]),
        height=np.array([spec.height]),
    )
    return cal, spec


def to_vehicle(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Global points ``(N, 3)`` in the vehicle frame of the car at ``pose``."""
    p = np.c_[np.asarray(points, float).reshape(-1, 3), np.ones(len(points))]
    return (np.linalg.inv(pose) @ p.T).T[:, :3]


def test_fit_box_keeps_the_aspect_the_centre_and_the_image():
    boxes = np.array([[100.0, 100.0, 120.0, 140.0], [0.0, 0.0, 10.0, 10.0], [np.nan] * 4,
                      [-50.0, 10.0, 600.0, 300.0]])  # fmt: skip
    out = regions.fit_box(boxes, 1.0, 0.15, 480, 320)
    w, h = out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]
    assert np.allclose(w[:2], h[:2], atol=1)
    assert w[0] == pytest.approx(40 * 1.3, abs=1)  # the longer side, padded 15 % each side
    assert (out[0, 0] + out[0, 2]) / 2 == pytest.approx(110, abs=1)  # centred on the box
    assert np.all(out[[0, 1, 3], :2] >= 0) and np.all(out[[0, 1, 3], 2] <= 480)
    assert np.all(out[[0, 1, 3], 3] <= 320)
    assert out[1, 0] == 0 and out[1, 1] == 0  # shifted into the image, not cut
    assert np.isnan(out[2]).all()
    assert out[3].tolist() == [115.0, 0.0, 435.0, 320.0]  # larger than the image: shrunk
    assert np.all(out[[0, 1, 3]] == np.round(out[[0, 1, 3]]))


def test_a_frame_without_a_front_car_in_the_camera_has_no_lead_box():
    front = np.array(["a", "", "b", "c"], dtype=object)
    # frame 0 has a's box, frame 1 none (no front car), frame 2 only another car's box, frame 3
    # c's; the row of frame 1 belongs to a car that is not the front car
    rows_frame = np.array([0, 1, 2, 3])
    rows_label = np.array(["a", "x", "x", "c"], dtype=object)
    boxes = np.array([[10, 10, 20, 20], [5, 5, 8, 8], [30, 30, 40, 40], [50, 60, 70, 90]], float)
    out = regions.lead_boxes(front, rows_frame, rows_label, boxes, 480, 320)
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all()
    assert not np.isnan(out[[0, 3]]).any()
    assert out[3, 0] <= 50 and out[3, 2] >= 70 and out[3, 1] <= 60 and out[3, 3] >= 90


@pytest.mark.parametrize("seed", [3, 8])
def test_the_lead_crop_holds_the_rendered_lead_car(seed):
    """Rendered with and without the lead, the pixels that differ (the lead car, its lamps,
    its shadow) all lie in the crop, and they fill a good part of it (not background)."""
    cal, spec = front_calibration()
    seg = simulate_segment(seed, 120, scenario="stop_and_go")
    frames = [f for f in range(0, 120, 23) if seg.truth.lead_id[f]]
    assert len(frames) >= 4
    for f in frames:
        frame, lead = seg.frames[f], seg.truth.lead_id[f]
        car = next(a for a in frame.actors if a.id == lead)
        yaw = np.arctan2(frame.ego_pose[1, 0], frame.ego_pose[0, 0])
        center = to_vehicle(frame.ego_pose, car.center[None])
        size = np.array([[car.length_m, car.width_m, car.height_m]])
        boxes, visible = project_boxes(center, size, np.array([car.heading_rad - yaw]), cal)
        assert visible[0, 0]
        ids = np.array([lead], dtype=object)
        crop = regions.lead_boxes(ids, [0], ids, boxes[0], spec.width, spec.height)[0]
        with_car = render_arrays(frame, seg.road, [spec], seg.time_of_day, seg.weather)
        without = dataclasses.replace(frame, actors=[a for a in frame.actors if a.id != lead])
        bare = render_arrays(without, seg.road, [spec], seg.time_of_day, seg.weather)
        car_px = np.any(with_car["FRONT"] != bare["FRONT"], axis=2)
        x0, y0, x1, y1 = crop.astype(int)
        inside = car_px[y0:y1, x0:x1]
        assert car_px.sum() > 100
        assert inside.sum() == car_px.sum(), f"frame {f}: car pixels outside the crop"
        assert inside.mean() > 0.3, f"frame {f}: the crop is mostly background"
        assert (x1 - x0) == pytest.approx(y1 - y0, abs=1)


def test_the_ahead_band_holds_the_light_at_every_distance_of_its_range():
    """Every signal head 60-160 m out within the band's margin of the car's path (its
    curvature from the truth), projected by the renderer (not feature_store.camera), lies in
    the band, at every 10 m of the range; and so do nearly all the heads 60-160 m out, the
    rest where the road bends away from the car's present path."""
    cal, spec = front_calibration()
    band = regions.AHEAD.band
    hits, misses, near_path, total = [], 0, 0, 0
    for seed in range(4):
        seg = simulate_segment(seed, 199, scenario="light_change")
        bands = regions.band_boxes(regions.AHEAD, seg.truth.curvature_per_m, cal)
        for f, frame in enumerate(seg.frames):
            heads = np.array([light.position for light in frame.lights]).reshape(-1, 3)
            local = to_vehicle(frame.ego_pose, heads)
            uv, _ = project_to_image(spec, frame.ego_pose, heads)
            x0, y0, x1, y1 = bands[f]
            for (x, y, _), (u, v) in zip(local, uv, strict=True):
                if not band.s_m[0] <= x <= band.s_m[1]:
                    continue
                inside = x0 <= u <= x1 and y0 <= v <= y1
                total += 1
                off_path = abs(y - 0.5 * seg.truth.curvature_per_m[f] * x * x)
                if off_path <= band.d_m[1] - 1.0:
                    near_path += 1
                    assert inside, f"seed {seed} frame {f}: a head {x:.0f} m out is not in it"
                    hits.append(x)
                misses += not inside
    assert near_path > 1000
    counts, _ = np.histogram(hits, bins=10, range=band.s_m)
    assert counts.min() >= 20, counts
    assert misses / total < 0.05, (misses, total)


def test_the_ahead_band_follows_the_path_and_has_the_crop_aspect():
    cal, _ = front_calibration()
    bends = np.array([0.0, 0.004, -0.004])
    straight, left, right = regions.band_boxes(regions.AHEAD, bends, cal)
    centre = lambda b: (b[0] + b[2]) / 2  # noqa: E731
    assert centre(left) < centre(straight) < centre(right)  # a left bend is left in the image
    for b in (straight, left, right):
        assert (b[2] - b[0]) / (b[3] - b[1]) == pytest.approx(regions.AHEAD.aspect, rel=0.02)
        horizon = cal.intrinsic[0, 3]  # c_v: the horizon of a level camera
        assert b[1] < horizon < b[3]
    # a camera looking away from the path sees none of it
    back = dataclasses.replace(cal, extrinsic=cal.extrinsic @ np.diag([-1.0, -1.0, 1.0, 1.0]))
    assert np.isnan(regions.band_boxes(regions.AHEAD, np.array([0.0]), back)).all()


@pytest.mark.parametrize("seed", [1, 2])
def test_the_next_lane_regions_hold_the_rendered_cars_beside_the_path(seed):
    """Rendered with and without each vehicle whose footprint lies 10-40 m out in a next
    lane's band (a cut-in scenario's merging car among them), the pixels that differ lie in
    that lane's region: the car, and its indicator lamps when they blink."""
    cal, spec = front_calibration()
    seg = simulate_segment(seed, 120, scenario="cut_in")
    checked = Counter()
    for f in range(0, 120, 6):
        frame = seg.frames[f]
        boxes = {r.name: regions.band_boxes(r, seg.truth.curvature_per_m[f : f + 1], cal)[0]
                 for r in (regions.NEXT_LEFT, regions.NEXT_RIGHT)}  # fmt: skip
        full = None
        for car in frame.actors:
            if car.type != TYPE_VEHICLE:
                continue
            corners = box_corners(car.center[None], [[car.length_m, car.width_m, car.height_m]],
                                  np.array([car.heading_rad]))[0]  # fmt: skip
            local = to_vehicle(frame.ego_pose, corners)
            k = seg.truth.curvature_per_m[f]
            off = local[:, 1] - 0.5 * k * local[:, 0] ** 2  # from the path, to its left
            for region in (regions.NEXT_LEFT, regions.NEXT_RIGHT):
                b = region.band
                if not (np.all((local[:, 0] >= b.s_m[0]) & (local[:, 0] <= b.s_m[1]))
                        and np.all((off >= b.d_m[0]) & (off <= b.d_m[1]))
                        and np.all(local[:, 2] <= b.z_m[1])):  # fmt: skip
                    continue
                if full is None:
                    full = render_arrays(frame, seg.road, [spec], seg.time_of_day, seg.weather)
                rest = dataclasses.replace(frame, actors=[a for a in frame.actors if a is not car])
                bare = render_arrays(rest, seg.road, [spec], seg.time_of_day, seg.weather)
                car_px = np.any(full["FRONT"] != bare["FRONT"], axis=2)
                # what the car hides of cars behind it also changes: count only its own box
                uv, _ = project_to_image(spec, frame.ego_pose, corners)
                u0, v0 = np.floor(uv.min(axis=0)).astype(int)
                u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
                own = np.zeros_like(car_px)
                own[max(v0, 0) : v1 + 1, max(u0, 0) : u1 + 1] = True
                car_px &= own
                x0, y0, x1, y1 = boxes[region.name].astype(int)
                assert car_px.sum() > 30
                assert car_px[y0:y1, x0:x1].sum() == car_px.sum(), (f, region.name, car.id)
                checked[region.name] += 1
    assert sum(checked.values()) >= 3, checked


def test_region_boxes_read_the_stores_columns():
    cal, _ = front_calibration()
    from feature_store.camera import calibration_columns

    cals = calibration_columns("s", cal)
    frames = {"front_id": ["a", ""], "path_curvature_per_m": [0.0, 0.0]}
    edges = {"x0": [10.0, 1.0], "y0": [10.0, 1.0], "x1": [20.0, 2.0], "y1": [30.0, 2.0]}
    boxes = {"camera": ["FRONT", "FRONT_LEFT"], "frame_index": [0, 1], "label_id": ["a", "a"]}
    boxes.update(edges)
    out = regions.region_boxes("FRONT", ("lead", "ahead"), frames, boxes, cals)
    assert not np.isnan(out["lead"][0]).any() and np.isnan(out["lead"][1]).all()
    assert np.allclose(out["ahead"], regions.band_boxes(regions.AHEAD, np.zeros(2), cal))
    none = regions.region_boxes("SIDE_LEFT", ("lead",), frames, boxes, cals)
    assert np.isnan(none["lead"]).all()
    with pytest.raises(ValueError, match="unknown region"):
        regions.region_boxes("FRONT", ("lanes",), frames, boxes, cals)


def test_a_frame_without_a_curvature_has_no_band():
    cal, _ = front_calibration()
    out = regions.band_boxes(regions.NEXT_LEFT, np.array([np.nan, 0.0]), cal)
    assert np.isnan(out[0]).all() and not np.isnan(out[1]).any()
