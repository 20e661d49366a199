"""Frames of reference: poses, rotations, box footprints and the path (arc) frame.

Frames (waymo-format.md):
- vehicle frame: x forward, y left, z up, right-handed, metres; moves with the car.
- global frame: the fixed world frame of a segment, metres.
A pose ``POSE`` (4, 4) maps the vehicle frame to the global frame: a point becomes
``p_global = POSE[:3, :3] @ p_vehicle + POSE[:3, 3]``; a direction (velocity, acceleration)
uses only the rotation block: ``v_global = POSE[:3, :3] @ v_vehicle``.

All functions broadcast over leading axes: a stack of poses ``(T, 4, 4)`` goes with vectors
``(T, 3)``; index poses with a label's frame index (``pose[label_frame]``) to pair them with
labels. Pure functions, no I/O.
"""

from __future__ import annotations

import numpy as np

# Below this |curvature| (1/m) the arc frame is the straight frame: s = x, d = y. The arc's
# own formulas are stable down to 0 except for s = phi / kappa, which needs the switch.
_STRAIGHT_CURVATURE_PER_M = 1e-12


def rotation(pose: np.ndarray) -> np.ndarray:
    """The rotation block ``(..., 3, 3)`` of vehicle→global poses ``(..., 4, 4)``."""
    return np.asarray(pose, dtype=float)[..., :3, :3]


def translation(pose: np.ndarray) -> np.ndarray:
    """The vehicle origin in the global frame ``(..., 3)`` (metres) of poses ``(..., 4, 4)``."""
    return np.asarray(pose, dtype=float)[..., :3, 3]


def vehicle_to_global_direction(pose: np.ndarray, v_vehicle: np.ndarray) -> np.ndarray:
    """Rotate directions ``(..., 3)`` from the vehicle frame into the global frame.

    For velocities (m/s) and accelerations (m/s^2): no translation.
    """
    return np.einsum("...ij,...j->...i", rotation(pose), np.asarray(v_vehicle, dtype=float))


def global_to_vehicle_direction(pose: np.ndarray, v_global: np.ndarray) -> np.ndarray:
    """Rotate directions ``(..., 3)`` from the global frame into the vehicle frame of ``pose``.

    The inverse of a rotation is its transpose, hence the swapped einsum indices.
    """
    return np.einsum("...ji,...j->...i", rotation(pose), np.asarray(v_global, dtype=float))


def vehicle_to_global_point(pose: np.ndarray, p_vehicle: np.ndarray) -> np.ndarray:
    """Map points ``(..., 3)`` (metres) from the vehicle frame into the global frame."""
    return vehicle_to_global_direction(pose, p_vehicle) + translation(pose)


def global_to_vehicle_point(pose: np.ndarray, p_global: np.ndarray) -> np.ndarray:
    """Map points ``(..., 3)`` (metres) from the global frame into the vehicle frame of ``pose``."""
    return global_to_vehicle_direction(pose, np.asarray(p_global, dtype=float) - translation(pose))


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """The global→vehicle transforms ``(..., 4, 4)`` of vehicle→global poses ``(..., 4, 4)``.

    Uses ``[R | t]^-1 = [R^T | -R^T t]`` (exact for rigid transforms, no matrix inversion).
    """
    r = rotation(pose)
    r_t = np.swapaxes(r, -1, -2)
    out = np.zeros(np.shape(pose), dtype=float)
    out[..., :3, :3] = r_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", r_t, translation(pose))
    out[..., 3, 3] = 1.0
    return out


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi) radians (the Label.Box heading convention)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_pose(pose: np.ndarray) -> np.ndarray:
    """Yaw ``(...)`` in radians, [-pi, pi]: the angle of the vehicle's +x in the global x-y plane.

    Counter-clockwise (towards global +y) positive; roll and pitch are ignored.
    """
    r = rotation(pose)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def pose_from_yaw(yaw_rad: np.ndarray, position: np.ndarray | None = None) -> np.ndarray:
    """Vehicle→global poses ``(..., 4, 4)`` of a car with yaw ``(...)`` (rad) at ``position``.

    ``position`` ``(..., 3)`` is the vehicle origin in the global frame (metres; default 0).
    No roll or pitch.
    """
    yaw = np.asarray(yaw_rad, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (4, 4), dtype=float)
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    out[..., 3, 3] = 1.0
    if position is not None:
        out[..., :3, 3] = np.asarray(position, dtype=float)
    return out


def box_footprint_corners(
    center_xy: np.ndarray, length_m: np.ndarray, width_m: np.ndarray, heading_rad: np.ndarray
) -> np.ndarray:
    """The four corners ``(N, 4, 2)`` of oriented boxes' ground footprints, metres.

    ``center_xy`` ``(N, 2)``, ``length_m`` (extent along the box's own x, its heading),
    ``width_m`` (along its own y) and ``heading_rad`` (rotation of the frame's +x to the box
    front) ``(N,)``; the corners come out in the frame the centres are given in (for Waymo
    laser labels: the vehicle frame). Order, counter-clockwise: front-left, rear-left,
    rear-right, front-right.
    """
    center = np.asarray(center_xy, dtype=float)
    half_l = 0.5 * np.asarray(length_m, dtype=float)
    half_w = 0.5 * np.asarray(width_m, dtype=float)
    local_x = np.stack([half_l, -half_l, -half_l, half_l], axis=-1)  # (N, 4) box frame
    local_y = np.stack([half_w, half_w, -half_w, -half_w], axis=-1)
    c = np.cos(np.asarray(heading_rad, dtype=float))[..., None]
    s = np.sin(np.asarray(heading_rad, dtype=float))[..., None]
    x = center[..., 0:1] + c * local_x - s * local_y
    y = center[..., 1:2] + s * local_x + c * local_y
    return np.stack([x, y], axis=-1)


def sample_polygon_boundary(corners: np.ndarray, samples_per_edge: int) -> np.ndarray:
    """Points ``(N, V * samples_per_edge, 2)`` along the edges of polygons ``(N, V, 2)``.

    Edge i runs from corner i to corner i + 1 (cyclic); its samples sit at fractions
    k / samples_per_edge, k = 0 .. samples_per_edge - 1, so the corners are included and the
    points stay in boundary order (they form a polygon again). Same frame and units as
    ``corners``.
    """
    if samples_per_edge < 1:
        raise ValueError(f"samples_per_edge must be >= 1, got {samples_per_edge}")
    p0 = np.asarray(corners, dtype=float)
    p1 = np.roll(p0, -1, axis=-2)
    frac = np.arange(samples_per_edge, dtype=float) / samples_per_edge  # (K,)
    pts = p0[..., :, None, :] + frac[:, None] * (p1 - p0)[..., :, None, :]  # (N, V, K, 2)
    return pts.reshape(pts.shape[:-3] + (pts.shape[-3] * samples_per_edge, 2))


def path_coordinates(
    xy: np.ndarray, curvature_per_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc (path) coordinates of vehicle-frame points: the circle the car is driving on.

    The path starts at the vehicle origin, tangent to +x, with signed constant curvature
    ``kappa`` (1/m, left turn positive): ``p(s) = (sin(kappa s) / kappa, (1 - cos(kappa s)) /
    kappa)``. For points ``xy`` ``(..., 2)`` (vehicle frame, metres) and ``curvature_per_m``
    broadcastable to ``(...)``, returns

    - ``s`` ``(...)``: arc length (m) along the path to the foot of the point's normal,
    - ``d`` ``(...)``: signed offset (m) from the path, left positive (the radial distance to
      the circle),
    - ``phi`` ``(...)``: the turning angle (rad) at ``s``, ``kappa * s`` in (-pi, pi]; beyond
      |phi| = pi the foot wraps round to the other side of the circle.

    With kappa = 0 this is ``s = x, d = y, phi = 0``.
    """
    p = np.asarray(xy, dtype=float)
    x, y = p[..., 0], p[..., 1]
    kappa = np.broadcast_to(np.asarray(curvature_per_m, dtype=float), x.shape)
    phi = np.arctan2(kappa * x, 1.0 - kappa * y)
    rho = np.hypot(kappa * x, 1.0 - kappa * y)  # distance to the centre in units of 1/|kappa|
    # d = (1 - rho) / kappa, rewritten to avoid the cancellation as kappa -> 0.
    d = (2.0 * y - kappa * (x * x + y * y)) / (1.0 + rho)
    straight = np.abs(kappa) < _STRAIGHT_CURVATURE_PER_M
    s = np.where(straight, x, phi / np.where(straight, 1.0, kappa))
    return s, d, phi
