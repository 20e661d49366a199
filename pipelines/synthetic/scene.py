"""The synthetic world's state, as the simulator hands it to the renderer and the writer.

Everything here is in the *global* frame (x east, y north, z up, metres) unless a name says
otherwise. The simulator (world.py) produces a ``Segment``; the renderer (render.py) draws a
``SceneFrame`` through the cameras of cameras.py; the writer (writer.py) turns both into Waymo
``Frame`` messages and the ground-truth sidecar.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Label.Type values of the proto.
TYPE_UNKNOWN, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_CYCLIST = 0, 1, 2, 3, 4

LIGHT_RED, LIGHT_YELLOW, LIGHT_GREEN = "red", "yellow", "green"


@dataclass(frozen=True)
class Road:
    """A road of two directions sampled along its centreline.

    The centreline divides the directions; traffic drives on the right. Same-direction lanes
    lie to the right of the centreline at lateral offsets ``-(k + 0.5) * lane_width_m`` for
    lane k = 0 (innermost) .. n_lanes - 1; oncoming lanes mirror them to the left.
    """

    xy: np.ndarray  # (N, 2) centreline points, global frame, metres, ~1 m apart
    heading_rad: np.ndarray  # (N,) direction of travel of the right-hand lanes
    s_m: np.ndarray  # (N,) arc length from the start, metres
    curvature_per_m: np.ndarray  # (N,) signed curvature, left turn positive
    lane_width_m: float
    n_lanes: int  # lanes in the ego's direction (2-3)
    n_oncoming_lanes: int

    def lateral_offset_m(self, lane: float) -> float:
        """Lateral offset of the centre of same-direction lane ``lane`` (right is negative)."""
        return -(lane + 0.5) * self.lane_width_m


@dataclass
class Actor:
    """One object in the scene at one instant (global frame)."""

    id: str  # stable across the frames of a segment
    type: int  # Label.Type
    center: np.ndarray  # (3,) box centre, metres
    length_m: float  # extent along the heading
    width_m: float
    height_m: float
    heading_rad: float  # global yaw of the box's +x (its front)
    velocity: np.ndarray  # (3,) m/s
    accel: np.ndarray  # (3,) m/s^2
    brake_light: bool = False  # rear lights lit bright (vehicles)
    indicator: int = 0  # +1 left / -1 right indicator lamps lit in this frame, 0 none
    beacon: bool = False  # an amber roof beacon (a slow works vehicle)
    color_bgr: tuple[int, int, int] = (128, 128, 128)
    parked: bool = False


@dataclass
class TrafficLight:
    """A signal head over the ego's direction of travel at a junction."""

    position: np.ndarray  # (3,) the light head, metres
    facing_rad: float  # the direction the lamps face (towards approaching traffic)
    state: str  # LIGHT_RED | LIGHT_YELLOW | LIGHT_GREEN


@dataclass
class SceneFrame:
    """The world at one camera trigger."""

    timestamp_micros: int
    ego_pose: np.ndarray  # (4, 4) vehicle frame -> global frame
    ego_velocity: np.ndarray  # (3,) m/s, global frame
    ego_accel: np.ndarray  # (3,) m/s^2, global frame
    ego_yaw_rate: float  # rad/s
    actors: list[Actor] = field(default_factory=list)
    lights: list[TrafficLight] = field(default_factory=list)


@dataclass
class GroundTruth:
    """What the ETL must recover, one row per frame (never written into the tars)."""

    lead_id: list[str]  # "" where no lead car
    accel_long_mps2: np.ndarray  # (T,) ego's true acceleration along its heading
    accel_lat_mps2: np.ndarray  # (T,) ego's true acceleration to its left
    light_state_ahead: list[str]  # "none" | LIGHT_RED | LIGHT_YELLOW | LIGHT_GREEN
    curvature_per_m: np.ndarray  # (T,) road curvature at the ego
    # Added with the simulator (world.py); defaults keep older constructors working. All (T,).
    # Ego speed (m/s), yaw rate (rad/s, left positive) and its own brake lights.
    speed_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yaw_rate_radps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    brake_light: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # The lead: bumper-to-bumper gap along the lane (m), speed (m/s), lateral offset from the
    # centre of the ego's lane (m, left positive), NaN without a lead; its brake lights.
    lead_gap_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lead_speed_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lead_lane_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lead_brake_light: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # Ego front bumper to the stop line of the light ahead (m), NaN where there is none.
    light_distance_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    on_curve: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # |curvature| > 1e-3
    scenario: str = ""  # the lead car's scripted behaviour (world.SCENARIOS)
    # Camera-only cues (cues.py), per frame: each flag is true while its cue is visible and
    # the policy reacts to it, or will once its reaction time has passed; and the cue the
    # policy's command follows ('' for none).
    cue_light: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    cue_far_queue: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    cue_indicator: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    cue_brake_light: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    policy_reacting_to: list[str] = field(default_factory=list)


@dataclass
class Segment:
    """One 20 s drive: the road, the frames and the ground truth."""

    context_name: str
    time_of_day: str  # "Day" | "Dawn/Dusk" | "Night"
    weather: str  # "sunny" | "rain"
    location: str  # e.g. "location_sf"
    road: Road
    frames: list[SceneFrame]
    truth: GroundTruth
    # The junctions' lights as they ran (signals.Signal, actuated ones with their change
    # times; not typed here: signals.py imports this module); each frame's ``lights`` are
    # their heads, one per lane of the car's direction, in this order.
    signals: list = field(default_factory=list)
