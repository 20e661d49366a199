"""The one definition of every per-frame feature: one segment's inputs in, feature columns out.

The Beam pipeline, the dataset builder and the HTTP server all call these functions, so a
feature cannot mean two things. Three groups of columns, each a dict of name → ``(T,)`` array:

- ``kinematic_columns``: time handling and the car's own motion, in both frames.
- ``paper_features``: the seed paper's 12 features exactly as its authors computed them, their
  mixed frames kept on purpose so the paper's table can be rerun (PAPER.md), plus the paper
  detector's ``paper_front_found`` / ``paper_front_id``. Only their acceleration helper's sign
  error is not copied.
- ``corrected_features``: the front car from the path-following detector, everything in the
  car's vehicle frame at that frame.
- ``signal_features``: the traffic signal ahead on the car's lane, from a map's lanes and its
  signals' states (Motion dataset scenarios only; NaN, stored as NULL, without one).

Where no front car is found, every front-car quantity is 0 and ``*_found`` False (the paper's
convention); ``*_id`` is "". Frames of reference: "global" is the segment's world frame,
"vehicle" the car's own frame at that frame (x forward, y left, z up); see geometry.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feature_store import front_car as fc
from feature_store import kinematics as kin
from feature_store import signals as sg
from feature_store.geometry import (
    global_to_vehicle_direction,
    vehicle_to_global_direction,
    yaw_from_pose,
)

PAPER_FEATURES = (
    "vx", "vy", "vz", "dx", "dy", "vfx", "vfy", "vfz", "afx", "afy", "afz", "num_v_labels",
)  # fmt: skip
PAPER_TARGETS = ("ax", "ay", "az")


@dataclass(frozen=True)
class SegmentInputs:
    """One segment's frames (T, sorted by time) and its labels flattened over frames (N).

    Frames:
    - ``timestamp_micros`` ``(T,)`` int64, Frame.timestamp_micros.
    - ``pose`` ``(T, 4, 4)`` vehicle→global (Frame.pose).
    - ``velocity_global`` ``(T, 3)`` m/s, global frame: the car's own velocity, the FRONT
      camera image's Velocity (v_x, v_y, v_z).
    - ``yaw_rate`` ``(T,)`` rad/s or None: Velocity.w_z; NaN where unknown (then from poses).
    Labels:
    - ``label_frame`` ``(N,)`` int, the frame index of each label.
    - ``label_id`` ``(N,)`` str (object array), Label.id, stable across frames.
    - ``label_type`` ``(N,)`` int, Label.Type (1 vehicle).
    - ``box_center`` ``(N, 3)`` m, vehicle frame of the label's frame.
    - ``box_size`` ``(N, 3)`` m: length (box x), width (box y), height.
    - ``box_heading`` ``(N,)`` rad, rotation of the vehicle's +x to the box front.
    - ``label_speed``, ``label_accel`` ``(N, 3)`` m/s and m/s^2: Label.Metadata, the object's
      own motion expressed in the vehicle frame of its frame.
    """

    timestamp_micros: np.ndarray
    pose: np.ndarray
    velocity_global: np.ndarray
    label_frame: np.ndarray
    label_id: np.ndarray
    label_type: np.ndarray
    box_center: np.ndarray
    box_size: np.ndarray
    box_heading: np.ndarray
    label_speed: np.ndarray
    label_accel: np.ndarray
    yaw_rate: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, n = self.n_frames, len(self.label_frame)
        expected = {
            "pose": (t, 4, 4),
            "velocity_global": (t, 3),
            "label_id": (n,),
            "label_type": (n,),
            "box_center": (n, 3),
            "box_size": (n, 3),
            "box_heading": (n,),
            "label_speed": (n, 3),
            "label_accel": (n, 3),
        }
        if self.yaw_rate is not None:
            expected["yaw_rate"] = (t,)
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"{name} has shape {got}, expected {shape}")
        frame = np.asarray(self.label_frame)
        if n and (frame.min() < 0 or frame.max() >= t):
            raise ValueError(f"label_frame outside 0..{t - 1}")

    @property
    def n_frames(self) -> int:
        """T, the number of frames."""
        return len(self.timestamp_micros)


@dataclass(frozen=True)
class FeatureParams:
    """Parameters of the feature definitions (recipes name them; defaults are the project's).

    ``tolerance_m``: lateral half-width of both detectors (m); the paper compares 0 and 1.
    ``corridor_range_m``: how far the corrected corridor reaches along the path (m).
    ``samples_per_edge``, ``bend_to_heading_rad``: see front_car.corridor_hits.
    ``paper_ignore_heading``: the authors' axis-aligned box test (their defect), off by default.
    ``ego_front_offset_m``: vehicle-frame x of the car's own front bumper (m), subtracted from
    the path distance to give ``front_gap_m``.
    """

    tolerance_m: float = fc.DEFAULT_TOLERANCE_M
    corridor_range_m: float = fc.DEFAULT_CORRIDOR_RANGE_M
    samples_per_edge: int = fc.DEFAULT_SAMPLES_PER_EDGE
    bend_to_heading_rad: float = fc.DEFAULT_BEND_TO_HEADING_RAD
    paper_ignore_heading: bool = False
    ego_front_offset_m: float = 0.0
    nominal_dt_s: float = kin.NOMINAL_DT_S
    gap_factor: float = kin.GAP_FACTOR
    min_speed_for_curvature_mps: float = kin.MIN_SPEED_FOR_CURVATURE_MPS
    max_curvature_per_m: float = kin.MAX_CURVATURE_PER_M


_DEFAULT = FeatureParams()


def _front_ids(label_id: np.ndarray, front: fc.FrontCar) -> np.ndarray:
    """``(T,)`` object array of the front car's Label.id, "" where none."""
    ids = np.asarray(label_id, dtype=object)
    out = np.full(front.found.shape, "", dtype=object)
    out[front.found] = ids[front.label_index[front.found]]
    return out


def _gather(values: np.ndarray, front: fc.FrontCar) -> np.ndarray:
    """Per-label ``values`` ``(N, ...)`` picked for each frame's front car, 0 where none."""
    vals = np.asarray(values, dtype=float)
    out = np.zeros((front.found.size,) + vals.shape[1:], dtype=float)
    out[front.found] = vals[front.label_index[front.found]]
    return out


def kinematic_columns(
    inputs: SegmentInputs, params: FeatureParams = _DEFAULT
) -> dict[str, np.ndarray]:
    """The car's own motion and the time handling, ``(T,)`` each.

    - ``dt_s``: s since the previous frame (0 at frame 0); ``duplicate_timestamp``,
      ``time_gap``, ``run_start`` (bool) and ``run_index`` (int): kinematics' time breaks.
    - ``vx vy vz`` m/s, global frame: the FRONT camera Velocity (the paper's own velocity).
    - ``ax ay az`` m/s^2, global frame: the paper's targets, velocity difference over the real
      dt, 0 at every run start.
    - ``speed_long_mps``, ``speed_lat_mps`` m/s and ``accel_long_mps2``, ``accel_lat_mps2``
      m/s^2: the same velocity and acceleration rotated into the vehicle frame at t (forward,
      left). The acceleration is differenced in the global frame first: differencing
      vehicle-frame velocities of two frames would mix two frames.
    - ``yaw_rate_rps`` rad/s (Velocity.w_z, else from poses) and ``path_curvature_per_m`` 1/m
      (left positive), the curvature the corrected detector follows.
    """
    t = inputs.timestamp_micros
    v_global = np.asarray(inputs.velocity_global, dtype=float)
    a_global = kin.acceleration_from_velocity(t, v_global, params.nominal_dt_s, params.gap_factor)
    v_vehicle = global_to_vehicle_direction(inputs.pose, v_global)
    a_vehicle = global_to_vehicle_direction(inputs.pose, a_global)
    yaw_rate = kin.resolve_yaw_rate(t, inputs.pose, inputs.yaw_rate)
    kappa = kin.path_curvature(
        v_vehicle[:, 0], yaw_rate, params.min_speed_for_curvature_mps, params.max_curvature_per_m
    )
    return {
        "dt_s": kin.dt_seconds(t),
        "duplicate_timestamp": kin.duplicate_timestamp(t),
        "time_gap": kin.time_gap(t, params.nominal_dt_s, params.gap_factor),
        "run_start": kin.run_start(t, params.nominal_dt_s, params.gap_factor),
        "run_index": kin.run_index(t, params.nominal_dt_s, params.gap_factor),
        "vx": v_global[:, 0],
        "vy": v_global[:, 1],
        "vz": v_global[:, 2],
        "ax": a_global[:, 0],
        "ay": a_global[:, 1],
        "az": a_global[:, 2],
        "speed_long_mps": v_vehicle[:, 0],
        "speed_lat_mps": v_vehicle[:, 1],
        "accel_long_mps2": a_vehicle[:, 0],
        "accel_lat_mps2": a_vehicle[:, 1],
        "yaw_rate_rps": yaw_rate,
        "path_curvature_per_m": kappa,
    }


def num_vehicle_labels(
    n_frames: int, label_frame: np.ndarray, label_type: np.ndarray
) -> np.ndarray:
    """``(T,)`` int64: TYPE_VEHICLE labels in each frame (the paper's num_v_labels)."""
    vehicle = np.asarray(label_type) == fc.TYPE_VEHICLE
    frames = np.asarray(label_frame, dtype=np.int64)[vehicle]
    return np.bincount(frames, minlength=n_frames).astype(np.int64)


def paper_features(
    inputs: SegmentInputs, params: FeatureParams = _DEFAULT
) -> dict[str, np.ndarray]:
    """The paper's 12 features as its authors computed them, ``(T,)`` each, plus detection.

    - ``vx vy vz`` m/s, global: own velocity (FRONT camera Velocity).
    - ``dx dy`` m, vehicle frame: the front box centre (paper detector).
    - ``vfx vfy vfz`` m/s, global: the front box's metadata speed rotated into the global frame,
      minus the own velocity (a relative velocity).
    - ``afx afy afz`` m/s^2, global: (vf_t - vf_{t-1}) / dt over the whole series, 0 at run
      starts, then 0 where no front car. Kept as the authors had it: at a change of front car
      (or its first frame) the difference jumps.
    - ``num_v_labels``: vehicle labels in the frame.
    - ``paper_front_found`` bool, ``paper_front_id`` Label.id ("" where none).
    Mixed frames (dx, dy vehicle; velocities global) are the paper's, reproduced on purpose.
    """
    t_count = inputs.n_frames
    t = inputs.timestamp_micros
    front = fc.detect_front_paper(
        t_count,
        inputs.label_frame,
        inputs.label_type,
        inputs.box_center,
        inputs.box_size,
        inputs.box_heading,
        params.tolerance_m,
        None,
        params.paper_ignore_heading,
    )
    v_own = np.asarray(inputs.velocity_global, dtype=float)
    centre = _gather(inputs.box_center, front)
    speed_vehicle = _gather(inputs.label_speed, front)
    vf = vehicle_to_global_direction(inputs.pose, speed_vehicle) - v_own
    vf[~front.found] = 0.0
    af = kin.acceleration_from_velocity(t, vf, params.nominal_dt_s, params.gap_factor)
    af[~front.found] = 0.0
    return {
        "vx": v_own[:, 0],
        "vy": v_own[:, 1],
        "vz": v_own[:, 2],
        "dx": centre[:, 0],
        "dy": centre[:, 1],
        "vfx": vf[:, 0],
        "vfy": vf[:, 1],
        "vfz": vf[:, 2],
        "afx": af[:, 0],
        "afy": af[:, 1],
        "afz": af[:, 2],
        "num_v_labels": num_vehicle_labels(t_count, inputs.label_frame, inputs.label_type),
        "paper_front_found": front.found,
        "paper_front_id": _front_ids(inputs.label_id, front),
    }


def corrected_features(
    inputs: SegmentInputs,
    params: FeatureParams = _DEFAULT,
    kinematics: dict[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Front-car quantities from the path-following detector, vehicle frame at t, ``(T,)`` each.

    - ``front_found`` bool, ``front_id`` Label.id ("" where none).
    - ``front_dx_m``, ``front_dy_m`` m: the front box centre.
    - ``front_gap_m`` m: arc length from the car's origin to where the corridor enters the front
      footprint (its rear bumper, approximately), minus ``params.ego_front_offset_m``.
    - ``front_speed_long_mps``, ``front_speed_lat_mps`` m/s: the front car's own velocity
      (metadata) along the car's heading and to its left.
    - ``front_rel_speed_long_mps``, ``front_rel_speed_lat_mps`` m/s: that minus the car's own
      (``speed_long_mps``, ``speed_lat_mps``); negative long = closing in.
    - ``front_accel_long_mps2``, ``front_accel_lat_mps2`` m/s^2: metadata acceleration.
    - ``front_rel_accel_long_mps2`` m/s^2: that minus the car's ``accel_long_mps2``.
    ``kinematics``: ``kinematic_columns(inputs, params)`` when the caller has it already.
    """
    k = kinematics if kinematics is not None else kinematic_columns(inputs, params)
    front = fc.detect_front_corrected(
        inputs.n_frames,
        inputs.label_frame,
        inputs.label_type,
        inputs.box_center,
        inputs.box_size,
        inputs.box_heading,
        k["path_curvature_per_m"],
        params.tolerance_m,
        params.corridor_range_m,
        params.samples_per_edge,
        params.bend_to_heading_rad,
    )
    found = front.found
    centre = _gather(inputs.box_center, front)
    speed = _gather(inputs.label_speed, front)
    accel = _gather(inputs.label_accel, front)

    def where_found(x: np.ndarray) -> np.ndarray:
        return np.where(found, x, 0.0)

    return {
        "front_found": found,
        "front_id": _front_ids(inputs.label_id, front),
        "front_dx_m": centre[:, 0],
        "front_dy_m": centre[:, 1],
        "front_gap_m": where_found(front.distance_m - params.ego_front_offset_m),
        "front_speed_long_mps": speed[:, 0],
        "front_speed_lat_mps": speed[:, 1],
        "front_rel_speed_long_mps": where_found(speed[:, 0] - k["speed_long_mps"]),
        "front_rel_speed_lat_mps": where_found(speed[:, 1] - k["speed_lat_mps"]),
        "front_accel_long_mps2": accel[:, 0],
        "front_accel_lat_mps2": accel[:, 1],
        "front_rel_accel_long_mps2": where_found(accel[:, 0] - k["accel_long_mps2"]),
    }


def segment_features(
    inputs: SegmentInputs, params: FeatureParams = _DEFAULT
) -> dict[str, np.ndarray]:
    """All columns of a segment's frames: kinematics, the paper's 12 and the corrected ones.

    Names are unique across the groups (the paper's vx vy vz are the kinematics' own).
    """
    k = kinematic_columns(inputs, params)
    return {**k, **paper_features(inputs, params), **corrected_features(inputs, params, k)}


SIGNAL_FEATURES = ("signal_ahead_state", "signal_ahead_dist_m")


def signal_features(
    inputs: SegmentInputs, signals: sg.SignalInputs | None
) -> dict[str, np.ndarray]:
    """The traffic signal ahead on the car's lane (feature_store/signals.py), ``(T,)`` float
    each, NaN for NULL.

    - ``signal_ahead_state``: ``signals.STOP_LEVEL`` of the first controlled stop point on the
      car's lane ahead within ``signals.RANGE_M``: 0 go, 1 caution, 2 stop; 0 when there is
      none within range (nothing to stop for); NaN when its state is UNKNOWN. A level rather
      than the state's code: the codes (ARROW_STOP 1 ... GO 6) are names, not an order a
      model could use; the state itself is the ``signals`` table's.
    - ``signal_ahead_dist_m`` m: its distance along the lanes from the car's position;
      ``RANGE_M`` when none is within range.
    ``signals`` None (a segment without a map: perception v1 and v2): both NaN everywhere.
    """
    t = inputs.n_frames
    if signals is None:
        return {name: np.full(t, np.nan) for name in SIGNAL_FEATURES}
    xy = inputs.pose[:, :2, 3]
    code, dist = sg.signal_ahead(signals, inputs.timestamp_micros, xy, yaw_from_pose(inputs.pose))
    return {
        "signal_ahead_state": sg.stop_level(code),
        "signal_ahead_dist_m": np.where(code == -1, sg.RANGE_M, dist),
    }
