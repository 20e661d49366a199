"""Waymo perception v2 (Parquet): a segment's component files, joined on their keys, as the
plain values the v1 reader makes of its frames (records.FrameValues, calibration.CalibrationValues).

Layout: ``DIR/<component>/<context name>.parquet``, one file per component per segment
(docs/waymo-format.md). A folder is taken for v2 by its content: a component folder holding
Parquet files with a ``key.segment_context_name`` column, never by its name alone. A segment
is one ``ComponentSource`` (the unit of work, as a v1 segment file is): its identity is its
component files' names, sizes and mtimes (``fingerprint``), wherever the folder is mounted.

The join: ``vehicle_pose`` gives the frames (one per row, its row index the record index);
``lidar_box`` rows join on ``key.frame_timestamp_micros`` as the frame's labels (speed and
acceleration included), ``camera_image`` rows as its images (their velocity is the car's, as
in v1: FRONT, else the first camera) and ``camera_calibration`` rows, keyed by camera only, are
the segment's calibrations; ``stats`` the context. Only ``vehicle_pose`` is required: without
it the segment is a dead letter naming the component. Without ``lidar_box`` a frame has no
labels; without ``camera_image`` (or its velocity columns) the car's velocity and yaw rate
come from differences of the poses over the real time steps
(feature_store.kinematics.velocity_from_pose; the yaw rate, absent, then comes from the poses as
for any v1 frame without one).

Real files differ from the declared types, and both are read: a transform stored as float32
(declared double), ``key.camera_name`` as a string ('FRONT') or as the int code. A value
column is found by its field path after the ``[XComponent].`` prefix. Local folders only.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from feature_store import kinematics
from pipelines.waymo.calibration import CalibrationValues
from pipelines.waymo.records import CAMERA_ENUM, FrameValues, pick_velocity

VEHICLE_POSE = "vehicle_pose"
LIDAR_BOX = "lidar_box"
CAMERA_IMAGE = "camera_image"
CAMERA_CALIBRATION = "camera_calibration"
STATS = "stats"
COMPONENTS = (VEHICLE_POSE, LIDAR_BOX, CAMERA_IMAGE, CAMERA_CALIBRATION, STATS)
# The component class each folder's value columns are prefixed with (``[Class].field``).
COMPONENT_CLASS = {
    VEHICLE_POSE: "VehiclePoseComponent",
    LIDAR_BOX: "LiDARBoxComponent",
    CAMERA_IMAGE: "CameraImageComponent",
    CAMERA_CALIBRATION: "CameraCalibrationComponent",
    STATS: "StatsComponent",
}
SEGMENT_KEY = "key.segment_context_name"
TIMESTAMP_KEY = "key.frame_timestamp_micros"
CAMERA_KEY = "key.camera_name"
OBJECT_KEY = "key.laser_object_id"
SUFFIX = ".parquet"

POSE_FIELD = "world_from_vehicle.transform"
# lidar_box value fields in FrameValues.labels' order (after type and points).
BOX_FIELDS = (
    "box.center.x", "box.center.y", "box.center.z", "box.size.x", "box.size.y", "box.size.z",
    "box.heading", "speed.x", "speed.y", "speed.z", "acceleration.x", "acceleration.y",
    "acceleration.z",
)  # fmt: skip
VELOCITY_FIELDS = (
    "velocity.linear_velocity.x", "velocity.linear_velocity.y", "velocity.linear_velocity.z",
)  # fmt: skip
YAW_RATE_FIELD = "velocity.angular_velocity.z"
INTRINSIC_FIELDS = tuple(
    f"intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")
)
STATS_FIELDS = ("time_of_day", "weather", "location")


def column_name(component: str, path: str) -> str:
    """The value column ``[XComponent].path`` of a component (as the v2 release names it)."""
    return f"[{COMPONENT_CLASS[component]}].{path}"


class ComponentSource(NamedTuple):
    """One v2 segment: the component files ``path/<component>/<context>.parquet`` present.

    ``components``: ``(component, size in bytes, mtime in ns)`` of each file, in COMPONENTS
    order. Read like a ``SegmentSource`` (``display``, ``fingerprint``, ``member``, ...).
    """

    path: str
    context: str
    components: tuple[tuple[str, int, int], ...]

    member = property(lambda self: None)
    scenario_record = property(lambda self: None)  # never one record of a motion shard
    ego_track = property(lambda self: None)
    offset = property(lambda self: 0)
    missing_bytes = property(lambda self: 0)
    size = property(lambda self: sum(size for _, size, _ in self.components))
    mtime_ns = property(lambda self: max((m for _, _, m in self.components), default=0))

    @property
    def display(self) -> str:
        """``DIR/*/<context>.parquet``: the segment's files, as every message names them."""
        return os.path.join(self.path, "*", self.context + SUFFIX)

    @property
    def fingerprint(self) -> str:
        """The component files' names, sizes and mtimes (not the folder: a moved one matches)."""
        parts = ",".join(f"{c}+{size}:{mtime}" for c, size, mtime in self.components)
        return f"v2:{self.context}{SUFFIX}@{parts}"

    def file(self, component: str) -> str | None:
        """The component's file, or None when the segment has none."""
        if any(c == component for c, _, _ in self.components):
            return os.path.join(self.path, component, self.context + SUFFIX)
        return None


def _schema_names(path: str) -> list[str] | None:
    """The column names of a Parquet file, None when it is not one."""
    import pyarrow.parquet as pq

    try:
        return pq.read_schema(path).names
    except Exception:  # noqa: BLE001 (not Parquet, or damaged: not a component file)
        return None


def _component_files(directory: str) -> dict[str, list[str]]:
    """component -> its ``*.parquet`` files (names) under ``directory``."""
    out = {}
    for component in COMPONENTS:
        folder = os.path.join(directory, component)
        if os.path.isdir(folder):
            out[component] = sorted(n for n in os.listdir(folder) if n.endswith(SUFFIX))
    return out


def is_component_root(directory: str) -> bool:
    """Whether ``directory`` holds v2 component folders: one of COMPONENTS holding a Parquet
    file with a ``key.segment_context_name`` column (content, not names alone)."""
    if not os.path.isdir(directory):
        return False
    for component, names in _component_files(directory).items():
        for name in names:
            cols = _schema_names(os.path.join(directory, component, name))
            if cols is not None and SEGMENT_KEY in cols:
                return True
    return False


def component_roots(directory: str) -> list[str]:
    """The v2 folders an input names: ``directory`` itself when it holds component folders,
    else those of its sub-folders that do (the release's ``<split>/`` folders), sorted."""
    if is_component_root(directory):
        return [directory]
    if not os.path.isdir(directory):
        return []
    subs = (os.path.join(directory, n) for n in sorted(os.listdir(directory)))
    return [d for d in subs if n_components(d) and is_component_root(d)]


def n_components(directory: str) -> int:
    """How many of COMPONENTS are folders of ``directory`` (by name only: a cheap first look)."""
    return sum(os.path.isdir(os.path.join(directory, c)) for c in COMPONENTS)


def list_components(
    directory: str,
) -> tuple[list[ComponentSource], list[tuple[str, str]], list[str]]:
    """The segments of a v2 folder (one source per context name, sorted), ``(file, reason)``
    of each component file that cannot be read as one (left out), and every file listed."""
    by_context: dict[str, list[tuple[str, int, int]]] = {}
    problems, files = [], []
    for component, names in _component_files(directory).items():
        for name in names:
            path = os.path.join(directory, component, name)
            files.append(path)
            cols = _schema_names(path)
            if cols is None:
                problems.append((path, f"{component}: not a readable Parquet file"))
                continue
            if SEGMENT_KEY not in cols:
                problems.append((path, f"{component}: no {SEGMENT_KEY} column: not a v2 file"))
                continue
            st = os.stat(path)
            context = name[: -len(SUFFIX)]
            by_context.setdefault(context, []).append((component, st.st_size, st.st_mtime_ns))
    order = COMPONENTS.index
    sources = [
        ComponentSource(directory, context, tuple(sorted(comps, key=lambda c: order(c[0]))))
        for context, comps in sorted(by_context.items())
    ]
    return sources, problems, files


# ------------------------------------------------------------------------------ reading


def _find(names: Sequence[str], path: str) -> str | None:
    """The column of ``names`` for a key or a value field path (``[Any].path``)."""
    if path in names:
        return path
    return next((n for n in names if n.endswith("]." + path)), None)


def _read(path: str, fields: Sequence[str]) -> dict[str, list]:
    """field -> the column's values (Python lists) of the fields present in the file."""
    import pyarrow.parquet as pq

    names = pq.read_schema(path).names
    found = {f: c for f in fields if (c := _find(names, f)) is not None}
    table = pq.read_table(path, columns=sorted(set(found.values())))
    return {f: table.column(c).to_pylist() for f, c in found.items()}


def camera_code(value) -> int:
    """A ``key.camera_name`` as the CameraName code: the int code, or its name ('FRONT')."""
    if isinstance(value, str):
        name = value.strip().upper()
        if name.isdigit():
            return int(name)
        return CAMERA_ENUM.Value(name) if name in CAMERA_ENUM.keys() else 0
    return int(value)


def _float(x) -> float:
    return 0.0 if x is None else float(x)  # an absent value reads as protobuf's default


@dataclass
class V2Segment:
    """A v2 segment read: its frames as ``(record_index, FrameValues)`` (record index: the
    ``vehicle_pose`` row), its calibrations, and ``(record_index, stage, reason)`` of each
    problem (-1: a whole component)."""

    segment: str | None
    frames: list[tuple[int, FrameValues]] = field(default_factory=list)
    calibrations: list[CalibrationValues] = field(default_factory=list)
    problems: list[tuple[int, str, str]] = field(default_factory=list)
    n_records: int = 0


def _component(source: ComponentSource, component: str, fields, out: V2Segment) -> dict | None:
    """A component's columns, None when the segment has no such file or it cannot be read
    (then a problem naming the file)."""
    path = source.file(component)
    if path is None:
        return None
    try:
        return _read(path, [SEGMENT_KEY, *fields])
    except OSError:
        raise  # the environment's (a read error): the segment is retried
    except Exception as exc:  # noqa: BLE001 (a bad file costs only itself)
        out.problems.append((-1, "read", f"{component} {path}: cannot be read ({exc})"))
        return None


def _own_rows(cols: dict, component: str, segment: str, out: V2Segment) -> list[int]:
    """Row indices of ``segment``; rows of another segment are one problem."""
    names = cols[SEGMENT_KEY]
    rows = [i for i, n in enumerate(names) if n == segment]
    if len(rows) < len(names):
        other = next(n for n in names if n != segment)
        reason = (
            f"{component}: {len(names) - len(rows)} rows of segment {other!r} inside segment "
            f"{segment!r}: left out"
        )
        out.problems.append((-1, "parse", reason))
    return rows


def _by_frame(cols: dict, rows: list[int], frame_of: dict[int, int], component: str,
              out: V2Segment) -> dict[int, list[int]]:  # fmt: skip
    """record index -> the component's rows at that frame's timestamp (file order)."""
    grouped: dict[int, list[int]] = {}
    orphans = 0
    for i in rows:
        index = frame_of.get(cols[TIMESTAMP_KEY][i])
        if index is None:
            orphans += 1
            continue
        grouped.setdefault(index, []).append(i)
    if orphans:
        out.problems.append((-1, "parse", f"{component}: {orphans} rows at timestamps that "
                             "vehicle_pose has no frame of: left out"))  # fmt: skip
    return grouped


def read_segment(source: ComponentSource) -> V2Segment:
    """Join one segment's components into plain frame values (see the module docstring)."""
    out = V2Segment(None)
    poses = _component(source, VEHICLE_POSE, [TIMESTAMP_KEY, POSE_FIELD], out)
    if poses is None:
        if source.file(VEHICLE_POSE) is None:
            where = os.path.join(source.path, VEHICLE_POSE, source.context + SUFFIX)
            out.problems.append((-1, "read", f"no vehicle_pose component ({where}): a v2 "
                                 "segment's frames are its poses"))  # fmt: skip
        return out
    if TIMESTAMP_KEY not in poses or not poses[SEGMENT_KEY]:
        out.problems.append((-1, "read", f"vehicle_pose: no rows or no {TIMESTAMP_KEY}"))
        return out
    out.segment = poses[SEGMENT_KEY][0]
    rows = _own_rows(poses, VEHICLE_POSE, out.segment, out)
    out.n_records = len(poses[SEGMENT_KEY])
    frame_of: dict[int, int] = {}
    for i in rows:
        frame_of.setdefault(poses[TIMESTAMP_KEY][i], i)
    labels = _labels(source, out, frame_of)
    images = _images(source, out, frame_of)
    context = _context(source, out)
    transforms = poses.get(POSE_FIELD, [None] * out.n_records)
    ts = {i: int(poses[TIMESTAMP_KEY][i]) for i in rows}
    pose = {i: tuple(map(float, t)) if t is not None else () for i, t in zip(
        range(out.n_records), transforms, strict=True)}  # fmt: skip
    derived = None if images is not None else velocity_from_poses(rows, ts, pose)
    none: tuple[list, list] = ([], [])
    for i in rows:
        ids, labs = labels.get(i, none)
        if derived is None:
            candidates, n_images = images.get(i, ([], 0))
            vel, w_z, bad = pick_velocity(candidates)
        else:
            (vel, w_z), bad, n_images = derived[i], None, 0
        values = FrameValues(ts[i], pose[i], vel, w_z, bad, ids, labs, n_images, context)
        out.frames.append((i, values))
    out.calibrations = _calibrations(source, out)
    return out


def _labels(source, out: V2Segment, frame_of) -> dict[int, tuple[list, list]]:
    fields = [TIMESTAMP_KEY, OBJECT_KEY, "type", "num_lidar_points_in_box", *BOX_FIELDS]
    cols = _component(source, LIDAR_BOX, fields, out)
    if cols is None or TIMESTAMP_KEY not in cols:
        return {}
    rows = _own_rows(cols, LIDAR_BOX, out.segment, out)
    absent = [None] * len(cols[SEGMENT_KEY])
    ids = cols.get(OBJECT_KEY, absent)
    kind = cols.get("type", absent)
    points = cols.get("num_lidar_points_in_box", absent)
    box = [cols.get(f, absent) for f in BOX_FIELDS]
    grouped: dict[int, tuple[list, list]] = {}
    for index, at in _by_frame(cols, rows, frame_of, LIDAR_BOX, out).items():
        grouped[index] = (
            [ids[i] or "" for i in at],
            [(int(kind[i] or 0), int(points[i] or 0), *(_float(c[i]) for c in box)) for i in at],
        )
    return grouped


def _images(source, out: V2Segment, frame_of) -> dict[int, tuple[list, int]] | None:
    """record index -> (velocity candidates, number of images); None when the segment has no
    camera velocities at all (then the poses give the velocity)."""
    fields = [TIMESTAMP_KEY, CAMERA_KEY, *VELOCITY_FIELDS, YAW_RATE_FIELD]
    cols = _component(source, CAMERA_IMAGE, fields, out)
    if cols is None or TIMESTAMP_KEY not in cols or CAMERA_KEY not in cols:
        return None
    if not all(f in cols for f in VELOCITY_FIELDS):
        return None
    rows = _own_rows(cols, CAMERA_IMAGE, out.segment, out)
    w_z = cols.get(YAW_RATE_FIELD, [None] * len(cols[SEGMENT_KEY]))
    grouped: dict[int, tuple[list, int]] = {}
    for index, at in _by_frame(cols, rows, frame_of, CAMERA_IMAGE, out).items():
        candidates = []
        for i in at:
            v = [cols[f][i] for f in VELOCITY_FIELDS]
            if any(x is None for x in v):
                continue
            w = None if w_z[i] is None else float(w_z[i])
            candidates.append((camera_code(cols[CAMERA_KEY][i]), tuple(map(float, v)), w))
        grouped[index] = (candidates, len(at))
    return grouped


def _context(source, out: V2Segment) -> dict[str, str]:
    cols = _component(source, STATS, STATS_FIELDS, out) or {}
    return {f: (cols.get(f) or [""])[0] or "" for f in STATS_FIELDS}


def _calibrations(source, out: V2Segment) -> list[CalibrationValues]:
    fields = [CAMERA_KEY, *INTRINSIC_FIELDS, "extrinsic.transform", "width", "height"]
    cols = _component(source, CAMERA_CALIBRATION, fields, out)
    if cols is None or CAMERA_KEY not in cols:
        return []
    absent = [None] * len(cols[SEGMENT_KEY])
    values = []
    for i in _own_rows(cols, CAMERA_CALIBRATION, out.segment, out):
        intrinsic = tuple(
            float(cols[f][i]) for f in INTRINSIC_FIELDS if f in cols and cols[f][i] is not None
        )
        extrinsic = cols.get("extrinsic.transform", absent)[i]
        values.append(CalibrationValues(
            camera_code(cols[CAMERA_KEY][i]), intrinsic,
            tuple(map(float, extrinsic)) if extrinsic is not None else (),
            int(cols.get("width", absent)[i] or 0), int(cols.get("height", absent)[i] or 0),
        ))  # fmt: skip
    return values


def velocity_from_poses(
    rows: Sequence[int], ts: dict[int, int], pose: dict[int, tuple]
) -> dict[int, tuple[np.ndarray, float]]:
    """record index -> (global velocity, yaw rate) from differences of the poses' positions
    over the real time steps (feature_store.kinematics.velocity_from_pose, in time order). The
    yaw rate is NaN (absent): feature_store derives it from the poses, as for any v1 frame
    without one."""
    order = sorted(rows, key=lambda r: (ts[r], r))
    if not order:
        return {}
    nan_pose = (np.nan,) * 16
    m = np.array([pose[i] if len(pose[i]) == 16 else nan_pose for i in order], dtype=float)
    t = np.array([ts[i] for i in order], dtype=np.int64)
    vel = kinematics.velocity_from_pose(t, m.reshape(-1, 4, 4))
    return {i: (vel[k], np.nan) for k, i in enumerate(order)}


def camera_images(
    source: ComponentSource, cameras: Collection[str] | None = None, with_bytes: bool = True
) -> Iterator[tuple[int, int, str, bytes]]:
    """``(record_index, timestamp_micros, camera name, JPEG bytes)`` of the segment's images
    (of ``cameras`` only, when given), in file order, streamed batch by batch (the bytes are
    b"" with ``with_bytes=False``: the image column is then not read); an image at a timestamp
    with no ``vehicle_pose`` row has no record and is left out."""
    import pyarrow.parquet as pq

    path, poses = source.file(CAMERA_IMAGE), source.file(VEHICLE_POSE)
    if path is None or poses is None:
        return
    keys = _read(poses, [SEGMENT_KEY, TIMESTAMP_KEY])
    segment = keys[SEGMENT_KEY][0] if keys[SEGMENT_KEY] else None
    frame_of: dict[int, int] = {}
    for i, (name, t) in enumerate(zip(keys[SEGMENT_KEY], keys[TIMESTAMP_KEY], strict=True)):
        if name == segment:
            frame_of.setdefault(t, i)
    names = pq.read_schema(path).names
    image = _find(names, "image")
    columns = [SEGMENT_KEY, TIMESTAMP_KEY, CAMERA_KEY, *([image] if with_bytes else [])]
    if image is None or any(c not in names for c in columns):
        return
    for batch in pq.ParquetFile(path).iter_batches(batch_size=64, columns=columns):
        cols = [batch.column(k).to_pylist() for k in range(3)]
        for k, (name, t, cam) in enumerate(zip(*cols, strict=True)):
            code = camera_code(cam)
            cam_name = CAMERA_ENUM.Name(code) if code in CAMERA_ENUM.values() else "UNKNOWN"
            if (
                name != segment
                or t not in frame_of
                or (cameras is not None and cam_name not in cameras)
            ):
                continue
            data = batch.column(3)[k].as_py() if with_bytes else b""
            if data is not None:
                yield frame_of[t], int(t), cam_name, data


# ---------------------------------------------------------------- the plan's questions


def peek(source: ComponentSource) -> tuple[str | None, frozenset[str]]:
    """The segment named by the first ``vehicle_pose`` row (else any component's) and the
    cameras of ``camera_image``; (None, {}) when nothing can be read."""
    segment = None
    for component in (VEHICLE_POSE, *COMPONENTS):
        path = source.file(component)
        if path is None:
            continue
        try:
            names = _read(path, [SEGMENT_KEY])[SEGMENT_KEY]
        except Exception:  # noqa: BLE001 (the stage reports it)
            continue
        if names:
            segment = names[0]
            break
    cameras: frozenset[str] = frozenset()
    path = source.file(CAMERA_IMAGE)
    if path is not None:
        try:
            codes = {camera_code(c) for c in _read(path, [CAMERA_KEY]).get(CAMERA_KEY, [])}
            cameras = frozenset(CAMERA_ENUM.Name(c) for c in codes if c in CAMERA_ENUM.values())
        except Exception:  # noqa: BLE001
            pass
    return segment, cameras


def count_frames(source: ComponentSource, segment: str) -> int:
    """How many distinct timestamps of ``segment`` its ``vehicle_pose`` holds."""
    path = source.file(VEHICLE_POSE)
    if path is None:
        return 0
    try:
        cols = _read(path, [SEGMENT_KEY, TIMESTAMP_KEY])
    except Exception:  # noqa: BLE001
        return 0
    pairs = zip(cols[SEGMENT_KEY], cols.get(TIMESTAMP_KEY, []), strict=False)
    return len({t for n, t in pairs if n == segment})


def content_sha256(source: ComponentSource) -> str:
    """sha256 over the segment's component files (name and bytes, in COMPONENTS order)."""
    h = hashlib.sha256()
    for component, _, _ in source.components:
        h.update(component.encode() + b"\0")
        with open(source.file(component), "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
