"""Waymo ``Frame`` messages of one segment → the arrays and rows the feature store keeps.

Pure conversion, no I/O: the Beam pipeline, tests and the server all use it. Frames are put in
time order here (file order is never trusted); duplicate timestamps and gaps are kept and
flagged later by feature_store.kinematics.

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

import numpy as np

from feature_store.features import SegmentInputs
from feature_store.schema import MAX_TIMESTAMP_MICROS  # the store's bound (schema.py says why)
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


def _velocity(frame: Frame) -> tuple[np.ndarray, float, str | None]:
    """The car's velocity (global frame) and yaw rate from the FRONT image, else any camera,
    and the first non-finite field of that velocity (None when all are finite).

    Cameras are picked by name, never by list position (a defect of the paper's code). An absent
    velocity or yaw rate is NaN (not a bad value); a NaN or infinity given in the file is.
    """
    chosen = None
    for image in frame.images:
        if not image.HasField("velocity"):
            continue
        if image.name == FRONT:
            chosen = image
            break
        if chosen is None:
            chosen = image
    if chosen is None or not chosen.HasField("velocity"):
        return np.full(3, np.nan), np.nan, None
    v = chosen.velocity
    given = [(name, getattr(v, name)) for name in _VELOCITY_FIELDS]
    if v.HasField("w_z"):
        given.append(("w_z", v.w_z))
    bad = next((f"{n} = {x}" for n, x in given if not np.isfinite(x)), None)
    if bad is not None:
        bad = f"images[{CAMERA_ENUM.Name(chosen.name)}].velocity.{bad}"
    w_z = v.w_z if v.HasField("w_z") else np.nan
    return np.array([v.v_x, v.v_y, v.v_z], dtype=float), float(w_z), bad


def _rejections(frames: Sequence[Frame], record_index: Sequence[int], ts, pose, given_pose,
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
    """Convert one segment's ``(record_index, Frame)`` pairs into arrays and columns.

    Frames are sorted by timestamp (stable, so duplicates keep file order). A frame that cannot
    enter the store (see the module docstring) is left out and named in ``rejected``.
    """
    order = sorted(range(len(indexed)), key=lambda i: indexed[i][1].timestamp_micros)
    frames = [indexed[i][1] for i in order]
    t_count = len(frames)
    ts = np.array([f.timestamp_micros for f in frames], dtype=np.int64)
    nan_pose = [np.nan] * 16
    given_pose = np.array([len(f.pose.transform) == 16 for f in frames], dtype=bool)
    pose = np.array(
        [list(f.pose.transform) if len(f.pose.transform) == 16 else nan_pose for f in frames],
        dtype=float,
    ).reshape(t_count, 4, 4)
    vel = np.empty((t_count, 3))
    yaw_rate = np.empty(t_count)
    bad_velocity = []
    for i, f in enumerate(frames):
        vel[i], yaw_rate[i], bad = _velocity(f)
        bad_velocity.append(bad)

    # One tuple per label, converted once (a real frame has ~50 labels: this loop is the
    # stage's hottest Python). Columns: frame, type, points, box (7), speed (3), accel (3).
    lab_id: list[str] = []
    numeric = []
    for i, f in enumerate(frames):
        for lab in f.laser_labels:
            b, m = lab.box, lab.metadata
            lab_id.append(lab.id)
            numeric.append(
                (i, lab.type, lab.num_lidar_points_in_box,
                 b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading,
                 m.speed_x, m.speed_y, m.speed_z, m.accel_x, m.accel_y, m.accel_z)
            )  # fmt: skip
    n = len(lab_id)
    num = np.array(numeric, dtype=float).reshape(n, 16)
    records = [indexed[i][0] for i in order]
    n_labels = np.array([len(f.laser_labels) for f in frames], dtype=np.int64)
    rejected = _rejections(frames, records, ts, pose, given_pose, bad_velocity, num, n_labels)
    if rejected:  # rare: convert again without the rejected frames
        kept = [(r, f) for r, f in indexed if r not in rejected]
        out = frames_to_records(segment, kept)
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
    stats = frames[0].context.stats if frames else None
    context = {
        "time_of_day": stats.time_of_day if stats else "",
        "weather": stats.weather if stats else "",
        "location": stats.location if stats else "",
    }
    num_images = np.array([len(f.images) for f in frames], dtype=np.int32)
    return records_from_inputs(
        segment, np.array(records, dtype=np.int64), inputs, lab_pts, context, num_images
    )


def records_from_inputs(
    segment: str,
    record_index: np.ndarray,
    inputs: SegmentInputs,
    lidar_points: np.ndarray,
    context: dict[str, str],
    num_images: np.ndarray,
) -> SegmentRecords:
    """A segment's ``SegmentRecords`` from its feature inputs, whatever layout they were read
    from (a Frame per frame here, a Scenario in scenarios.py): the one place the ``frames``
    and ``objects`` columns are laid out. ``lidar_points`` ``(N,)``: each label's lidar points;
    ``num_images`` ``(T,)``: each frame's camera images."""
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
        "num_lidar_points_in_box": np.asarray(lidar_points).astype(np.int32),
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
