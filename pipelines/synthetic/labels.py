"""Scene frames as Waymo ``Frame`` messages: poses, camera images, calibrations, noisy labels.

Everything a real perception v1 frame carries for drivecast is filled in as Waymo does:
``Frame.pose`` (vehicle to global, 4x4 row-major), each ``CameraImage`` with its JPEG, the
vehicle's pose at ``pose_timestamp`` and its velocity in the *global* frame, the camera
calibrations in every frame's context, context stats, and ``laser_labels`` whose boxes and
metadata are in the *vehicle* frame of their frame. Labels carry sensor noise and are
occasionally missing; the ground truth stays in the sidecar (writer.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from pipelines.synthetic.cameras import CameraSpec
from pipelines.synthetic.scene import (
    TYPE_CYCLIST,
    TYPE_PEDESTRIAN,
    TYPE_SIGN,
    TYPE_VEHICLE,
    SceneFrame,
    Segment,
)
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb

# camera name -> JPEG bytes, for one scene frame
RenderFn = Callable[..., dict[str, bytes]]

LABEL_RANGE_M = 75.0  # Waymo labels objects within 75 m of the car
EXPOSURE_S = 0.005
_LABEL_TYPES = (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_CYCLIST)


@dataclass(frozen=True)
class LabelNoise:
    """Sensor noise of the labels (standard deviations) and how often one is missing."""

    center_m: float = 0.04  # plus center_per_range of the range
    center_per_range: float = 0.002
    heading_rad: float = 0.01
    size_m: float = 0.03  # a per-object labelling bias, constant over the segment
    speed_mps: float = 0.08
    accel_mps2: float = 0.15
    drop_near: float = 0.01  # chance a label is missing, rising to drop_near + drop_far at 75 m
    drop_far: float = 0.05

    @classmethod
    def none(cls) -> LabelNoise:
        """Exact labels, none missing (for tests that compare fields with the scene)."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def camera_calibration(spec: CameraSpec) -> wpb.CameraCalibration:
    """One camera's calibration as Waymo stores it (extrinsic: camera to vehicle frame).

    The renderer draws every pixel at one instant, so the shutter is global.
    """
    return wpb.CameraCalibration(
        name=spec.camera_id,
        intrinsic=spec.intrinsic,
        extrinsic=wpb.Transform(transform=spec.extrinsic.ravel().tolist()),
        width=spec.width,
        height=spec.height,
        rolling_shutter_direction=wpb.CameraCalibration.GLOBAL_SHUTTER,
    )


def segment_context(segment: Segment, rig: list[CameraSpec]) -> wpb.Context:
    """The context shared by every frame of ``segment`` (object counts are per frame)."""
    return wpb.Context(
        name=segment.context_name,
        camera_calibrations=[camera_calibration(c) for c in rig],
        stats=wpb.Context.Stats(
            time_of_day=segment.time_of_day, location=segment.location, weather=segment.weather
        ),
    )


def _camera_for_bearing(rig: list[CameraSpec], bearing_rad: float) -> str:
    """The camera whose optical axis is nearest ``bearing_rad`` (vehicle frame, left
    positive), if the bearing falls within its horizontal field of view; else ""."""
    best, best_off = "", math.inf
    for c in rig:
        yaw = math.atan2(c.extrinsic[1, 0], c.extrinsic[0, 0])
        off = abs((bearing_rad - yaw + math.pi) % (2 * math.pi) - math.pi)
        if off < math.atan2(c.width / 2, c.f_u) and off < best_off:
            best, best_off = c.name, off
    return best


def frame_labels(
    frame: SceneFrame,
    rig: list[CameraSpec],
    rng: np.random.Generator,
    noise: LabelNoise,
    size_bias: dict[str, np.ndarray],
) -> list[wpb.Label]:
    """Laser labels of ``frame``: each actor within ``LABEL_RANGE_M``, in the vehicle frame.

    ``size_bias`` holds each object's (length, width, height) labelling bias in metres and is
    filled in on an object's first appearance, so sizes stay consistent along a track.
    """
    pose = frame.ego_pose
    rot = pose[:3, :3]
    yaw = math.atan2(pose[1, 0], pose[0, 0])
    actors = [a for a in frame.actors if a.type in _LABEL_TYPES]
    if not actors:
        return []
    centers = np.array([a.center for a in actors])
    local = (centers - pose[:3, 3]) @ rot  # rows: R^T (c - t)
    rng_m = np.hypot(local[:, 0], local[:, 1])
    # One draw per actor for every random quantity, in a fixed order, so that the label noise
    # of a frame never depends on which other actors happen to be labelled.
    n = len(actors)
    keep_u = rng.random(n)
    eps = rng.standard_normal((n, 10))
    speed = np.array([a.velocity for a in actors]) @ rot
    accel = np.array([a.accel for a in actors]) @ rot
    out = []
    for i, a in enumerate(actors):
        r = rng_m[i]
        if r > LABEL_RANGE_M:
            continue
        if keep_u[i] < noise.drop_near + noise.drop_far * (r / LABEL_RANGE_M) ** 2:
            continue
        bias = size_bias.get(a.id)
        if bias is None:
            bias = size_bias[a.id] = rng.normal(0.0, noise.size_m, 3)
        sigma_c = noise.center_m + noise.center_per_range * r
        c = local[i] + sigma_c * eps[i, 0:3]
        heading = a.heading_rad - yaw + noise.heading_rad * eps[i, 3]
        moving = a.type in (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST) and not a.parked
        # The world is flat: vertical motion is exactly zero and stays so.
        sv, av = speed[i].copy(), accel[i].copy()
        if moving:
            sv[:2] += noise.speed_mps * eps[i, 4:6]
            av[:2] += noise.accel_mps2 * eps[i, 7:9]
        length = max(0.05, a.length_m + bias[0])
        width = max(0.05, a.width_m + bias[1])
        height = max(0.05, a.height_m + bias[2])
        # Lidar returns fall off with the square of range and grow with the visible face.
        points = int(40_000.0 * (width * height + 0.3 * length * height) / max(r, 2.0) ** 2)
        level = wpb.Label.LEVEL_2 if points <= 5 else wpb.Label.LEVEL_1
        out.append(
            wpb.Label(
                box=wpb.Label.Box(
                    center_x=c[0],
                    center_y=c[1],
                    center_z=c[2],
                    width=width,
                    length=length,
                    height=height,
                    heading=(heading + math.pi) % (2 * math.pi) - math.pi,
                ),
                metadata=wpb.Label.Metadata(
                    speed_x=sv[0],
                    speed_y=sv[1],
                    speed_z=sv[2],
                    accel_x=av[0],
                    accel_y=av[1],
                    accel_z=av[2],
                ),
                type=a.type,
                id=a.id,
                detection_difficulty_level=level,
                tracking_difficulty_level=level,
                num_lidar_points_in_box=points,
                num_top_lidar_points_in_box=int(0.6 * points),
                most_visible_camera_name=_camera_for_bearing(rig, math.atan2(c[1], c[0])),
            )
        )
    return out


def camera_image(spec: CameraSpec, jpeg: bytes, frame: SceneFrame) -> wpb.CameraImage:
    """One camera's image with the vehicle's pose and global-frame velocity at its instant.

    The renderer draws the scene at the frame's timestamp, so that is the pose timestamp.
    """
    t = frame.timestamp_micros / 1e6
    v = frame.ego_velocity
    return wpb.CameraImage(
        name=spec.camera_id,
        image=jpeg,
        pose=wpb.Transform(transform=frame.ego_pose.ravel().tolist()),
        velocity=wpb.Velocity(
            v_x=v[0], v_y=v[1], v_z=v[2], w_x=0.0, w_y=0.0, w_z=frame.ego_yaw_rate
        ),
        pose_timestamp=t,
        shutter=EXPOSURE_S,
        camera_trigger_time=t - EXPOSURE_S / 2,
        camera_readout_done_time=t + EXPOSURE_S / 2,
    )


def segment_frames(
    segment: Segment,
    rig: list[CameraSpec],
    render: RenderFn | None = None,
    rng: np.random.Generator | None = None,
    noise: LabelNoise | None = None,
) -> Iterator[wpb.Frame]:
    """The Waymo ``Frame`` messages of ``segment``, in time order.

    ``render(frame, road, rig, time_of_day, weather) -> {camera name: JPEG}`` defaults to
    ``pipelines.synthetic.render.render_frame``; ``rng`` draws the label noise (seed it for
    reproducible files).
    """
    if render is None:
        from pipelines.synthetic.render import render_frame as render
    rng = rng if rng is not None else np.random.default_rng(0)
    noise = noise if noise is not None else LabelNoise()
    context = segment_context(segment, rig)
    size_bias: dict[str, np.ndarray] = {}
    for frame in segment.frames:
        jpegs = render(frame, segment.road, rig, segment.time_of_day, segment.weather)
        labels = frame_labels(frame, rig, rng, noise, size_bias)
        msg = wpb.Frame(
            context=context,
            timestamp_micros=frame.timestamp_micros,
            pose=wpb.Transform(transform=frame.ego_pose.ravel().tolist()),
            images=[camera_image(c, jpegs[c.name], frame) for c in rig],
            laser_labels=labels,
        )
        counts: dict[int, int] = {}
        for lab in labels:
            counts[lab.type] = counts.get(lab.type, 0) + 1
        msg.context.stats.laser_object_counts.extend(
            wpb.Context.Stats.ObjectCount(type=t, count=counts[t]) for t in sorted(counts)
        )
        yield msg
