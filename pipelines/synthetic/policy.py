"""The hidden car-following policy of the synthetic Waymo car, and the driver model of traffic.

Everything a learner must recover lives here: an Intelligent Driver Model (Treiber et al.,
2000) with per-segment parameters, which reacts to the gap and closing speed of the lead car
and to four cues that only the camera images show (no label or numeric feature carries them):

- ``brake_light``: the lead's brake lights; it brakes *early*, as if the lead were slower;
- ``light``: a red or yellow traffic light, a standing obstacle at its stop line;
- ``far_queue``: a stopped queue or slow vehicle in its lane beyond the labels' range; it
  eases off (stops accelerating and slows, ``ease_off``);
- ``indicator``: a car in the next lane blinking towards its lane; it opens the gap: it lifts
  off and brakes at its own courtesy rate (``yield_gap``), following that car as if it were
  already the lead where that brakes harder.

The last three it reacts to after its reaction time (cues.py keeps those delays). Commands pass
through a pedal model: the brake lights follow the driver's foot at once, while the
acceleration follows the command with a lag and a jerk limit, so an image shows a braking
manoeuvre before any velocity does.

All quantities are scalars or numpy arrays along the vehicle's own path (longitudinal):
speeds in m/s, accelerations in m/s^2, gaps bumper to bumper in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Hard physical bounds of every simulated acceleration (m/s^2): braking beyond ~0.8 g or
# accelerating beyond ~0.3 g is out of reach of the cars modelled here.
MAX_DECEL_MPS2 = 7.5
MAX_ACCEL_MPS2 = 3.0
# Brake-light hysteresis on the commanded acceleration (m/s^2): the foot moves to the brake
# pedal below the first, off it above the second; mild decelerations are coasting.
BRAKE_ON_MPS2 = -0.6
BRAKE_OFF_MPS2 = -0.2
STOPPED_MPS = 0.05  # below this a car holding a non-positive command keeps its brakes on
# The Waymo car reacts to a stop line (red light) from this distance (metres), fading in from
# 75% of it so that the command never jumps as a light comes into range.
LIGHT_RANGE_M = 150.0
# Names of the camera-only cues (the truth sidecar's ``policy_reacting_to`` values).
CUE_LIGHT, CUE_FAR_QUEUE, CUE_INDICATOR, CUE_BRAKE_LIGHT = (
    "light",
    "far_queue",
    "indicator",
    "brake_light",
)
CUES = (CUE_LIGHT, CUE_FAR_QUEUE, CUE_INDICATOR, CUE_BRAKE_LIGHT)
_LEAD = "lead"  # the plain lead car: numbers show it, so it is not a cue


@dataclass(frozen=True)
class DriverParams:
    """One driver's car-following parameters (IDM names in brackets)."""

    desired_speed_mps: float  # [v0] on a straight, free road
    time_headway_s: float  # [T]
    min_gap_m: float  # [s0] at standstill, bumper to bumper
    max_accel_mps2: float  # [a]
    comfort_decel_mps2: float  # [b]
    pedal_tau_s: float  # lag of the acceleration behind the command
    jerk_limit_mps3: float  # most the acceleration changes per second
    brake_anticipation_mps: float  # speed drop assumed of a lead car whose brake lights are on
    yellow_decel_mps2: float  # stops at yellow when it can do so with at most this deceleration
    noise_std_mps2: float  # std of the driver's acceleration noise (Ornstein-Uhlenbeck)
    noise_tau_s: float  # correlation time of that noise
    perception_range_m: float  # gap beyond which a lead car is not reacted to
    curve_lat_accel_mps2: float  # lateral acceleration the driver accepts on curves
    reaction_s: float  # from a light's change, a far queue or an indicator to the reaction
    sight_range_m: float  # gap within which a stopped queue or slow vehicle is noticed
    ease_decel_mps2: float  # how hard it eases off for one
    yield_decel_mps2: float  # how hard it brakes to open the gap for a car indicating to cut in


def sample_ego_params(rng: np.random.Generator, speed_limit_mps: float) -> DriverParams:
    """A Waymo car's policy for one segment: cautious, smooth, and different every segment."""
    return DriverParams(
        desired_speed_mps=speed_limit_mps * rng.uniform(0.95, 1.1),
        time_headway_s=rng.uniform(1.0, 2.0),
        min_gap_m=rng.uniform(2.0, 4.0),
        max_accel_mps2=rng.uniform(1.0, 2.0),
        comfort_decel_mps2=rng.uniform(1.5, 3.0),
        pedal_tau_s=rng.uniform(0.25, 0.45),
        jerk_limit_mps3=rng.uniform(5.0, 8.0),
        brake_anticipation_mps=rng.uniform(2.0, 5.0),
        yellow_decel_mps2=rng.uniform(2.5, 4.0),
        noise_std_mps2=rng.uniform(0.05, 0.2),
        noise_tau_s=rng.uniform(0.5, 2.0),
        perception_range_m=rng.uniform(55.0, 65.0),
        curve_lat_accel_mps2=rng.uniform(1.5, 2.5),
        reaction_s=rng.uniform(0.4, 1.0),
        sight_range_m=rng.uniform(130.0, 150.0),
        ease_decel_mps2=rng.uniform(1.0, 2.0),
        yield_decel_mps2=rng.uniform(1.2, 2.0),
    )


def idm_free(v: np.ndarray, v0: np.ndarray, a_max: np.ndarray, b_free: np.ndarray) -> np.ndarray:
    """Free-road acceleration: IDM's ``a (1 - (v / v0)^4)`` below the desired speed ``v0``,
    and a speed-tracking deceleration (at most ``b_free``) above it, which keeps a desired
    speed of zero (a scripted stop) well defined."""
    v0_safe = np.maximum(v0, 0.1)
    below = a_max * (1.0 - (np.minimum(v, v0_safe) / v0_safe) ** 4)
    above = -np.minimum(b_free, 0.8 * (v - v0))
    # Strictly below: a car standing at a desired speed of zero holds (0), never creeps off.
    return np.where(v < v0, below, above)


def idm_interaction(
    v: np.ndarray,
    dv: np.ndarray,
    gap_m: np.ndarray,
    params_s0: np.ndarray,
    params_t: np.ndarray,
    a_max: np.ndarray,
    b: np.ndarray,
) -> np.ndarray:
    """IDM's interaction term ``-a (s* / s)^2`` (<= 0) for closing speed ``dv = v - v_lead``.

    An infinite gap gives 0; gaps are floored at 0.1 m so that contact gives a large finite
    braking command rather than a division by zero.
    """
    s_star = params_s0 + np.maximum(0.0, v * params_t + v * dv / (2.0 * np.sqrt(a_max * b)))
    return -a_max * (s_star / np.maximum(gap_m, 0.1)) ** 2


def must_stop_for_light(
    state: str, distance_m: np.ndarray, v: np.ndarray, accept_decel_mps2: np.ndarray | float
) -> np.ndarray:
    """Whether drivers ``distance_m`` before a stop line treat it as a standing obstacle.

    Red: stop unless it is physically too late. Yellow: stop where it can be done with at most
    ``accept_decel_mps2``, else drive through (the yellow lasts long enough to clear).
    Past the line (negative distance) or at green: no.
    """
    distance_m = np.asarray(distance_m, dtype=float)
    if state == "green":
        return np.zeros(distance_m.shape, dtype=bool)
    decel = MAX_DECEL_MPS2 if state == "red" else accept_decel_mps2
    v = np.asarray(v, dtype=float)
    return (distance_m >= 0.0) & (distance_m > v * v / (2.0 * decel))


@dataclass(frozen=True)
class Seen:
    """What the Waymo car's policy reacts to at one step, its reaction delays applied.

    Gaps are bumper to bumper along the lane (m, ``inf`` when absent), speeds m/s.
    """

    lead_gap_m: float = np.inf
    lead_speed_mps: float = 0.0
    lead_brake_light: bool = False
    stop_line_gap_m: float = np.inf  # a red (or stoppable yellow) light's stop line
    far_gap_m: float = np.inf  # a stopped queue or slow vehicle it eases off for
    far_speed_mps: float = 0.0
    merger_gap_m: float = np.inf  # a car in the next lane indicating towards the ego lane
    merger_speed_mps: float = 0.0


STOP_LINE_HEADWAY_S = 0.3  # the IDM time headway the policy keeps to a stop line
# Easing off for a far queue: this many times the deceleration that would just match its
# speed this far (m) behind it, at most the driver's ease_decel_mps2.
EASE_FACTOR = 1.6
EASE_MARGIN_M = 30.0


def ego_terms(p: DriverParams, v: float, seen: Seen) -> dict[str, float]:
    """The policy's following terms (m/s^2, <= 0) by what causes them: ``lead`` (or
    ``brake_light`` while the lead's brake lights are on), ``light`` and ``indicator``.

    A lead whose brake lights are on is treated as if it were already
    ``brake_anticipation_mps`` slower, which brakes before the closing speed shows; its
    interaction fades out between 75% and 100% of the perception range and a stop line's
    between 75% and 100% of ``LIGHT_RANGE_M``, so the command never jumps as one comes into
    range; a stop line is approached with ``STOP_LINE_HEADWAY_S``, not the following
    headway. An indicating car is followed as if it were the lead.
    """

    def follow(gap_m: float, dv: float, s0: float, headway_s: float = p.time_headway_s) -> float:
        return float(
            idm_interaction(v, dv, gap_m, s0, headway_s, p.max_accel_mps2, p.comfort_decel_mps2)
        )

    terms: dict[str, float] = {}
    if np.isfinite(seen.lead_gap_m):
        v_lead = seen.lead_speed_mps
        if seen.lead_brake_light:
            v_lead = max(0.0, v_lead - p.brake_anticipation_mps)
        fade = np.clip(
            (p.perception_range_m - seen.lead_gap_m) / (0.25 * p.perception_range_m), 0, 1
        )
        name = CUE_BRAKE_LIGHT if seen.lead_brake_light else _LEAD
        terms[name] = float(fade) * follow(seen.lead_gap_m, v - v_lead, p.min_gap_m)
    if np.isfinite(seen.stop_line_gap_m):
        fade = np.clip((LIGHT_RANGE_M - seen.stop_line_gap_m) / (0.25 * LIGHT_RANGE_M), 0, 1)
        # No time gap is kept to a stop line: the approach brakes near the comfortable rate.
        stop = follow(seen.stop_line_gap_m, v, 0.5, STOP_LINE_HEADWAY_S)
        terms[CUE_LIGHT] = float(fade) * stop
    if np.isfinite(seen.merger_gap_m):
        terms[CUE_INDICATOR] = follow(seen.merger_gap_m, v - seen.merger_speed_mps, p.min_gap_m)
    return terms


def ease_off(p: DriverParams, v: float, seen: Seen) -> float:
    """The acceleration (m/s^2, <= 0) the policy holds at most while it eases off for a far
    queue: ``EASE_FACTOR`` times the deceleration that matches the queue's speed
    ``EASE_MARGIN_M`` behind it, capped at ``ease_decel_mps2``; 0 without one."""
    if not np.isfinite(seen.far_gap_m):
        return 0.0
    closing = max(v * v - seen.far_speed_mps**2, 0.0)
    need = closing / (2.0 * max(seen.far_gap_m - EASE_MARGIN_M, 10.0))
    return -min(p.ease_decel_mps2, EASE_FACTOR * need)


# Opening the gap for an indicating car: it brakes at yield_decel_mps2 while the gap to that car
# is below this many times its desired following gap (s0 + T v).
YIELD_GAP_FACTOR = 1.5


def yield_gap(p: DriverParams, v: float, seen: Seen) -> float:
    """The acceleration (m/s^2, <= 0) the policy holds at most while a car indicates to cut in
    ``seen.merger_gap_m`` ahead: ``-yield_decel_mps2`` while that gap is short of
    ``YIELD_GAP_FACTOR`` times the desired gap and the car is not pulling away; 0 otherwise."""
    if not np.isfinite(seen.merger_gap_m) or seen.merger_speed_mps > v + 1.0:
        return 0.0
    desired = p.min_gap_m + p.time_headway_s * v
    return -p.yield_decel_mps2 if seen.merger_gap_m < YIELD_GAP_FACTOR * desired else 0.0


@dataclass(frozen=True)
class Decision:
    """One step of the hidden policy: the command (m/s^2), the cue that set it ('' when none
    did: a free road or a plain lead) and every cue that shaped it."""

    command_mps2: float
    governing: str
    used: frozenset[str]


def ego_decision(
    p: DriverParams, v: float, curve_speed_mps: float, seen: Seen, noise_mps2: float
) -> Decision:
    """The hidden policy: the free-road term plus the nearest constraint of ``ego_terms``,
    held below ``ease_off`` while a far queue is seen and below ``yield_gap`` while a car
    indicates to cut in, plus the driver's noise, within the physical bounds. A cue is *used*
    when its term is negative (easing, yielding: when it binds)."""
    v0 = min(p.desired_speed_mps, curve_speed_mps)
    free = float(idm_free(np.float64(v), np.float64(v0), p.max_accel_mps2, p.comfort_decel_mps2))
    terms = ego_terms(p, v, seen)
    a = free + min(terms.values(), default=0.0)
    used = {name for name, term in terms.items() if name in CUES and term < 0.0}
    name = min(terms, key=terms.__getitem__) if terms else ""
    name = name if name in used else ""
    for cue, cap in ((CUE_FAR_QUEUE, ease_off(p, v, seen)), (CUE_INDICATOR, yield_gap(p, v, seen))):
        if cap < min(a, 0.0):
            a, name = cap, cue
            used.add(cue)
    command = float(np.clip(a + noise_mps2, -MAX_DECEL_MPS2, MAX_ACCEL_MPS2))
    return Decision(command, name, frozenset(used))


def ego_command(
    p: DriverParams, v: float, curve_speed_mps: float, seen: Seen, noise_mps2: float
) -> float:
    """The hidden policy's commanded acceleration (m/s^2, along the heading): ``ego_decision``."""
    return ego_decision(p, v, curve_speed_mps, seen, noise_mps2).command_mps2


def pedal_step(
    a: np.ndarray, a_cmd: np.ndarray, dt_s: float, tau_s: np.ndarray, jerk_mps3: np.ndarray
) -> np.ndarray:
    """The acceleration one step later: a first-order lag behind the command, jerk-limited."""
    step = (a_cmd - a) * np.minimum(dt_s / tau_s, 1.0)
    step = np.clip(step, -jerk_mps3 * dt_s, jerk_mps3 * dt_s)
    return np.clip(a + step, -MAX_DECEL_MPS2, MAX_ACCEL_MPS2)


def brake_light_step(lit: np.ndarray, a_cmd: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Brake lights after this step's command: on with the foot on the pedal (hysteresis),
    and kept on by a car standing still with a non-positive command."""
    pressing = np.where(lit, a_cmd < BRAKE_OFF_MPS2, a_cmd < BRAKE_ON_MPS2)
    holding = (v < STOPPED_MPS) & (a_cmd <= 0.05)
    return pressing | holding
