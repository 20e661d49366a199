"""Waymo's camera model: 3D laser labels projected to 2D boxes in every camera of a frame.

Pure functions over numpy arrays, no I/O; the ETL, tests and the video all use them. The facts
are docs/waymo-format.md's:

- A camera's calibration is nine intrinsics ``f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3`` and an
  extrinsic 4x4 that maps the *camera* frame to the *vehicle* frame.
- The camera frame has x along the optical axis (forward), y left, z up. A point there projects
  to ``u = -y/x``, ``v = -z/x``; with ``r2 = u^2 + v^2`` and ``d = 1 + k1 r2 + k2 r2^2 +
  k3 r2^3``: ``u' = u d + 2 p1 u v + p2 (r2 + 2 u^2)``, ``v' = v d + p1 (r2 + 2 v^2) +
  2 p2 u v``, and the pixel is ``(f_u u' + c_u, f_v v' + c_v)`` (x right, y down, full-image
  pixels). Rolling shutter is ignored (a few pixels for a slow car).
- A label's 2D box is the bounds of its 8 projected 3D box corners, clipped to the image.

Two cases the plain model gets wrong are handled here. A box that reaches behind the camera is
cut at a near plane (camera-frame ``x = NEAR_M``) and the crossing points of its edges are
projected with the corners in front, so its box reaches the image edge as the box does. And the
radial polynomial folds back beyond the radius where ``r d(r^2)`` stops growing, which would put
a point far outside the field of view inside the image: such points are pulled in to that
radius (``fold_radius``), which for real lenses lies outside the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feature_store.features import SegmentInputs
from feature_store.geometry import box_footprint_corners

INTRINSIC_NAMES = ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")
NEAR_M = 0.05  # near plane, camera-frame x (metres): box parts closer than this are cut away

# The 12 edges of a box as corner index pairs; corners 0-3 are the bottom footprint (in
# box_footprint_corners' order), 4-7 the same corners at the top.
_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6],
     [3, 7]]
)  # fmt: skip


@dataclass(frozen=True)
class Calibrations:
    """A segment's camera calibrations, C cameras, as Waymo's ``CameraCalibration`` holds them.

    - ``camera`` ``(C,)`` str (object array): the CameraName enum name, e.g. ``FRONT``.
    - ``intrinsic`` ``(C, 9)``: f_u, f_v, c_u, c_v (pixels), k1, k2, p1, p2, k3 (unitless).
    - ``extrinsic`` ``(C, 4, 4)``: camera frame -> vehicle frame, metres.
    - ``width``, ``height`` ``(C,)`` int: the image size, pixels.
    """

    camera: np.ndarray
    intrinsic: np.ndarray
    extrinsic: np.ndarray
    width: np.ndarray
    height: np.ndarray

    @property
    def n_cameras(self) -> int:
        return len(self.camera)


def box_corners(center: np.ndarray, size: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """The 8 corners ``(N, 8, 3)`` of 3D boxes, in the frame the centres are given in.

    ``center`` ``(N, 3)`` m; ``size`` ``(N, 3)`` m: length (along the box's heading), width,
    height; ``heading_rad`` ``(N,)``: rotation of the frame's +x to the box front about z (for
    laser labels: the vehicle frame). Corners 0-3 are the bottom face, 4-7 the top face above
    them.
    """
    center = np.asarray(center, dtype=float).reshape(-1, 3)
    size = np.asarray(size, dtype=float).reshape(-1, 3)
    foot = box_footprint_corners(center[:, :2], size[:, 0], size[:, 1], heading_rad)  # (N, 4, 2)
    half_h = 0.5 * size[:, 2:3]  # (N, 1)
    z = np.concatenate(
        [np.repeat(center[:, 2:3] - half_h, 4, axis=1), np.repeat(center[:, 2:3] + half_h, 4, 1)],
        axis=1,
    )  # (N, 8)
    xy = np.concatenate([foot, foot], axis=1)  # (N, 8, 2)
    return np.concatenate([xy, z[..., None]], axis=2)


def vehicle_to_camera(points_vehicle: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """Vehicle-frame points ``(..., 3)`` into each camera's frame: ``(C, ..., 3)``, metres.

    ``extrinsic`` ``(C, 4, 4)`` maps camera to vehicle, so its inverse is applied.
    """
    inv = np.linalg.inv(np.asarray(extrinsic, dtype=float))  # (C, 4, 4) vehicle -> camera
    p = np.asarray(points_vehicle, dtype=float)
    n_cam = len(inv)
    # One (M, 3) x (3, 3C) product for all cameras (a batched 3x3 matmul is far slower).
    rot = inv[:, :3, :3].transpose(2, 0, 1).reshape(3, 3 * n_cam)  # [j, c*3 + i] = R_c[i, j]
    out = (p.reshape(-1, 3) @ rot).reshape(-1, n_cam, 3).transpose(1, 0, 2) + inv[:, None, :3, 3]
    return out.reshape((n_cam,) + p.shape)


def fold_radius(intrinsic: np.ndarray) -> np.ndarray:
    """Per camera ``(C,)``: the undistorted radius sqrt(u^2 + v^2) beyond which the radial
    model ``r d(r^2)`` stops growing (inf when it grows for every radius, e.g. no distortion).

    It is the smallest positive root ``s`` of ``1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3`` in
    ``s = r^2``.
    """
    k = np.asarray(intrinsic, dtype=float).reshape(-1, 9)
    out = np.full(len(k), np.inf)
    for i, (k1, k2, k3) in enumerate(k[:, [4, 5, 8]]):
        roots = np.roots(np.trim_zeros([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0], "f"))
        real = roots[np.abs(roots.imag) < 1e-12].real
        real = real[real > 0.0]
        if len(real):
            out[i] = np.sqrt(real.min())
    return out


def _per_row(values: np.ndarray, ndim: int) -> np.ndarray:
    """``(R,)`` values shaped ``(R, 1, ..., 1)`` to broadcast against ``ndim``-d point arrays."""
    return values.reshape((len(values),) + (1,) * (ndim - 1))


def _pixels(p: np.ndarray, k: np.ndarray, fold: np.ndarray) -> np.ndarray:
    """Pixels ``(R, ..., 2)`` of camera-frame points ``(R, ..., 3)``; row r has intrinsics
    ``k[r]`` (9) and fold radius ``fold[r]``."""
    f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = (_per_row(k[:, i], p.ndim - 1) for i in range(9))
    # A point at x = 0 gives inf/NaN pixels (never an error): callers mask such points out.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = -p[..., 1] / p[..., 0]
        v = -p[..., 2] / p[..., 0]
        pull = np.minimum(1.0, _per_row(fold, p.ndim - 1) / np.hypot(u, v))
        pull = np.where(np.isfinite(pull), pull, 1.0)
        u, v = u * pull, v * pull
        r2 = u * u + v * v
        d = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        ud = u * d + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u)
        vd = v * d + p1 * (r2 + 2.0 * v * v) + 2.0 * p2 * u * v
        return np.stack([f_u * ud + c_u, f_v * vd + c_v], axis=-1)


def project_to_pixels(points_camera: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Pixels ``(C, ..., 2)`` (x right, y down) of camera-frame points ``(C, ..., 3)``, metres.

    Waymo's model with distortion; the caller keeps only points with camera-frame x > 0 (others
    give meaningless pixels, never an error). Points beyond ``fold_radius`` are pulled in to it.
    """
    k = np.asarray(intrinsic, dtype=float).reshape(-1, 9)
    return _pixels(np.asarray(points_camera, dtype=float), k, fold_radius(k))


def _bounds(px: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the min and max ``(R, 2)`` of pixels ``(R, K, 2)`` where ``valid`` ``(R, K)``."""
    lo = np.where(valid[..., None], px, np.inf).min(axis=1)
    hi = np.where(valid[..., None], px, -np.inf).max(axis=1)
    return lo, hi


def project_boxes(
    center: np.ndarray,
    size: np.ndarray,
    heading_rad: np.ndarray,
    calibrations: Calibrations,
) -> tuple[np.ndarray, np.ndarray]:
    """Every box in every camera: ``(boxes (C, N, 4), visible (C, N))``.

    Inputs are N laser-label boxes in the vehicle frame (as ``box_corners``). ``boxes`` holds
    ``x0, y0, x1, y1`` in full-image pixels (x right, y down), clipped to ``[0, width] x
    [0, height]``; ``visible`` is False where no part of the box lies in front of the camera or
    its clipped box is empty (the box is wholly outside the image), and such boxes are NaN.
    """
    corners = box_corners(center, size, heading_rad)  # (N, 8, 3) vehicle frame
    cam = vehicle_to_camera(corners, calibrations.extrinsic)  # (C, N, 8, 3)
    n_cam, n = cam.shape[:2]
    front = cam[..., 0] >= NEAR_M  # (C, N, 8)
    # Only pairs with a corner in front of the camera are projected, and only those with
    # corners on both sides of the near plane get the crossings of their edges.
    ci, ni = np.nonzero(front.any(axis=2))  # P pairs
    k = np.asarray(calibrations.intrinsic, dtype=float)
    fold = fold_radius(k)
    lo, hi = _bounds(_pixels(cam[ci, ni], k[ci], fold[ci]), front[ci, ni])  # (P, 2)
    cut = np.flatnonzero(~front[ci, ni].all(axis=1))  # S pairs among the P
    if len(cut):
        pts = cam[ci[cut], ni[cut]]  # (S, 8, 3)
        a, b = pts[:, _EDGES[:, 0]], pts[:, _EDGES[:, 1]]  # (S, 12, 3)
        da, db = a[..., 0] - NEAR_M, b[..., 0] - NEAR_M
        crosses = (da < 0.0) != (db < 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(crosses, da / (da - db), 0.0)
        crossing = a + t[..., None] * (b - a)
        crossing[..., 0] = NEAR_M
        c_lo, c_hi = _bounds(_pixels(crossing, k[ci[cut]], fold[ci[cut]]), crosses)
        lo[cut] = np.minimum(lo[cut], c_lo)
        hi[cut] = np.maximum(hi[cut], c_hi)
    limit = np.stack([calibrations.width[ci], calibrations.height[ci]], axis=1).astype(float)
    lo = np.clip(lo, 0.0, limit)
    hi = np.clip(hi, 0.0, limit)
    shown = np.all(hi > lo, axis=1)
    boxes = np.full((n_cam, n, 4), np.nan)
    boxes[ci[shown], ni[shown]] = np.concatenate([lo, hi], axis=1)[shown]
    visible = np.zeros((n_cam, n), dtype=bool)
    visible[ci[shown], ni[shown]] = True
    return boxes, visible


def preview_size(width: np.ndarray, height: np.ndarray, preview_width: int) -> np.ndarray:
    """The ``(..., 2)`` width and height (pixels) of a preview of a ``width`` x ``height``
    image: ``preview_width`` wide, never upscaled, aspect ratio kept (pipelines/previews.py)."""
    w = np.asarray(width, dtype=np.int64)
    h = np.asarray(height, dtype=np.int64)
    out_w = np.minimum(preview_width, w)
    out_h = np.maximum(1, np.round(h * out_w / w).astype(np.int64))
    return np.stack([out_w, out_h], axis=-1)


def to_preview(
    boxes: np.ndarray, width: np.ndarray, height: np.ndarray, preview_width: int
) -> np.ndarray:
    """Boxes ``(..., 4)`` ``x0, y0, x1, y1`` from full-image pixels of images ``width`` x
    ``height`` (broadcast against ``boxes[..., 0]``) to preview pixels of ``preview_size``."""
    size = preview_size(width, height, preview_width)
    scale = size / np.stack([np.asarray(width), np.asarray(height)], axis=-1)  # (..., 2)
    return np.asarray(boxes, dtype=float) * np.concatenate([scale, scale], axis=-1)


def calibration_columns(segment: str, calibrations: Calibrations) -> dict[str, object]:
    """The ``calibrations`` table's columns (schema.CALIBRATIONS, split excluded): one row per
    camera of ``segment``."""
    c = calibrations
    cols: dict[str, object] = {"segment": [segment] * c.n_cameras, "camera": list(c.camera)}
    for i, name in enumerate(INTRINSIC_NAMES):
        cols[name] = c.intrinsic[:, i].astype(float)
    cols["extrinsic"] = [row.tolist() for row in c.extrinsic.reshape(-1, 16)]
    cols["width"] = c.width.astype(np.int32)
    cols["height"] = c.height.astype(np.int32)
    return cols


def camera_box_columns(
    segment: str, inputs: SegmentInputs, calibrations: Calibrations, preview_width: int
) -> dict[str, object]:
    """The ``camera_boxes`` table's columns (schema.CAMERA_BOXES, split excluded).

    One row per laser label of ``inputs`` (boxes in the vehicle frame of their frame) per camera
    it is visible in, in label order, then calibration order; boxes in full-image
    and in preview pixels (previews ``preview_width`` wide, as the ``images`` table's).
    """
    boxes, visible = project_boxes(
        inputs.box_center, inputs.box_size, inputs.box_heading, calibrations
    )
    lab_i, cam_i = np.nonzero(visible.T)  # in label order (labels come in frame order)
    full = boxes[cam_i, lab_i]  # (R, 4)
    w, h = calibrations.width[cam_i], calibrations.height[cam_i]
    preview = to_preview(full, w, h, preview_width)
    frame = np.asarray(inputs.label_frame, dtype=np.int64)[lab_i]
    cols: dict[str, object] = {
        "segment": [segment] * len(cam_i),
        "timestamp_micros": np.asarray(inputs.timestamp_micros, dtype=np.int64)[frame],
        "frame_index": frame.astype(np.int32),
        "camera": list(calibrations.camera[cam_i]),
        "label_id": list(np.asarray(inputs.label_id, dtype=object)[lab_i]),
        "type": np.asarray(inputs.label_type)[lab_i].astype(np.int32),
    }
    for j, name in enumerate(("x0", "y0", "x1", "y1")):
        cols[name] = full[:, j]
        cols[f"preview_{name}"] = preview[:, j]
    return cols
