"""Waymo's camera model (feature_store/camera.py) against hand-computed geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from feature_store import camera, schema
from feature_store import store as fstore
from feature_store.catalog import connect
from feature_store.features import SegmentInputs
from pipelines.previews import make_preview

F, CU, CV, W, H = 1000.0, 960.0, 640.0, 1920, 1280
CAM_X, CAM_Z = 1.5, 2.0  # camera position in the vehicle frame, metres
# Waymo's real FRONT camera is close to this: k2 < 0, so the radial model folds back.
DISTORTED = [2083.0, 2083.0, 957.0, 650.0, 0.045, -0.34, 0.0007, -0.0002, 0.0]


def calibration(intrinsic=(F, F, CU, CV, 0, 0, 0, 0, 0), yaw_deg=0.0) -> camera.Calibrations:
    extrinsic = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    extrinsic[:2, :2] = [[c, -s], [s, c]]
    extrinsic[:3, 3] = [CAM_X, 0.0, CAM_Z]
    return camera.Calibrations(
        camera=np.array(["FRONT"], dtype=object),
        intrinsic=np.array([intrinsic], dtype=float),
        extrinsic=extrinsic[None],
        width=np.array([W]),
        height=np.array([H]),
    )


def project(center, size, heading=0.0, cal=None):
    boxes, visible = camera.project_boxes(
        np.array([center], float),
        np.array([size], float),
        np.array([heading]),
        cal or calibration(),
    )
    return boxes[0, 0], bool(visible[0, 0])


def test_box_on_the_optical_axis_by_hand():
    # A 4 x 2 x 1.5 m box 20 m ahead, below the camera: its near face (depth 20 - 2 - 1.5 =
    # 16.5 m) gives the sides and the bottom, the far top edge (depth 20.5 m) the top.
    box, visible = project((20.0, 0.0, 0.75), (4.0, 2.0, 1.5))
    near, far = 16.5, 20.5
    expected = [CU - F * 1.0 / near, CV + F * (CAM_Z - 1.5) / far,
                CU + F * 1.0 / near, CV + F * CAM_Z / near]  # fmt: skip
    assert visible
    np.testing.assert_allclose(box, expected, rtol=1e-12)


def test_heading_turns_the_box():
    # Turned by 90 degrees the box shows its 4 m side: 2 m either side of the axis, and its
    # near face is now at 20 - 1 - 1.5 = 17.5 m.
    box, _ = project((20.0, 0.0, 0.75), (4.0, 2.0, 1.5), heading=math.pi / 2)
    np.testing.assert_allclose([box[0], box[2]], [CU - F * 2.0 / 17.5, CU + F * 2.0 / 17.5])


def test_distortion_formula_by_hand():
    k1, k2, p1, p2, k3 = 0.05, -0.1, 0.001, -0.002, 0.01
    intrinsic = np.array([[F, 1.1 * F, CU, CV, k1, k2, p1, p2, k3]])
    point = np.array([[[10.0, -2.0, 1.0]]])  # camera frame: 2 m right, 1 m up, 10 m ahead
    u, v = 0.2, -0.1
    r2 = u * u + v * v
    d = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    ud = u * d + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = v * d + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    px = camera.project_to_pixels(point, intrinsic)
    np.testing.assert_allclose(px[0, 0], [F * ud + CU, 1.1 * F * vd + CV], rtol=1e-12)


def test_box_reaching_behind_the_camera_is_cut_at_the_near_plane():
    # A 20 m long box beside the car, 3-5 m to the left, from 10 m behind the camera to 10 m in
    # front: its part in front of the camera runs from the image's left edge to the near end
    # of its inner side (depth 10 m, y = 3 m), and down to the bottom edge.
    box, visible = project((CAM_X, 4.0, 0.75), (20.0, 2.0, 1.5))
    assert visible
    np.testing.assert_allclose(box, [0.0, CV + F * (CAM_Z - 1.5) / 10.0, CU - F * 0.3, H])


def test_boxes_behind_or_beside_the_view_are_dropped():
    for center in [(-20.0, 0.0, 0.75), (CAM_X + 5.0, 30.0, 0.75), (CAM_X + 20.0, -40.0, 0.75)]:
        box, visible = project(center, (4.0, 2.0, 1.5))
        assert not visible, center
        assert np.isnan(box).all()


def test_a_point_far_off_axis_does_not_fold_back_into_the_image():
    # 50 degrees left of a real-like FRONT camera: beyond its field of view, but the plain
    # polynomial maps it to u = 18 px, inside the image.
    a = math.radians(50.0)
    u = -math.tan(a)
    r2 = u * u
    naive_u = DISTORTED[0] * u * (1 + DISTORTED[4] * r2 + DISTORTED[5] * r2 * r2) + DISTORTED[2]
    assert 0 < naive_u < W
    center = (CAM_X + 20 * math.cos(a), 20 * math.sin(a), CAM_Z)
    _, visible = project(center, (4.6, 1.9, 1.5), cal=calibration(DISTORTED))
    assert not visible


def test_fold_radius():
    # 1 + 3 k1 s + 5 k2 s^2 = 0 for k1 = 0.045, k2 = -0.34
    k1, k2 = DISTORTED[4], DISTORTED[5]
    s = (3 * k1 + math.sqrt(9 * k1 * k1 + 20 * -k2)) / (10 * -k2)
    np.testing.assert_allclose(camera.fold_radius(np.array([DISTORTED])), [math.sqrt(s)])
    assert camera.fold_radius(np.array([[F, F, CU, CV, 0, 0, 0, 0, 0]]))[0] == math.inf
    assert camera.fold_radius(np.array([[F, F, CU, CV, 0.1, 0.01, 0, 0, 0]]))[0] == math.inf


def test_many_boxes_and_cameras_at_once_equal_one_at_a_time():
    rng = np.random.default_rng(0)
    n = 40
    centers = np.column_stack([rng.uniform(-30, 60, n), rng.uniform(-20, 20, n), np.ones(n)])
    sizes = np.column_stack([rng.uniform(0.5, 12, n), rng.uniform(0.5, 3, n), np.full(n, 1.6)])
    headings = rng.uniform(-math.pi, math.pi, n)
    cams = [calibration(DISTORTED, yaw) for yaw in (0.0, 45.0, -90.0)]
    rig = camera.Calibrations(
        camera=np.array(["FRONT", "FRONT_LEFT", "SIDE_RIGHT"], dtype=object),
        intrinsic=np.concatenate([c.intrinsic for c in cams]),
        extrinsic=np.concatenate([c.extrinsic for c in cams]),
        width=np.full(3, W),
        height=np.full(3, H),
    )
    boxes, visible = camera.project_boxes(centers, sizes, headings, rig)
    assert visible.sum() > 10 and (~visible).sum() > 10
    for c, cal in enumerate(cams):
        for i in range(n):
            box, vis = project(centers[i], sizes[i], headings[i], cal)
            assert vis == visible[c, i]
            np.testing.assert_array_equal(box, boxes[c, i])


@pytest.mark.parametrize("size", [(1920, 1280), (1920, 886), (480, 320), (160, 55), (100, 80)])
def test_preview_size_is_the_previews_own(size):
    w, h = size
    jpeg = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()
    _, pw, ph, w0, h0 = make_preview(jpeg, 224)
    assert (w0, h0) == (w, h)
    assert camera.preview_size(w, h, 224).tolist() == [pw, ph]


def test_to_preview_scales_each_axis():
    boxes = np.array([[0.0, 0.0, 1920.0, 886.0], [960.0, 100.0, 1000.0, 200.0]])
    out = camera.to_preview(boxes, np.array([1920, 1920]), np.array([886, 886]), 224)
    sx, sy = 224 / 1920, 103 / 886  # round(886 * 224 / 1920) = 103
    np.testing.assert_allclose(out, boxes * [sx, sy, sx, sy])


def test_rows_fit_the_schema_and_the_store(tmp_path):
    cal = calibration()
    inputs = SegmentInputs(
        timestamp_micros=np.array([100, 200], np.int64),
        pose=np.tile(np.eye(4), (2, 1, 1)),
        velocity_global=np.zeros((2, 3)),
        label_frame=np.array([0, 1, 1]),
        label_id=np.array(["a", "a", "behind"], dtype=object),
        label_type=np.array([1, 1, 2]),
        box_center=np.array([[20.0, 0, 0.75], [25.0, 0, 0.75], [-20.0, 0, 0.75]]),
        box_size=np.tile([4.0, 2.0, 1.5], (3, 1)),
        box_heading=np.zeros(3),
        label_speed=np.zeros((3, 3)),
        label_accel=np.zeros((3, 3)),
    )
    boxes = camera.camera_box_columns("seg", inputs, cal, 224)
    assert boxes["label_id"] == ["a", "a"]
    assert boxes["timestamp_micros"].tolist() == [100, 200]
    np.testing.assert_allclose(boxes["preview_x1"], boxes["x1"] * 224 / W)
    cals = camera.calibration_columns("seg", cal)
    store = str(tmp_path)
    for table, cols in [(schema.CAMERA_BOXES, boxes), (schema.CALIBRATIONS, cals)]:
        path = fstore.write_table(store, table, "seg", cols, {"split": "training"})
        assert pq.read_table(path).num_rows == len(cols["segment"])
    with connect(store) as con:
        row = con.execute("SELECT camera, f_u, extrinsic[4], width FROM calibrations").fetchall()
        assert row == [("FRONT", F, CAM_X, W)]
        got = con.execute(
            "SELECT frame_index, x0, y1 FROM camera_boxes ORDER BY frame_index"
        ).fetchall()
        assert [g[0] for g in got] == [0, 1]
        assert got[0][1] == pytest.approx(CU - F / 16.5)
