"""A segment's ``CameraCalibration`` messages → feature_store.camera's arrays and table rows.

Pure conversion, no I/O. Every frame of a Waymo segment repeats the same context; the first
frame that carries calibrations is used. A calibration that cannot be used (wrong number of
intrinsics or extrinsic values, no image size, a camera named twice) is left out with a reason,
so one bad camera costs only its own boxes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from feature_store.camera import Calibrations, calibration_columns, camera_box_columns
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraCalibration, CameraName, Frame
from pipelines.waymo.records import SegmentRecords


class CalibrationValues(NamedTuple):
    """One camera's calibration as plain values (a v1 ``CameraCalibration`` message, or a row
    of v2's ``camera_calibration`` component): the camera enum code, the 9 intrinsics
    (f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3), the 16 extrinsic values (camera to vehicle,
    row-major) and the image size in pixels."""

    name: int
    intrinsic: tuple[float, ...]
    extrinsic: tuple[float, ...]
    width: int
    height: int


def calibration_values(cal: CameraCalibration) -> CalibrationValues:
    """A v1 ``CameraCalibration`` message as plain values."""
    return CalibrationValues(
        cal.name, tuple(cal.intrinsic), tuple(cal.extrinsic.transform), cal.width, cal.height
    )


def _problem(cal: CalibrationValues, seen: set[int]) -> str:
    if cal.name in seen:
        return "camera calibrated twice (the first is kept)"
    if len(cal.intrinsic) != 9:
        return f"{len(cal.intrinsic)} intrinsics (expected 9)"
    if len(cal.extrinsic) != 16:
        return f"{len(cal.extrinsic)} extrinsic values (expected 16)"
    if cal.width <= 0 or cal.height <= 0:
        return f"image size {cal.width}x{cal.height}"
    values = np.array([*cal.intrinsic, *cal.extrinsic])
    if not np.all(np.isfinite(values)):
        return "non-finite intrinsic or extrinsic"
    if abs(np.linalg.det(values[9:].reshape(4, 4))) < 1e-9:
        return "singular extrinsic"
    return ""


def calibrations_from_messages(
    messages: Iterable[CameraCalibration],
) -> tuple[Calibrations, list[tuple[str, str]]]:
    """``calibrations_from_values`` of v1 messages."""
    return calibrations_from_values([calibration_values(m) for m in messages])


def calibrations_from_values(
    values: Iterable[CalibrationValues],
) -> tuple[Calibrations, list[tuple[str, str]]]:
    """The usable calibrations, in camera enum order, and ``(camera name, reason)`` for each
    one left out."""
    kept: dict[int, CalibrationValues] = {}
    problems = []
    for cal in values:
        known = cal.name in CameraName.Name.values() and cal.name != CameraName.UNKNOWN
        name = CameraName.Name.Name(cal.name) if known else ""
        reason = _problem(cal, set(kept)) if name else f"unknown camera enum {cal.name}"
        if reason:
            problems.append((name or str(cal.name), reason))
            continue
        kept[cal.name] = cal
    cams = [kept[k] for k in sorted(kept)]
    extrinsic = np.array([list(c.extrinsic) for c in cams], dtype=float)
    calibrations = Calibrations(
        camera=np.array([CameraName.Name.Name(c.name) for c in cams], dtype=object),
        intrinsic=np.array([list(c.intrinsic) for c in cams], dtype=float).reshape(-1, 9),
        extrinsic=extrinsic.reshape(-1, 4, 4),
        width=np.array([c.width for c in cams], dtype=np.int64),
        height=np.array([c.height for c in cams], dtype=np.int64),
    )
    return calibrations, problems


def segment_calibrations(frames: Iterable[Frame]) -> tuple[Calibrations, list[tuple[str, str]]]:
    """The calibrations of a segment's frames (from the first frame that has any)."""
    for frame in frames:
        if frame.context.camera_calibrations:
            return calibrations_from_messages(frame.context.camera_calibrations)
    return calibrations_from_messages([])


@dataclass(frozen=True)
class CameraTables:
    """A segment's rows of the ``calibrations`` and ``camera_boxes`` tables (split excluded),
    and ``(camera, reason)`` for each calibration left out (its camera has no boxes)."""

    calibrations: dict[str, object]
    camera_boxes: dict[str, object]
    problems: list[tuple[str, str]]


def camera_tables(
    records: SegmentRecords, frames: Iterable[Frame], preview_width: int
) -> CameraTables:
    """The camera tables of one segment: its calibrations (from ``frames``' context) and every
    laser label of ``records`` projected into every camera it is visible in, with boxes also
    in the pixels of previews ``preview_width`` wide (as the ``images`` table's)."""
    for frame in frames:
        if frame.context.camera_calibrations:
            values = [calibration_values(c) for c in frame.context.camera_calibrations]
            return camera_tables_of(records, values, preview_width)
    return camera_tables_of(records, [], preview_width)


def camera_tables_of(
    records: SegmentRecords, values: Iterable[CalibrationValues], preview_width: int
) -> CameraTables:
    """``camera_tables`` from a segment's calibrations as plain values."""
    calibrations, problems = calibrations_from_values(values)
    return CameraTables(
        calibrations=calibration_columns(records.segment, calibrations),
        camera_boxes=camera_box_columns(
            records.segment, records.inputs, calibrations, preview_width
        ),
        problems=problems,
    )
