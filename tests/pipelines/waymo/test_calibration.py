"""Camera calibrations and camera boxes from Waymo Frames, against Waymo's own projections.

Real frames carry ``projected_lidar_labels``: Waymo's projection of every laser label into
every camera it is visible in, as 2D boxes in full-image pixels (``center_x``, ``center_y``,
``length`` along image x, ``width`` along image y; id ``<laser id>_<CAMERA>``). No real frame is
here, so one is built from the format facts (docs/waymo-format.md): a five-camera rig with
real-like intrinsics, distortion and slightly tilted extrinsics, labels all around the car, and
projections made by a separate, loop-based implementation of the documented camera model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from feature_store import camera
from pipelines.waymo.calibration import calibrations_from_messages, segment_calibrations
from pipelines.waymo.protos import drivecast_waymo_pb2 as pb
from pipelines.waymo.records import frames_to_records

# name: (enum, yaw deg, position m, size px, intrinsic). Close to a real segment's values.
RIG = {
    "FRONT": (1, 0.0, (1.54, -0.02, 2.12), (1920, 1280),
              [2083.1, 2083.1, 957.3, 650.6, 0.0446, -0.336, 0.0007, -0.0002, 0.0]),
    "FRONT_LEFT": (2, 45.0, (1.50, 0.10, 2.11), (1920, 1280),
                   [2078.2, 2078.2, 965.0, 637.6, 0.0394, -0.317, 0.0005, -0.0004, 0.0]),
    "FRONT_RIGHT": (3, -45.0, (1.50, -0.10, 2.11), (1920, 1280),
                    [2087.5, 2087.5, 948.2, 642.1, 0.0411, -0.344, -0.0002, 0.0003, 0.0]),
    "SIDE_LEFT": (4, 90.0, (1.43, 0.11, 2.11), (1920, 886),
                  [2063.0, 2063.0, 960.9, 198.4, 0.0402, -0.352, 0.0011, 0.0001, 0.0]),
    "SIDE_RIGHT": (5, -90.0, (1.43, -0.11, 2.11), (1920, 886),
                   [2070.4, 2070.4, 951.7, 201.9, 0.0425, -0.329, -0.0006, -0.0003, 0.0]),
}  # fmt: skip
PITCH_RAD, ROLL_RAD = 0.006, -0.004  # real rigs are a few milliradians off level
# The reference below projects a label only where every corner lies well inside the lens
# model's valid cone (undistorted radius < 0.8, the fold radius of these lenses is ~0.9).
REFERENCE_MAX_RADIUS = 0.8


def extrinsic(yaw_deg: float, position) -> list[float]:
    """Camera to vehicle, row-major: yaw about z, then a small pitch and roll."""
    y = math.radians(yaw_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    cp, sp, cr, sr = (
        math.cos(PITCH_RAD),
        math.sin(PITCH_RAD),
        math.cos(ROLL_RAD),
        math.sin(ROLL_RAD),
    )
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx
    m[:3, 3] = position
    return m.ravel().tolist()


def reference_box(label: pb.Label, cal: pb.CameraCalibration):
    """Waymo's projection of one laser label into one camera, one point at a time.

    Returns (x0, y0, x1, y1) full-image pixels, "outside" when it is not in the image, or
    "unsure" when a corner lies behind the camera or far off its axis (not compared).
    """
    b = label.box
    c, s = math.cos(b.heading), math.sin(b.heading)
    e = list(cal.extrinsic.transform)
    rot = [[e[0], e[1], e[2]], [e[4], e[5], e[6]], [e[8], e[9], e[10]]]
    t = [e[3], e[7], e[11]]
    f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = cal.intrinsic
    us, vs = [], []
    for dl in (-0.5, 0.5):
        for dw in (-0.5, 0.5):
            for dh in (-0.5, 0.5):
                vehicle = [
                    b.center_x + c * dl * b.length - s * dw * b.width,
                    b.center_y + s * dl * b.length + c * dw * b.width,
                    b.center_z + dh * b.height,
                ]
                # vehicle -> camera: R^T (p - t)
                d = [vehicle[k] - t[k] for k in range(3)]
                x, y, z = (sum(rot[k][i] * d[k] for k in range(3)) for i in range(3))
                if x <= 0:
                    return "unsure"
                u, v = -y / x, -z / x
                r2 = u * u + v * v
                if r2 >= REFERENCE_MAX_RADIUS**2:
                    return "unsure"
                dist = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
                ud = u * dist + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
                vd = v * dist + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
                us.append(f_u * ud + c_u)
                vs.append(f_v * vd + c_v)
    x0, x1 = max(0.0, min(us)), min(float(cal.width), max(us))
    y0, y1 = max(0.0, min(vs)), min(float(cal.height), max(vs))
    if x1 <= x0 or y1 <= y0:
        return "outside"
    return x0, y0, x1, y1


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / area


def waymo_frame(n_labels: int = 120, seed: int = 3) -> tuple[pb.Frame, set[tuple[str, str]]]:
    """A frame with calibrations, laser labels and Waymo-style projected_lidar_labels, and the
    (label id, camera) pairs the reference was unsure about."""
    frame = pb.Frame(timestamp_micros=1_557_855_899_375_000)
    frame.context.name = "1024360143612057520_3580_000_3600_000"
    frame.pose.transform.extend(np.eye(4).ravel().tolist())
    for enum, yaw, pos, (w, h), intrinsic in RIG.values():
        cal = frame.context.camera_calibrations.add(name=enum, width=w, height=h)
        cal.intrinsic.extend(intrinsic)
        cal.extrinsic.transform.extend(extrinsic(yaw, pos))
    rng = np.random.default_rng(seed)
    for i in range(n_labels):
        vehicle = rng.random() < 0.7
        bearing = rng.uniform(-math.pi, math.pi)
        rng_m = rng.uniform(4.0, 70.0)
        lab = frame.laser_labels.add(id=f"obj{i:03d}", type=1 if vehicle else 2)
        lab.box.center_x = 1.0 + rng_m * math.cos(bearing)
        lab.box.center_y = rng_m * math.sin(bearing)
        lab.box.length = rng.uniform(3.8, 12.0) if vehicle else 0.8
        lab.box.width = rng.uniform(1.7, 2.6) if vehicle else 0.8
        lab.box.height = rng.uniform(1.4, 3.5) if vehicle else 1.8
        lab.box.center_z = lab.box.height / 2 + rng.normal(0, 0.1)
        lab.box.heading = rng.uniform(-math.pi, math.pi)
    unsure = set()
    for cal in frame.context.camera_calibrations:
        cam = pb.CameraName.Name.Name(cal.name)
        projected = frame.projected_lidar_labels.add(name=cal.name)
        for lab in frame.laser_labels:
            box = reference_box(lab, cal)
            if box == "unsure":
                unsure.add((lab.id, cam))
            elif box != "outside":
                x0, y0, x1, y1 = box
                out = projected.labels.add(id=f"{lab.id}_{cam}", type=lab.type)
                out.box.center_x, out.box.center_y = (x0 + x1) / 2, (y0 + y1) / 2
                out.box.length, out.box.width = x1 - x0, y1 - y0
    return frame, unsure


def test_camera_boxes_match_waymos_projected_lidar_labels():
    built, unsure = waymo_frame()
    frame = pb.Frame.FromString(built.SerializeToString())  # through the wire format
    waymo = {}
    for cam_labels in frame.projected_lidar_labels:
        cam = pb.CameraName.Name.Name(cam_labels.name)
        for lab in cam_labels.labels:
            laser_id = lab.id[: -len(cam) - 1]
            assert lab.id.endswith("_" + cam)
            b = lab.box
            box = (b.center_x - b.length / 2, b.center_y - b.width / 2,
                   b.center_x + b.length / 2, b.center_y + b.width / 2)  # fmt: skip
            waymo[(laser_id, cam)] = box
    records = frames_to_records(frame.context.name, [(0, frame)])
    calibrations, problems = segment_calibrations([frame])
    assert problems == []
    assert calibrations.camera.tolist() == list(RIG)
    rows = camera.camera_box_columns(frame.context.name, records.inputs, calibrations, 224)
    ours = {
        (lid, cam): (x0, y0, x1, y1)
        for lid, cam, x0, y0, x1, y1 in zip(
            rows["label_id"], rows["camera"], rows["x0"], rows["y0"], rows["x1"], rows["y1"],
            strict=True,
        )
    }  # fmt: skip
    # A real frame's spread: every camera sees something, and both cases occur.
    assert len(waymo) >= 40 and len(unsure) >= 10
    assert {cam for _, cam in waymo} == set(RIG)
    for key, box in waymo.items():
        assert key in ours, f"{key} projected by Waymo, not by us"
        assert iou(ours[key], box) >= 0.95, (key, ours[key], box)
        # The reference has no rolling shutter either, so here it agrees to rounding.
        np.testing.assert_allclose(ours[key], box, atol=1e-6)
    extra = set(ours) - set(waymo)
    assert extra <= unsure, f"boxes Waymo has not: {sorted(extra - unsure)}"


def test_calibrations_keep_the_message_values():
    frame, _ = waymo_frame(n_labels=0)
    cal, problems = segment_calibrations([pb.Frame(), frame])  # the first frame has none
    assert problems == []
    for i, (name, (_, yaw, pos, (w, h), intrinsic)) in enumerate(RIG.items()):
        assert cal.camera[i] == name
        assert cal.intrinsic[i].tolist() == intrinsic
        assert cal.extrinsic[i].ravel().tolist() == extrinsic(yaw, pos)
        assert (cal.width[i], cal.height[i]) == (w, h)
    cols = camera.calibration_columns("seg", cal)
    assert cols["camera"] == list(RIG)
    assert cols["k2"].tolist() == [r[4][5] for r in RIG.values()]
    assert cols["extrinsic"][3] == extrinsic(90.0, RIG["SIDE_LEFT"][2])


@pytest.mark.parametrize(
    "change, reason",
    [
        (lambda c: c.intrinsic.pop(), "8 intrinsics"),
        (lambda c: c.extrinsic.transform.append(1.0), "17 extrinsic values"),
        (lambda c: setattr(c, "width", 0), "image size 0x1280"),
        (lambda c: c.intrinsic.__setitem__(4, math.nan), "non-finite"),
        (
            lambda c: c.extrinsic.transform.__setitem__(slice(4, 8), c.extrinsic.transform[:4]),
            "singular",
        ),  # fmt: skip
        (lambda c: setattr(c, "name", 0), "unknown camera enum 0"),
    ],
)
def test_a_bad_calibration_costs_only_its_camera(change, reason):
    frame, _ = waymo_frame(n_labels=0)
    messages = list(frame.context.camera_calibrations)
    change(messages[0])
    cal, problems = calibrations_from_messages(messages)
    assert cal.camera.tolist() == list(RIG)[1:]
    ((_, got),) = problems
    assert reason in got


def test_a_camera_calibrated_twice_keeps_the_first():
    frame, _ = waymo_frame(n_labels=0)
    messages = list(frame.context.camera_calibrations)
    second = pb.CameraCalibration()
    second.CopyFrom(messages[0])
    second.width = 7
    cal, problems = calibrations_from_messages([*messages, second])
    assert cal.camera.tolist() == list(RIG) and cal.width[0] == 1920
    assert problems == [("FRONT", "camera calibrated twice (the first is kept)")]
