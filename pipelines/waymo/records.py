"""Waymo ``Frame`` messages of one segment → the arrays and rows the feature store keeps.

Pure conversion, no I/O: the Beam pipeline, tests and the server all use it. A per-frame
reader makes each frame plain values (``FrameValues``: ``frame_values`` of a v1 ``Frame``,
pipelines/waymo/v2.py of v2 component rows), and ``values_to_records`` is the one conversion
from there to ``SegmentInputs``; ``records_from_inputs`` lays out the store's columns from
those inputs, for it and for the WOMD reader (pipelines/waymo/scenarios.py, which builds a
whole scenario's inputs at once: its labels' accelerations come from each track's own
velocities, not from a per-frame value). Frames are put in time order here (file order is
never trusted); duplicate timestamps and gaps are kept and flagged later by
feature_store.kinematics.

Values are checked where they enter the store: a frame whose timestamp lies outside
``[0, MAX_TIMESTAMP_MICROS)`` or that carries a NaN or infinite number in a field the store
keeps (pose, the own velocity, a label's box or metadata) is *rejected*: left out of every
table, with a reason naming the field (``SegmentRecords.rejected``), which the ETL turns into a
dead letter. A field that is absent (no velocity, no yaw rate) is not a bad value: it is NaN
in the arrays, as before, and documented as such.
"""

from __future__ import annotations

import dataclasses
import posixpath
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from feature_store.features import SegmentInputs
from feature_store.schema import MAX_TIMESTAMP_MICROS  # the store's bound (schema.py says why)
from feature_store.signals import SignalInputs
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame

CAMERA_ENUM = CameraName.Name
FRONT = CAMERA_ENUM.Value("FRONT")
_MEMBER_RE = re.compile(r"^segment-(?P<name>.+?)(_with_camera_labels)?\.tfrecord$")
_SPLITS = ("training", "validation", "testing")
_VELOCITY_FIELDS = ("v_x", "v_y", "v_z")
# The label fields of frames_to_records' numeric columns 3..15, as named in a reason.
_LABEL_FIELDS = (
    "box.center_x", "box.center_y", "box.center_z", "box.length", "box.width", "box.height",
    "box.heading", "metadata.speed_x", "metadata.speed_y", "metadata.speed_z",
    "metadata.accel_x", "metadata.accel_y", "metadata.accel_z",
)  # fmt: skip


def segment_name_from_file(file_name: str) -> str:
    """The context name in ``segment-<name>_with_camera_labels.tfrecord`` (else the stem)."""
    base = posixpath.basename(file_name)
    m = _MEMBER_RE.match(base)
    if m:
        return m.group("name")
    return base.split(".")[0]


def split_from_path(path: str, default: str = "unknown") -> str:
    """training | validation | testing from a tar or file name (``training_0003.tar``)."""
    base = posixpath.basename(path).lower()
    for split in _SPLITS:
        if base.startswith(split):
            return split
    for part in reversed(path.lower().split("/")[:-1]):
        if part in _SPLITS:
            return part
    return default


@dataclass(frozen=True)
class SegmentRecords:
    """A segment's frames in time order, as arrays (``inputs``) and table columns."""

    segment: str
    record_index: np.ndarray  # (T,) record index of each frame in its file
    inputs: SegmentInputs
    context: dict[str, str]  # time_of_day, weather, location
    frame_columns: dict[str, np.ndarray]  # pose, position, yaw, num_images
    object_columns: dict[str, np.ndarray]  # the objects table's per-label columns
    # record index -> why that frame was left out (a bad timestamp, a non-finite value)
    rejected: dict[int, str] = field(default_factory=dict)
    # A motion scenario's lanes and signal states (the signals table and the signal features);
    # None for a perception segment, which has no map.
    signals: SignalInputs | None = None


class FrameValues(NamedTuple):
    """One frame as plain values: the point where a reader's own layout ends (a v1 ``Frame``
    message, v2 component rows) and the store's one conversion begins (``values_to_records``).

    ``pose``: the 16 numbers of the vehicle-to-global transform, row-major (empty when not
    given). ``velocity``: the car's velocity (global frame, m/s; NaN when absent), ``yaw_rate``
    (rad/s; NaN when absent), ``bad_velocity``: the first non-finite field given in the file
    (None when all are finite). ``labels``: one tuple per laser label, ``(type,
    num_lidar_points_in_box, center x/y/z, length, width, height, heading, speed x/y/z, accel
    x/y/z)``, its id in ``label_ids``. ``context``: time_of_day, weather, location.
    """

    timestamp_micros: int
    pose: Sequence[float]
    velocity: np.ndarray
    yaw_rate: float
    bad_velocity: str | None
    label_ids: Sequence[str]
    labels: Sequence[tuple]
    num_images: int
    context: dict[str, str]


def pick_velocity(
    candidates: Sequence[tuple[int, Sequence[float], float | None]],
) -> tuple[np.ndarray, float, str | None]:
    """The car's velocity (global frame) and yaw rate from the FRONT camera, else the first
    camera, of ``(camera code, (v_x, v_y, v_z), w_z or None)`` (the cameras that carry a
    velocity, in file order), and the first non-finite field of that velocity (None when all
    are finite).

    Cameras are picked by name, never by list position (a defect of the paper's code). An absent
    velocity or yaw rate is NaN (not a bad value); a NaN or infinity given in the file is.
    """
    chosen = next((c for c in candidates if c[0] == FRONT), candidates[0] if candidates else None)
    if chosen is None:
        return np.full(3, np.nan), np.nan, None
    camera, v, w_z = chosen
    given = list(zip(_VELOCITY_FIELDS, v, strict=True))
    if w_z is not None:
        given.append(("w_z", w_z))
    bad = next((f"{n} = {x}" for n, x in given if not np.isfinite(x)), None)
    if bad is not None:
        bad = f"images[{CAMERA_ENUM.Name(camera)}].velocity.{bad}"
    return np.array(v, dtype=float), float(np.nan if w_z is None else w_z), bad


def _velocity(frame: Frame) -> tuple[np.ndarray, float, str | None]:
    """``pick_velocity`` of a v1 frame's images."""
    candidates = []
    for image in frame.images:
        if image.HasField("velocity"):
            v = image.velocity
            w_z = v.w_z if v.HasField("w_z") else None
            candidates.append((image.name, (v.v_x, v.v_y, v.v_z), w_z))
    return pick_velocity(candidates)


def frame_values(frame: Frame) -> FrameValues:
    """A v1 ``Frame`` as plain values (its images' bytes are not read)."""
    vel, w_z, bad = _velocity(frame)
    ids: list[str] = []
    labels = []
    # One tuple per label, converted once (a real frame has ~50 labels: this loop is the
    # stage's hottest Python).
    for lab in frame.laser_labels:
        b, m = lab.box, lab.metadata
        ids.append(lab.id)
        labels.append(
            (lab.type, lab.num_lidar_points_in_box,
             b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading,
             m.speed_x, m.speed_y, m.speed_z, m.accel_x, m.accel_y, m.accel_z)
        )  # fmt: skip
    stats = frame.context.stats
    context = {"time_of_day": stats.time_of_day, "weather": stats.weather,
               "location": stats.location}  # fmt: skip
    pose = tuple(frame.pose.transform)
    return FrameValues(
        frame.timestamp_micros, pose, vel, w_z, bad, ids, labels, len(frame.images), context
    )


def _rejections(frames: Sequence[FrameValues], record_index: Sequence[int], ts, pose, given_pose,
                bad_velocity, num, n_labels) -> dict[int, str]:  # fmt: skip
    """record index -> the first bad field of each frame that cannot enter the store."""
    out: dict[int, str] = {}
    for i in np.flatnonzero((ts < 0) | (ts >= MAX_TIMESTAMP_MICROS)):
        out[record_index[i]] = (
            f"timestamp_micros {int(ts[i])} is outside [0, 2**53) us (the epoch to the year "
            "2255): a corrupt timestamp"
        )
    flat = pose.reshape(len(frames), 16)
    for i in np.flatnonzero(given_pose & ~np.isfinite(flat).all(axis=1)):
        k = int(np.flatnonzero(~np.isfinite(flat[i]))[0])
        out.setdefault(record_index[i], f"non-finite value: pose.transform[{k}] = {flat[i, k]}")
    for i, bad in enumerate(bad_velocity):
        if bad is not None:
            out.setdefault(record_index[i], f"non-finite value: {bad}")
    bad_rows = np.flatnonzero(~np.isfinite(num[:, 3:16]).all(axis=1))
    first_label = np.cumsum(n_labels) - n_labels  # index of each frame's first label in num
    for row in bad_rows:
        i = int(num[row, 0])
        col = int(np.flatnonzero(~np.isfinite(num[row, 3:16]))[0])
        reason = (
            f"non-finite value: laser_labels[{row - first_label[i]}].{_LABEL_FIELDS[col]} = "
            f"{num[row, 3 + col]}"
        )
        out.setdefault(record_index[i], reason)
    return out


def frames_to_records(segment: str, indexed: Sequence[tuple[int, Frame]]) -> SegmentRecords:
    """Convert one segment's ``(record_index, Frame)`` pairs into arrays and columns
    (``values_to_records`` of their ``frame_values``)."""
    return values_to_records(segment, [(i, frame_values(f)) for i, f in indexed])


def values_to_records(segment: str, indexed: Sequence[tuple[int, FrameValues]]) -> SegmentRecords:
    """Convert one segment's ``(record_index, FrameValues)`` pairs into arrays and columns.

    Frames are sorted by timestamp (stable, so duplicates keep file order). A frame that cannot
    enter the store (see the module docstring) is left out and named in ``rejected``.
    """
    order = sorted(range(len(indexed)), key=lambda i: indexed[i][1].timestamp_micros)
    frames = [indexed[i][1] for i in order]
    t_count = len(frames)
    ts = np.array([f.timestamp_micros for f in frames], dtype=np.int64)
    nan_pose = [np.nan] * 16
    given_pose = np.array([len(f.pose) == 16 for f in frames], dtype=bool)
    pose = np.array(
        [list(f.pose) if len(f.pose) == 16 else nan_pose for f in frames], dtype=float
    ).reshape(t_count, 4, 4)
    vel = np.array([f.velocity for f in frames], dtype=float).reshape(t_count, 3)
    yaw_rate = np.array([f.yaw_rate for f in frames], dtype=float)
    bad_velocity = [f.bad_velocity for f in frames]
    # Columns: frame, type, points, box (7), speed (3), accel (3).
    lab_id: list[str] = [i for f in frames for i in f.label_ids]
    numeric = [(i, *lab) for i, f in enumerate(frames) for lab in f.labels]
    n = len(lab_id)
    num = np.array(numeric, dtype=float).reshape(n, 16)
    records = [indexed[i][0] for i in order]
    n_labels = np.array([len(f.labels) for f in frames], dtype=np.int64)
    rejected = _rejections(frames, records, ts, pose, given_pose, bad_velocity, num, n_labels)
    if rejected:  # rare: convert again without the rejected frames
        kept = [(r, f) for r, f in indexed if r not in rejected]
        out = values_to_records(segment, kept)
        return dataclasses.replace(out, rejected={**rejected, **out.rejected})
    lab_frame, lab_type, lab_pts = (num[:, k].astype(np.int64) for k in range(3))
    box_a, spd_a, acc_a = num[:, 3:10], num[:, 10:13], num[:, 13:16]
    inputs = SegmentInputs(
        timestamp_micros=ts,
        pose=pose,
        velocity_global=vel,
        label_frame=lab_frame,
        label_id=np.array(lab_id, dtype=object),
        label_type=lab_type,
        box_center=box_a[:, 0:3],
        box_size=box_a[:, 3:6],
        box_heading=box_a[:, 6],
        label_speed=spd_a,
        label_accel=acc_a,
        yaw_rate=yaw_rate,
    )
    empty = {"time_of_day": "", "weather": "", "location": ""}
    context = dict(frames[0].context) if frames else empty
    num_images = np.array([f.num_images for f in frames], dtype=np.int32)
    return records_from_inputs(
        segment, np.array(records, dtype=np.int64), inputs, lab_pts, context, num_images
    )


def records_from_inputs(
    segment: str,
    record_index: np.ndarray,
    inputs: SegmentInputs,
    lidar_points: np.ndarray | None,
    context: dict[str, str],
    num_images: np.ndarray,
) -> SegmentRecords:
    """A segment's ``SegmentRecords`` from its feature inputs, whatever layout they were read
    from (``values_to_records`` of per-frame values here, a whole Scenario in scenarios.py):
    the one place the ``frames`` and ``objects`` columns are laid out. ``lidar_points``
    ``(N,)``: each label's lidar points, None for a layout without lidar (a Motion dataset
    scenario: NULL, never 0, which would say the box held no point); ``num_images`` ``(T,)``:
    each frame's camera images."""
    ts, pose = inputs.timestamp_micros, inputs.pose
    n = len(inputs.label_id)
    frame_columns = {
        "pose": pose.reshape(inputs.n_frames, 16),
        "position_x_m": pose[:, 0, 3],
        "position_y_m": pose[:, 1, 3],
        "position_z_m": pose[:, 2, 3],
        "yaw_rad": np.arctan2(pose[:, 1, 0], pose[:, 0, 0]),
        "num_images": np.asarray(num_images, dtype=np.int32),
    }
    box_c, box_s, spd_a, acc_a = (
        inputs.box_center, inputs.box_size, inputs.label_speed, inputs.label_accel
    )  # fmt: skip
    object_columns = {
        "timestamp_micros": ts[inputs.label_frame] if n else np.zeros(0, np.int64),
        "frame_index": inputs.label_frame.astype(np.int32),
        "object_id": inputs.label_id,
        "type": inputs.label_type.astype(np.int32),
        "center_x_m": box_c[:, 0],
        "center_y_m": box_c[:, 1],
        "center_z_m": box_c[:, 2],
        "length_m": box_s[:, 0],
        "width_m": box_s[:, 1],
        "height_m": box_s[:, 2],
        "heading_rad": inputs.box_heading,
        "speed_x_mps": spd_a[:, 0],
        "speed_y_mps": spd_a[:, 1],
        "speed_z_mps": spd_a[:, 2],
        "accel_x_mps2": acc_a[:, 0],
        "accel_y_mps2": acc_a[:, 1],
        "accel_z_mps2": acc_a[:, 2],
        "num_lidar_points_in_box": (
            pa.nulls(n, pa.int32())
            if lidar_points is None
            else np.asarray(lidar_points).astype(np.int32)
        ),
    }
    return SegmentRecords(
        segment=segment,
        record_index=np.asarray(record_index, dtype=np.int64),
        inputs=inputs,
        context=context,
        frame_columns=frame_columns,
        object_columns=object_columns,
    )


def camera_images(frame: Frame, cameras: Collection[str] | None = None) -> list[tuple[str, bytes]]:
    """``(camera name, JPEG bytes)`` of each image of ``frame`` (only of ``cameras`` if given),
    cameras by enum name; the bytes of other cameras are never copied."""
    out = []
    for image in frame.images:
        name = CAMERA_ENUM.Name(image.name)
        if cameras is None or name in cameras:
            out.append((name, bytes(image.image)))
    return out
