"""Time handling and kinematics of one segment: dt, gaps, accelerations, yaw rate, curvature.

Frames are in time order; ``t_micros`` ``(T,)`` int64 are Frame.timestamp_micros. Waymo
frames are nominally 0.1 s apart (10 Hz).

Time breaks. A frame t > 0 is a *break* when the step from frame t - 1 is not a normal one:
- ``duplicate_timestamp``: dt = 0 (the same instant twice); a velocity difference over it
  would be 0/0 or x/0;
- ``time_gap``: dt > ``gap_factor`` × nominal dt (1.5 × 0.1 s by default), frames missing.
Frame 0 and every break start a new *run* of evenly sampled frames. A velocity difference is
taken only inside a run; at a run's first frame the acceleration is 0, the paper's a_0 = 0
convention applied to each run, and the break flags say where windows must be cut (a window
may not span a break). Nothing becomes inf or NaN. Time going backwards is an error: callers
sort frames first.
"""

from __future__ import annotations

import numpy as np

from feature_store.geometry import wrap_angle, yaw_from_pose

NOMINAL_DT_S = 0.1
GAP_FACTOR = 1.5
# Below this forward speed (m/s) the path's curvature yaw_rate / speed is noise (0/0 at a
# standstill): the path is taken straight.
MIN_SPEED_FOR_CURVATURE_MPS = 1.0
# 1 / (10 m): tighter than any road turn a car follows another on.
MAX_CURVATURE_PER_M = 0.1


def dt_seconds(t_micros: np.ndarray) -> np.ndarray:
    """Seconds ``(T,)`` from the previous frame; 0.0 at frame 0 (there is no previous one).

    Raises ValueError when timestamps decrease (frames must be sorted by time).
    """
    t = np.asarray(t_micros, dtype=np.int64)
    step = np.diff(t, prepend=t[:1]) if t.size else t  # integer micros: exact
    if np.any(step < 0):
        raise ValueError("timestamps decrease: sort the frames by timestamp_micros first")
    return step.astype(float) * 1e-6


def duplicate_timestamp(t_micros: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: frame t > 0 has the same timestamp as frame t - 1."""
    t = np.asarray(t_micros, dtype=np.int64)
    out = np.zeros(t.shape, dtype=bool)
    out[1:] = t[1:] == t[:-1]
    return out


def time_gap(
    t_micros: np.ndarray, nominal_dt_s: float = NOMINAL_DT_S, gap_factor: float = GAP_FACTOR
) -> np.ndarray:
    """``(T,)`` bool: frame t > 0 comes more than ``gap_factor * nominal_dt_s`` after t - 1."""
    # Compared in integer microseconds so that a step of exactly the threshold is no gap.
    threshold_micros = round(gap_factor * nominal_dt_s * 1e6)
    return np.round(dt_seconds(t_micros) * 1e6) > threshold_micros


def run_start(
    t_micros: np.ndarray, nominal_dt_s: float = NOMINAL_DT_S, gap_factor: float = GAP_FACTOR
) -> np.ndarray:
    """``(T,)`` bool: frame 0, duplicate timestamps and frames after a gap start a run."""
    out = duplicate_timestamp(t_micros) | time_gap(t_micros, nominal_dt_s, gap_factor)
    if out.size:
        out[0] = True
    return out


def run_index(
    t_micros: np.ndarray, nominal_dt_s: float = NOMINAL_DT_S, gap_factor: float = GAP_FACTOR
) -> np.ndarray:
    """``(T,)`` int64: 0-based index of the run each frame belongs to (windows stay in one)."""
    return np.cumsum(run_start(t_micros, nominal_dt_s, gap_factor)).astype(np.int64) - 1


def acceleration_from_velocity(
    t_micros: np.ndarray,
    v: np.ndarray,
    nominal_dt_s: float = NOMINAL_DT_S,
    gap_factor: float = GAP_FACTOR,
) -> np.ndarray:
    """The paper's velocity difference a_t = (v_t - v_{t-1}) / dt, with the real dt.

    ``v`` ``(T, ...)`` is any velocity series (m/s) in one fixed frame of reference; the result
    ``(T, ...)`` is in m/s^2 in that same frame. a = 0 at frame 0 and at every run start
    (duplicate timestamp or time gap, see the module docstring), never inf or NaN from dt.
    Note: differencing vehicle-frame velocities of successive frames mixes two frames; difference
    in the global frame and rotate the result instead.
    """
    vel = np.asarray(v, dtype=float)
    dt = dt_seconds(t_micros)
    start = run_start(t_micros, nominal_dt_s, gap_factor)
    dv = np.zeros_like(vel)
    dv[1:] = vel[1:] - vel[:-1]
    safe_dt = np.where(start, 1.0, dt)  # dt > 0 wherever start is False
    shape = (-1,) + (1,) * (vel.ndim - 1)
    a = dv / safe_dt.reshape(shape)
    return np.where(start.reshape(shape), 0.0, a)


def _fill_from_neighbours(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``x`` ``(T,)`` with invalid entries replaced by the last valid one before them, or, for
    leading invalid entries, the first valid one. All zeros when nothing is valid."""
    if not np.any(valid):
        return np.zeros_like(x, dtype=float)
    idx = np.where(valid, np.arange(x.size), -1)
    last = np.maximum.accumulate(idx)
    last = np.where(last < 0, np.argmax(valid), last)
    return x[last]


def yaw_rate_from_pose(t_micros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Yaw rate ``(T,)`` (rad/s, counter-clockwise positive) from successive pose yaws / dt.

    Backward difference of the wrapped yaw change over the real dt; frame 0 and duplicate
    timestamps (dt = 0) take the nearest valid neighbour's value.
    """
    yaw = yaw_from_pose(pose)
    dt = dt_seconds(t_micros)
    dyaw = np.zeros_like(yaw)
    dyaw[1:] = wrap_angle(yaw[1:] - yaw[:-1])
    valid = dt > 0
    rate = dyaw / np.where(valid, dt, 1.0)
    return _fill_from_neighbours(rate, valid)


def velocity_from_pose(t_micros: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Velocity ``(T, 3)`` (m/s, global frame) from successive pose positions / dt, for frames
    that carry no measured velocity (a v2 segment without camera images).

    Backward difference over the real dt, as ``yaw_rate_from_pose``: frame 0 and duplicate
    timestamps (dt = 0) take the nearest valid neighbour's value; NaN for fewer than two
    distinct timestamps (nothing to difference).
    """
    position = np.asarray(pose, dtype=float)[:, :3, 3]
    dt = dt_seconds(t_micros)
    valid = dt > 0
    if not np.any(valid):
        return np.full(position.shape, np.nan)
    step = np.zeros_like(position)
    step[1:] = position[1:] - position[:-1]
    v = step / np.where(valid, dt, 1.0)[:, None]
    return np.stack([_fill_from_neighbours(v[:, k], valid) for k in range(3)], axis=1)


def resolve_yaw_rate(
    t_micros: np.ndarray, pose: np.ndarray, yaw_rate_rps: np.ndarray | None = None
) -> np.ndarray:
    """Yaw rate ``(T,)`` (rad/s): the given Velocity.w_z where finite, else from the poses."""
    from_pose = yaw_rate_from_pose(t_micros, pose)
    if yaw_rate_rps is None:
        return from_pose
    given = np.asarray(yaw_rate_rps, dtype=float)
    return np.where(np.isfinite(given), given, from_pose)


def path_curvature(
    speed_long_mps: np.ndarray,
    yaw_rate_rps: np.ndarray,
    min_speed_mps: float = MIN_SPEED_FOR_CURVATURE_MPS,
    max_curvature_per_m: float = MAX_CURVATURE_PER_M,
) -> np.ndarray:
    """Curvature ``(T,)`` (1/m, left turn positive) of the car's path: yaw rate / speed.

    ``speed_long_mps`` is the forward speed (vehicle frame x). Below ``min_speed_mps``
    (including reversing) the path is taken straight (0); |kappa| is clamped to
    ``max_curvature_per_m``.
    """
    v = np.asarray(speed_long_mps, dtype=float)
    w = np.asarray(yaw_rate_rps, dtype=float)
    moving = v >= min_speed_mps
    kappa = np.where(moving, w / np.where(moving, v, 1.0), 0.0)
    return np.clip(kappa, -max_curvature_per_m, max_curvature_per_m)
