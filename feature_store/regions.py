"""Regions of interest of a camera image: where the cues a camera alone shows are, per frame.

Pure functions over the store's columns (``frames``, ``camera_boxes``, ``calibrations``), no
I/O; the ETL cuts the crops with them (pipelines/crops.py) and anything that reads the
``regions`` table can recompute a crop's box from the same rows. Boxes are ``x0, y0, x1, y1``
in full-image pixels (x right, y down), whole numbers, inside the image; a frame without the
region's box is NaN (the ETL then stores no row for it).

The rules:

- **lead** (brake lights, indicators): the corrected front car's box (``frames.front_id``) in
  this camera's ``camera_boxes`` row of that frame, padded by ``LEAD_PAD`` of its width and
  height on each side, grown to the crop's aspect (square) about its centre, shifted into the
  image and, where it is larger than the image, shrunk about its centre to fit (aspect kept).
  No front car, or a front car not visible in the camera: no box.
- **path bands**: the bounds of the projections of a stretch of the car's path (its
  ``Band``: from ``s_m[0]`` to ``s_m[1]`` along it, from ``d_m[0]`` to ``d_m[1]`` to its left,
  from ``z_m[0]`` to ``z_m[1]`` above the ground), grown to the crop's aspect and fitted into
  the image as the lead's. The path is the arc of the frame's ``path_curvature_per_m`` from
  the vehicle frame's origin (on the ground under the rear axle) along its +x; the projection
  is feature_store/camera.py's (the calibration's distortion included), points behind the
  camera's near plane left out. No projected point in the image, or no curvature (NaN):
  no box. A band follows the car's path *now*: where the road's curvature changes within its
  range, the lane can leave it by more than its lateral margin.

  - **ahead** (traffic lights, far queues; 4:1): 60-160 m out, 6 m to either side (the car's
    lane and most of each next one), up to 7.5 m (a signal head 5.5 m up, its housing).
  - **next_left**, **next_right** (indicators of cars about to cut in; 3:2): 10-40 m out,
    1-6 m to the left (right) of the path (the next lane, and a car already moving over),
    up to 2.5 m (a car or a van).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from feature_store.camera import (
    INTRINSIC_NAMES,
    NEAR_M,
    Calibrations,
    project_to_pixels,
    vehicle_to_camera,
)

LEAD_PAD = 0.15  # of the box's width (height) added on each side
_BAND_STEP_M = 5.0  # sampling along the path: a band's bounds follow the arc


@dataclass(frozen=True)
class Band:
    """A stretch of the car's path, metres: ``s_m`` along it (from the vehicle frame's
    origin), ``d_m`` to its left (negative: right), ``z_m`` above the ground; each (lo, hi)."""

    s_m: tuple[float, float]
    d_m: tuple[float, float]
    z_m: tuple[float, float]


@dataclass(frozen=True)
class Region:
    """One region: its name (the ``regions`` table's ``region``), crop size in pixels and,
    for a region of the path, its ``Band`` (None: the lead car's box)."""

    name: str
    width_px: int
    height_px: int
    band: Band | None = None

    @property
    def aspect(self) -> float:
        return self.width_px / self.height_px


LEAD = Region("lead", 64, 64)
AHEAD = Region("ahead", 256, 64, Band((60.0, 160.0), (-6.0, 6.0), (0.0, 7.5)))
NEXT_LEFT = Region("next_left", 96, 64, Band((10.0, 40.0), (1.0, 6.0), (0.0, 2.5)))
NEXT_RIGHT = Region("next_right", 96, 64, Band((10.0, 40.0), (-6.0, -1.0), (0.0, 2.5)))
REGIONS: dict[str, Region] = {r.name: r for r in (LEAD, AHEAD, NEXT_LEFT, NEXT_RIGHT)}
# The cameras regions are cut from: the path bands are the front camera's view of the road.
REGION_CAMERAS = ("FRONT",)


def fit_box(boxes: np.ndarray, aspect: float, pad: float, width: int, height: int) -> np.ndarray:
    """Boxes ``(N, 4)`` padded by ``pad`` of their size on each side, grown about their centre
    to ``aspect`` (width / height), shrunk (aspect kept) where larger than the ``width`` x
    ``height`` image, shifted into it and rounded to whole pixels (at least 1 px each way).
    NaN rows stay NaN."""
    b = np.asarray(boxes, dtype=float).reshape(-1, 4)
    cx, cy = (b[:, 0] + b[:, 2]) / 2.0, (b[:, 1] + b[:, 3]) / 2.0
    w = (b[:, 2] - b[:, 0]) * (1.0 + 2.0 * pad)
    h = (b[:, 3] - b[:, 1]) * (1.0 + 2.0 * pad)
    w, h = np.maximum(w, h * aspect), np.maximum(h, w / aspect)
    shrink = np.minimum(1.0, np.minimum(width / w, height / h))
    w, h = w * shrink, h * shrink
    cx = np.clip(cx, w / 2.0, width - w / 2.0)
    cy = np.clip(cy, h / 2.0, height - h / 2.0)
    with np.errstate(invalid="ignore"):
        x0 = np.clip(np.round(cx - w / 2.0), 0, width - 1)
        y0 = np.clip(np.round(cy - h / 2.0), 0, height - 1)
        x1 = np.clip(np.maximum(x0 + 1, np.round(cx + w / 2.0)), 1, width)
        y1 = np.clip(np.maximum(y0 + 1, np.round(cy + h / 2.0)), 1, height)
    return np.stack([x0, y0, x1, y1], axis=1)


def lead_boxes(
    front_id: np.ndarray,
    box_frame: np.ndarray,
    box_label: np.ndarray,
    boxes: np.ndarray,
    width: int,
    height: int,
) -> np.ndarray:
    """The lead crop's box ``(F, 4)`` of each of F frames (``front_id`` ``(F,)`` str, '' when
    none) from one camera's ``camera_boxes`` rows: their ``frame_index`` ``box_frame``,
    ``label_id`` ``box_label`` and ``x0, y0, x1, y1`` ``boxes`` ``(R, 4)``, full-image pixels
    of a ``width`` x ``height`` image. NaN where the frame has no front car in the camera."""
    front = np.asarray(front_id, dtype=object)
    frame = np.asarray(box_frame, dtype=np.int64)
    label = np.asarray(box_label, dtype=object)
    inside = (frame >= 0) & (frame < len(front))
    hit = np.zeros(len(frame), dtype=bool)
    hit[inside] = (front[frame[inside]] == label[inside]) & (label[inside] != "")
    out = np.full((len(front), 4), np.nan)
    out[frame[hit]] = np.asarray(boxes, dtype=float).reshape(-1, 4)[hit]
    return fit_box(out, LEAD.aspect, LEAD_PAD, width, height)


def path_points(curvature_per_m: np.ndarray, band: Band) -> np.ndarray:
    """Vehicle-frame points ``(F, P, 3)`` (metres) of ``band``'s edges along each of F frames'
    path arcs (curvature ``(F,)``, 1/m, left positive): its lateral and vertical extremes,
    every ``_BAND_STEP_M`` along the arc (a straight segment projects to a straight one, so
    these bound its projection)."""
    k = np.asarray(curvature_per_m, dtype=float).reshape(-1, 1)  # (F, 1)
    n = max(2, int(np.ceil((band.s_m[1] - band.s_m[0]) / _BAND_STEP_M)) + 1)
    s = np.linspace(*band.s_m, n)[None, :]  # (1, S) arc length
    theta = k * s  # heading along the arc
    # sin(t)/k and (1 - cos t)/k written without dividing by k (straight for k = 0).
    x = s * np.sinc(theta / np.pi)
    y = 0.5 * k * s**2 * np.sinc(theta / (2.0 * np.pi)) ** 2
    pts = []
    for d in band.d_m:
        px, py = x - d * np.sin(theta), y + d * np.cos(theta)
        for z in band.z_m:
            pts.append(np.stack([px, py, np.full_like(px, z)], axis=-1))  # (F, S, 3)
    return np.concatenate(pts, axis=1)


def band_boxes(
    region: Region, curvature_per_m: np.ndarray, calibration: Calibrations
) -> np.ndarray:
    """The box ``(F, 4)`` of path band ``region`` in each frame of path curvature
    ``curvature_per_m`` ``(F,)`` (1/m, left positive) in the one camera of ``calibration``;
    NaN where no point of the band projects into the image."""
    if region.band is None:
        raise ValueError(f"region {region.name!r} is not a band of the path")
    w, h = int(calibration.width[0]), int(calibration.height[0])
    pts = path_points(curvature_per_m, region.band)  # (F, P, 3)
    cam = vehicle_to_camera(pts, calibration.extrinsic)  # (1, F, P, 3)
    px = project_to_pixels(cam, calibration.intrinsic)[0]  # (F, P, 2)
    front = cam[0, ..., 0] >= NEAR_M
    lo = np.where(front[..., None], px, np.inf).min(axis=1)
    hi = np.where(front[..., None], px, -np.inf).max(axis=1)
    lo = np.clip(lo, 0.0, [w, h])
    hi = np.clip(hi, 0.0, [w, h])
    box = np.concatenate([lo, hi], axis=1)
    box[~np.all(hi > lo, axis=1)] = np.nan
    return fit_box(box, region.aspect, 0.0, w, h)


def camera_calibration(calibrations: Mapping[str, object], camera: str) -> Calibrations | None:
    """The ``Calibrations`` of ``camera`` from the ``calibrations`` table's columns (one row
    per camera), or None when the camera has no row."""
    names = list(calibrations["camera"])
    if camera not in names:
        return None
    i = names.index(camera)
    intrinsic = [float(np.asarray(calibrations[n])[i]) for n in INTRINSIC_NAMES]
    return Calibrations(
        camera=np.array([camera], dtype=object),
        intrinsic=np.array([intrinsic]),
        extrinsic=np.asarray(calibrations["extrinsic"][i], dtype=float).reshape(1, 4, 4),
        width=np.array([int(np.asarray(calibrations["width"])[i])]),
        height=np.array([int(np.asarray(calibrations["height"])[i])]),
    )


def region_boxes(
    camera: str,
    regions: tuple[str, ...],
    frames: Mapping[str, object],
    camera_boxes: Mapping[str, object],
    calibrations: Mapping[str, object],
) -> dict[str, np.ndarray]:
    """Region name -> boxes ``(F, 4)`` of ``camera`` in each of a segment's F frames, from its
    ``frames``, ``camera_boxes`` and ``calibrations`` columns (as the store holds them; only
    ``front_id``, ``path_curvature_per_m`` and the boxes' keys and edges are read). Every box
    is NaN for a camera without a calibration."""
    n = len(frames["front_id"])
    cal = camera_calibration(calibrations, camera)
    if cal is None:
        return {r: np.full((n, 4), np.nan) for r in regions}
    w, h = int(cal.width[0]), int(cal.height[0])
    out = {}
    for name in regions:
        if name not in REGIONS:
            raise ValueError(f"unknown region {name!r}; regions are {sorted(REGIONS)}")
        if name == LEAD.name:
            mine = np.asarray(camera_boxes["camera"], dtype=object) == camera
            edges = np.stack([np.asarray(camera_boxes[e], float)[mine]
                              for e in ("x0", "y0", "x1", "y1")], axis=1)  # fmt: skip
            out[name] = lead_boxes(
                np.asarray(frames["front_id"], dtype=object),
                np.asarray(camera_boxes["frame_index"])[mine],
                np.asarray(camera_boxes["label_id"], dtype=object)[mine],
                edges, w, h,
            )  # fmt: skip
        else:
            curvature = np.asarray(frames["path_curvature_per_m"], dtype=float)
            out[name] = band_boxes(REGIONS[name], curvature, cal)
    return out
