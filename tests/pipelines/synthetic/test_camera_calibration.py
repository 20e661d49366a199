"""The synthetic world's stored calibrations describe the cameras its renderer really uses.

A car's pixels are found by rendering the frame with and without it; its label, projected with
the calibration the world writes into every Frame (feature_store/camera.py's camera model),
must land on them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from feature_store import camera
from pipelines.synthetic.cameras import CAMERA_YAW_RAD, camera_rig
from pipelines.synthetic.labels import LabelNoise, camera_calibration, frame_labels, segment_frames
from pipelines.synthetic.render import render_arrays
from pipelines.synthetic.scene import TYPE_VEHICLE, Actor, Road, SceneFrame
from pipelines.synthetic.world import simulate_segment
from pipelines.waymo.calibration import calibrations_from_messages, segment_calibrations
from pipelines.waymo.records import frames_to_records

WIDTH = 480


def pixels_of(with_it: np.ndarray, without: np.ndarray) -> np.ndarray:
    """The mask (H, W) of pixels an object changed."""
    return np.abs(with_it.astype(int) - without.astype(int)).max(axis=2) > 0


def assert_box_on_pixels(box: np.ndarray, mask: np.ndarray, what: str) -> None:
    """The projected box (x0, y0, x1, y1; pixel edges) fits the bounds of the object's pixels:
    each edge within 2 px (rasterising, and lamps stand 2 cm proud of the faces), but the top may
    lie up to 3.5 px above the drawn roof (a car's cabin is narrower than its box)."""
    ys, xs = np.nonzero(mask)
    assert len(xs) > 50, f"{what}: object not rendered"
    # Pixel i covers [i - 0.5, i + 0.5] in the renderer's coordinates (OpenCV's pixel centres).
    drawn = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
    off = drawn - box
    ok = (np.abs(off[[0, 2, 3]]) <= 2.0).all() and -2.0 <= off[1] <= 3.5
    assert ok, f"{what}: projected {box.round(1)}, rendered {drawn}"


def straight_road() -> Road:
    s = np.arange(0.0, 800.0, 1.0)
    xy = np.stack([s - 300.0, np.zeros_like(s)], axis=1)
    return Road(xy, np.zeros_like(s), s, np.zeros_like(s), 3.7, 2, 2)


@pytest.mark.parametrize("name", list(CAMERA_YAW_RAD))
@pytest.mark.parametrize("heading_rad", [0.0, 1.0])
def test_a_lone_car_lands_in_its_box_in_every_camera(name, heading_rad):
    rig = camera_rig(WIDTH, "all")
    ego = np.eye(4)  # a turned, moved car: the label is in its vehicle frame
    yaw = 0.4
    ego[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    ego[:3, 3] = [10.0, -3.0, 0.0]
    bearing = yaw + CAMERA_YAW_RAD[name] + 0.1
    center = ego[:3, 3] + [14.0 * math.cos(bearing), 14.0 * math.sin(bearing), 0.75]
    car = Actor("car", TYPE_VEHICLE, center, 4.6, 1.9, 1.5, yaw + heading_rad, np.zeros(3),
                np.zeros(3), color_bgr=(40, 140, 200))  # fmt: skip
    scene = SceneFrame(0, ego, np.zeros(3), np.zeros(3), 0.0, [car])
    road = straight_road()
    shown = render_arrays(scene, road, rig, "Day", "sunny")
    empty = render_arrays(replace(scene, actors=[]), road, rig, "Day", "sunny")
    (label,) = frame_labels(scene, rig, np.random.default_rng(0), LabelNoise.none(), {})
    cal, problems = calibrations_from_messages([camera_calibration(c) for c in rig])
    assert problems == []
    b = label.box
    boxes, visible = camera.project_boxes(
        [[b.center_x, b.center_y, b.center_z]], [[b.length, b.width, b.height]], [b.heading], cal
    )
    i = list(cal.camera).index(name)
    assert visible[i, 0]
    assert_box_on_pixels(boxes[i, 0], pixels_of(shown[name], empty[name]), name)
    for j, other in enumerate(cal.camera):  # where it is not drawn, it has no box
        if not pixels_of(shown[other], empty[other]).any():
            assert not visible[j, 0], other


@pytest.mark.parametrize("scenario", ["cruise", "cut_out"])
def test_the_truths_lead_car_lands_in_its_stored_box(scenario):
    """Through the files' own path: Frames as the writer makes them (calibrations in the
    context, labels), read back as the ETL does, projected; the lead is the truth's."""
    segment = simulate_segment(11, 30, scenario=scenario, time_of_day="Day")
    rig = camera_rig(WIDTH, "FRONT")
    frames = list(segment_frames(segment, rig, lambda *a: {"FRONT": b""}, noise=LabelNoise.none()))
    cal, _ = segment_calibrations(frames)
    records = frames_to_records(segment.context_name, list(enumerate(frames)))
    rows = camera.camera_box_columns(segment.context_name, records.inputs, cal, 224)
    lead_ids = segment.truth.lead_id
    checked = 0
    for fi in (0, 15, 29):
        lead = lead_ids[fi]
        if not lead:
            continue
        scene = segment.frames[fi]
        others = replace(scene, actors=[a for a in scene.actors if a.id != lead])
        shown = render_arrays(scene, segment.road, rig, segment.time_of_day, segment.weather)
        empty = render_arrays(others, segment.road, rig, segment.time_of_day, segment.weather)
        (row,) = [
            k
            for k, (f, lid) in enumerate(zip(rows["frame_index"], rows["label_id"], strict=True))
            if f == fi and lid == lead
        ]
        box = np.array([rows[c][row] for c in ("x0", "y0", "x1", "y1")])
        assert_box_on_pixels(box, pixels_of(shown["FRONT"], empty["FRONT"]), f"frame {fi}")
        checked += 1
    assert checked == 3
