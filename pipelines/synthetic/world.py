"""The synthetic world: roads, traffic and the 20 s drives of the Waymo car through them.

A road is a centreline of straight stretches and arcs (radius 80-400 m) with 2-3 lanes each
way; every moving thing (the Waymo car, traffic both ways, cyclists) lives in road coordinates
(``s`` along the centreline, ``d`` to its left, metres) and follows the car in front with an
IDM driver (policy.py), so nothing overlaps; positions are then mapped to the global frame.
The lead car of the Waymo car plays one of a few behaviours (cruise, slow-down, stop-and-go,
hard brake, cut-in from the next lane, cut-out to it), traffic lights at junctions cycle, and
parked cars, pedestrians and signs line the road.

All outputs are in the global frame (x, y in metres, z up, headings in radians from +x,
counter-clockwise) unless a name says otherwise; times in seconds or microseconds as named.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipelines.synthetic import policy
from pipelines.synthetic.scene import (
    LIGHT_GREEN,
    LIGHT_RED,
    LIGHT_YELLOW,
    TYPE_CYCLIST,
    TYPE_PEDESTRIAN,
    TYPE_SIGN,
    TYPE_VEHICLE,
    Actor,
    GroundTruth,
    Road,
    SceneFrame,
    Segment,
    TrafficLight,
)

FRAME_DT_S = 0.1  # 10 Hz, as the Waymo perception logs
FRAME_JITTER_MICROS = 1500  # timestamps wander this much around the 100 ms grid
WARMUP_STEPS = 40  # simulated before the first frame, so the segment opens mid-drive
ROAD_SAMPLE_M = 1.0
EGO_START_S_M = 200.0
# The Waymo car (a Chrysler Pacifica): box size, and its centre ahead of the vehicle-frame
# origin, which Waymo puts on the ground under the rear axle.
EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M = 5.2, 2.0, 1.8
EGO_CENTER_AHEAD_M = 1.6
EGO_ID = "__ego__"
# Cars overlap laterally (one follows the other) when their sides are closer than this (m).
LATERAL_MARGIN_M = 0.3
CURVE_MIN_RADIUS_M, CURVE_MAX_RADIUS_M = 80.0, 400.0
CURVE_DESIGN_LAT_ACCEL_MPS2 = 2.0  # radius of a road's sharpest curve keeps this at its speed
ON_CURVE_CURVATURE_PER_M = 1.0 / 1000.0  # |curvature| above this counts as a curve
CURVE_LOOKAHEAD_M = 60.0
RENDER_RANGE_M = 160.0  # actors farther than this from the Waymo car are left out of a frame
JUNCTION_WIDTH_M = 18.0  # stop line to the far-side stop line of the oncoming direction
SPEED_LIMITS_MPS = (11.2, 13.4, 15.6, 17.9, 20.1)  # 25, 30, 35, 40, 45 mph
SCENARIOS = ("cruise", "slow_down", "stop_and_go", "hard_brake", "cut_in", "cut_out", "free")
SCENARIO_WEIGHTS = (0.2, 0.16, 0.14, 0.14, 0.15, 0.15, 0.06)
LOCATIONS = ("location_phx", "location_sf", "location_other")
TIMES_OF_DAY = ("Day", "Dawn/Dusk", "Night")
WEATHERS = ("sunny", "rain")
# Car body colours, BGR.
PALETTE = (
    (235, 235, 235),
    (30, 30, 30),
    (160, 160, 160),
    (110, 110, 110),
    (40, 40, 170),
    (150, 70, 20),
    (40, 110, 40),
    (60, 140, 200),
    (20, 20, 90),
    (180, 170, 140),
)


# --- roads -------------------------------------------------------------------------------


def make_road(
    rng: np.random.Generator,
    length_m: float,
    speed_limit_mps: float,
    n_lanes: int,
    n_oncoming_lanes: int,
    lane_width_m: float,
) -> Road:
    """A road of alternating straight stretches and arcs, starting anywhere, heading anywhere.

    The sharpest radius is kept where a car at 1.15x the limit feels at most
    ``CURVE_DESIGN_LAT_ACCEL_MPS2``; curvature is smoothed over 30 m, which gives the arcs
    clothoid-like entries instead of a step in lateral acceleration.
    """
    n = int(length_m / ROAD_SAMPLE_M) + 1
    s = np.arange(n) * ROAD_SAMPLE_M
    kappa = np.zeros(n)
    r_min = min(
        CURVE_MAX_RADIUS_M,
        max(CURVE_MIN_RADIUS_M, (1.15 * speed_limit_mps) ** 2 / CURVE_DESIGN_LAT_ACCEL_MPS2),
    )
    pos, curved = 0.0, bool(rng.random() < 0.5)
    while pos < length_m:
        if curved:
            radius = rng.uniform(r_min, CURVE_MAX_RADIUS_M)
            arc = rng.uniform(40.0, min(220.0, radius * math.pi / 2))
            kappa[(s >= pos) & (s < pos + arc)] = rng.choice((-1.0, 1.0)) / radius
            pos += arc
        else:
            pos += rng.uniform(40.0, 250.0)
        curved = not curved
    kappa = np.convolve(np.pad(kappa, 15, mode="edge"), np.ones(31) / 31, mode="valid")
    heading0 = rng.uniform(-math.pi, math.pi)
    heading = heading0 + np.concatenate(([0.0], np.cumsum(kappa[:-1]) * ROAD_SAMPLE_M))
    mid = heading + 0.5 * kappa * ROAD_SAMPLE_M  # midpoint rule: exact on arcs
    step = np.stack([np.cos(mid[:-1]), np.sin(mid[:-1])], axis=1) * ROAD_SAMPLE_M
    origin = rng.uniform(-3000.0, 3000.0, size=2)
    xy = origin + np.concatenate((np.zeros((1, 2)), np.cumsum(step, axis=0)))
    return Road(
        xy=xy,
        heading_rad=heading,
        s_m=s,
        curvature_per_m=kappa,
        lane_width_m=lane_width_m,
        n_lanes=n_lanes,
        n_oncoming_lanes=n_oncoming_lanes,
    )


def road_point(road: Road, s_m: np.ndarray, d_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global (x, y) of road coordinates (s along the centreline, d to its left), and the
    centreline heading (rad) at s. Arrays broadcast; s is clamped to the road."""
    x = np.interp(s_m, road.s_m, road.xy[:, 0])
    y = np.interp(s_m, road.s_m, road.xy[:, 1])
    h = np.interp(s_m, road.s_m, road.heading_rad)
    return np.stack([x - d_m * np.sin(h), y + d_m * np.cos(h)], axis=-1), h


def curvature_at(road: Road, s_m: np.ndarray) -> np.ndarray:
    """Signed centreline curvature (1/m, left positive) at arc length ``s_m``."""
    return np.interp(s_m, road.s_m, road.curvature_per_m)


def _window_max(values: np.ndarray, window: int) -> np.ndarray:
    """Max of ``values[i : i + window]`` for every i (the window shortens at the end)."""
    padded = np.concatenate((values, np.full(window - 1, values[-1])))
    return np.lib.stride_tricks.sliding_window_view(padded, window).max(axis=1)


# --- identities -----------------------------------------------------------------------------


def object_id(rng: np.random.Generator) -> str:
    """A label id that looks like Waymo's: 22 characters of URL-safe base64."""
    return base64.urlsafe_b64encode(rng.bytes(16)).decode("ascii").rstrip("=")


def context_name(rng: np.random.Generator) -> str:
    """A context name like Waymo's, ``<19 digits>_<start s>_<ms>_<end s>_<ms>`` (20 s long)."""
    digits = "".join(str(int(c)) for c in rng.integers(0, 10, size=19))
    digits = str(rng.integers(1, 10)) + digits[1:]
    start = int(rng.integers(0, 9000))
    ms = int(rng.integers(0, 1000))
    return f"{digits}_{start}_{ms:03d}_{start + 20}_{ms:03d}"


# --- traffic lights -------------------------------------------------------------------------


@dataclass(frozen=True)
class Signal:
    """A signalised junction: stop line of the Waymo car's direction at ``stop_s_m`` and a
    fixed cycle (green, yellow, red, seconds) shifted by ``offset_s``. The oncoming direction
    shares the phase, its stop line ``JUNCTION_WIDTH_M`` further along."""

    stop_s_m: float
    green_s: float
    yellow_s: float
    red_s: float
    offset_s: float

    def state(self, t_s: float) -> str:
        phase = (t_s + self.offset_s) % (self.green_s + self.yellow_s + self.red_s)
        if phase < self.green_s:
            return LIGHT_GREEN
        if phase < self.green_s + self.yellow_s:
            return LIGHT_YELLOW
        return LIGHT_RED


# --- agents ---------------------------------------------------------------------------------


@dataclass
class _Agents:
    """Moving agents as parallel arrays (index 0 is the Waymo car). ``p = direction * s`` is
    progress along each agent's own direction of travel, its box centre."""

    ids: list[str]
    types: np.ndarray
    direction: np.ndarray  # +1 with the Waymo car, -1 oncoming
    p: np.ndarray
    d: np.ndarray  # lateral offset of the box centre from the centreline, left positive
    v: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    colors: list[tuple[int, int, int]]
    v_target: np.ndarray  # desired speed on a straight road
    a_max: np.ndarray
    b: np.ndarray
    b_free: np.ndarray  # deceleration used to reach a lower desired speed
    headway: np.ndarray
    s0: np.ndarray
    tau: np.ndarray
    jerk: np.ndarray
    lat_accel: np.ndarray  # accepted lateral acceleration on curves


def _vehicle_size(rng: np.random.Generator) -> tuple[float, float, float]:
    kind = rng.random()
    if kind < 0.80:  # cars
        return rng.uniform(4.2, 5.0), rng.uniform(1.75, 1.95), rng.uniform(1.4, 1.6)
    if kind < 0.94:  # SUVs and vans
        return rng.uniform(4.8, 5.4), rng.uniform(1.9, 2.1), rng.uniform(1.7, 2.0)
    return rng.uniform(8.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.4)  # trucks, buses


def _fill_lane(
    rng: np.random.Generator,
    p_lo: float,
    p_hi: float,
    speed_mps: float,
    mean_extra_gap_m: float,
    fixed: Sequence[tuple[float, float]],
    size=_vehicle_size,
) -> list[tuple[float, tuple[float, float, float]]]:
    """Vehicles (p of the box centre, size) spaced along one lane between ``p_lo`` and
    ``p_hi``, each at least a safe following gap from its neighbours and from the ``fixed``
    (p, length) vehicles already there."""
    min_gap = 2.0 + 1.2 * speed_mps
    out = []
    cursor = p_lo
    while True:
        dims = size(rng)
        p = cursor + min_gap + rng.exponential(mean_extra_gap_m) + dims[0] / 2
        if p + dims[0] / 2 > p_hi:
            return out
        cursor = p + dims[0] / 2
        if all(abs(p - fp) > (dims[0] + fl) / 2 + min_gap for fp, fl in fixed):
            out.append((p, dims))


def _lead_speed_profile(
    rng: np.random.Generator, scenario: str, t_s: np.ndarray, v_cruise: float, t_first_s: float
) -> tuple[np.ndarray, float]:
    """The lead car's desired speed (m/s) at each step time, and its braking to reach it."""
    v = v_cruise * (1 + 0.06 * np.sin(2 * np.pi * t_s / rng.uniform(8, 20) + rng.uniform(0, 6)))
    b_free = rng.uniform(1.5, 3.0)
    if scenario == "slow_down":
        t1 = t_first_s + rng.uniform(2.0, 10.0)
        t2 = t1 + rng.uniform(3.0, 7.0)
        v = np.where((t_s >= t1) & (t_s < t2), v_cruise * rng.uniform(0.3, 0.6), v)
    elif scenario == "stop_and_go":
        b_free = rng.uniform(2.0, 3.5)
        t, stopped = t_first_s + rng.uniform(0.5, 4.0), True
        v_go = rng.uniform(5.0, max(5.5, 0.8 * v_cruise))
        while t < t_s[-1]:
            dur = rng.uniform(2.0, 5.0) if stopped else rng.uniform(3.0, 6.0)
            v = np.where((t_s >= t) & (t_s < t + dur), 0.0 if stopped else v_go, v)
            t, stopped = t + dur, not stopped
    elif scenario == "hard_brake":
        b_free = rng.uniform(5.0, 7.0)
        t1 = t_first_s + rng.uniform(3.0, 12.0)
        t2 = t1 + rng.uniform(3.0, 6.0)
        v = np.where((t_s >= t1) & (t_s < t2), v_cruise * rng.uniform(0.0, 0.3), v)
    return v, b_free


# --- simulation -----------------------------------------------------------------------------


@dataclass
class _LaneChange:
    """A scripted lane change, tried from ``t_from_s`` until ``t_until_s``."""

    agent: int  # -1: a car ahead of the Waymo car in one of the lanes ``from_d``
    d_to: float
    t_from_s: float
    t_until_s: float
    length_s: float  # manoeuvre duration at the speed it starts with
    from_d: tuple[float, ...] = ()
    max_gap_m: float = 40.0  # a cut-in starts at most this far ahead of the Waymo car


def _smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosine blend 0 -> 1 over u in [0, 1] and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u), 0.5 * np.pi * np.sin(np.pi * u)


def simulate_segment(
    rng_seed: int | Sequence[int] | np.random.SeedSequence,
    n_frames: int = 199,
    *,
    scenario: str | None = None,
    time_of_day: str | None = None,
) -> Segment:
    """Simulate one segment of ``n_frames`` frames at 10 Hz; deterministic in ``rng_seed``.

    ``scenario`` (one of ``SCENARIOS``) and ``time_of_day`` are drawn when not given.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    rng = np.random.default_rng(rng_seed)
    name = context_name(rng)
    tod = time_of_day or str(rng.choice(TIMES_OF_DAY, p=(0.6, 0.15, 0.25)))
    weather = str(rng.choice(WEATHERS, p=(0.85, 0.15)))
    location = str(rng.choice(LOCATIONS, p=(0.5, 0.35, 0.15)))
    scen = scenario or str(rng.choice(SCENARIOS, p=SCENARIO_WEIGHTS))
    if scen not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scen!r}")

    n_steps = WARMUP_STEPS + n_frames
    grid = np.arange(n_steps) * 100_000
    jitter = rng.integers(-FRAME_JITTER_MICROS, FRAME_JITTER_MICROS + 1, size=n_steps)
    t0_micros = 1_550_000_000_000_000 + int(rng.integers(0, 60_000_000_000_000))
    step_micros = t0_micros + grid + jitter
    t_s = (step_micros - step_micros[0]) / 1e6
    duration_s = float(t_s[-1])

    v_lim = float(rng.choice(SPEED_LIMITS_MPS))
    n_lanes = int(rng.integers(2, 4))
    n_on = int(rng.integers(2, 4))
    lane_w = float(rng.uniform(3.4, 3.8))
    road_len = EGO_START_S_M + 2.2 * v_lim * duration_s + 400.0
    road = make_road(rng, road_len, v_lim, n_lanes, n_on, lane_w)
    kmax_fwd = _window_max(np.abs(road.curvature_per_m), int(CURVE_LOOKAHEAD_M))
    kmax_bwd = _window_max(np.abs(road.curvature_per_m)[::-1], int(CURVE_LOOKAHEAD_M))[::-1]
    edge = n_lanes * lane_w  # right road edge is at d = -edge
    edge_on = n_on * lane_w

    ego_params = policy.sample_ego_params(rng, v_lim)
    ego_lane = int(rng.integers(0, n_lanes))
    d_ego = road.lateral_offset_m(ego_lane)

    # --- signals -------------------------------------------------------------------------
    reach = EGO_START_S_M + 0.8 * v_lim * duration_s
    signals: list[Signal] = []
    n_signals = int(rng.choice((0, 1, 2), p=(0.45, 0.4, 0.15)))
    for _ in range(n_signals):
        stop_s = float(rng.uniform(EGO_START_S_M + 50.0, max(EGO_START_S_M + 60.0, reach)))
        if all(abs(stop_s - g.stop_s_m) > 80.0 for g in signals):
            green, yellow, red = rng.uniform(8, 20), 3.5, rng.uniform(8, 15)
            signals.append(Signal(stop_s, green, yellow, red, rng.uniform(0, green + yellow + red)))
    signals.sort(key=lambda g: g.stop_s_m)

    # --- moving agents -------------------------------------------------------------------
    specs: list[dict] = []

    def add(p, d, direction, dims, v, v_target, kind=TYPE_VEHICLE, **over) -> int:
        specs.append(
            dict(
                id=object_id(rng),
                type=kind,
                direction=direction,
                p=p,
                d=d,
                v=v,
                length=dims[0],
                width=dims[1],
                height=dims[2],
                color=PALETTE[int(rng.integers(len(PALETTE)))],
                v_target=v_target,
                a_max=rng.uniform(1.2, 2.5),
                b=rng.uniform(2.0, 3.0),
                b_free=2.0,
                headway=rng.uniform(1.0, 1.8),
                s0=rng.uniform(2.0, 3.5),
                tau=rng.uniform(0.25, 0.45),
                jerk=rng.uniform(5.0, 9.0),
                lat_accel=rng.uniform(1.8, 2.6),
            )
        )
        specs[-1].update(over)
        return len(specs) - 1

    density = rng.choice((45.0, 22.0, 10.0))  # mean extra gap between cars, m
    lane_speed = {k: v_lim * rng.uniform(0.75, 0.95) for k in range(n_lanes)}
    v_lead = lane_speed[ego_lane] * rng.uniform(0.8, 1.0)
    ego_dims = (EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)
    add(EGO_START_S_M, d_ego, 1, ego_dims, v_lead, ego_params.desired_speed_mps)
    specs[0]["id"] = EGO_ID
    specs[0].update(
        a_max=ego_params.max_accel_mps2,
        b=ego_params.comfort_decel_mps2,
        headway=ego_params.time_headway_s,
        s0=ego_params.min_gap_m,
        tau=ego_params.pedal_tau_s,
        jerk=ego_params.jerk_limit_mps3,
        lat_accel=ego_params.curve_lat_accel_mps2,
    )
    fixed: dict[int, list[tuple[float, float]]] = {k: [] for k in range(n_lanes)}
    fixed[ego_lane].append((EGO_START_S_M, EGO_LENGTH_M))
    if scen == "free":  # no car ahead for the first 200 m
        fixed[ego_lane].append((EGO_START_S_M + 100.0, 200.0))

    lead_i = -1
    lane_changes: list[_LaneChange] = []
    t_first = WARMUP_STEPS * FRAME_DT_S
    neighbours = [k for k in (ego_lane - 1, ego_lane + 1) if 0 <= k < n_lanes]
    if scen != "free":
        lead_dims = _vehicle_size(rng)
        base_gap = ego_params.min_gap_m + ego_params.time_headway_s * v_lead
        gap = base_gap + rng.uniform(0.0, 12.0)
        if scen == "cut_in":
            # A car in a neighbouring lane, a little slower than the Waymo car wants to go,
            # which the Waymo car comes up to; placed so that it is within the cut-in's band
            # once the cut-in may start. Which car cuts in is decided at the time (see
            # _cut_in_candidate).
            t_from = t_first + rng.uniform(0.0, 6.0)
            max_gap = rng.uniform(15.0, 30.0)
            v_cut = ego_params.desired_speed_mps - rng.uniform(1.0, 3.0)
            closing = max(ego_params.desired_speed_mps - v_cut, 0.5)
            cut_gap = max_gap + 0.8 * closing * t_from
            gap = max(gap, cut_gap + rng.uniform(30.0, 45.0))
        p_lead = EGO_START_S_M + (EGO_LENGTH_M + lead_dims[0]) / 2 + gap
        profile, b_free = _lead_speed_profile(rng, scen, t_s, v_lead, t_first)
        lead_i = add(p_lead, d_ego, 1, lead_dims, v_lead, v_lead, b_free=b_free)
        specs[lead_i]["profile"] = profile
        # Keep the lane clear between the Waymo car and its lead (one long reservation).
        fixed[ego_lane].append((0.5 * (EGO_START_S_M + p_lead), p_lead - EGO_START_S_M))
        if scen == "cut_out":
            # The car the lead hides: slower, revealed when the lead leaves the lane.
            dims = _vehicle_size(rng)
            p_rev = p_lead + (lead_dims[0] + dims[0]) / 2 + rng.uniform(30.0, 50.0)
            v_rev = v_lead * rng.uniform(0.3, 0.7)
            add(p_rev, d_ego, 1, dims, v_lead, v_rev, b_free=1.5)
            fixed[ego_lane].append((p_rev, dims[0]))
            lane_changes.append(
                _LaneChange(
                    lead_i,
                    road.lateral_offset_m(int(rng.choice(neighbours))),
                    t_first + rng.uniform(2.0, 10.0),
                    t_first + 14.0,
                    rng.uniform(3.0, 4.5),
                )
            )
        if scen == "cut_in":
            lane = int(rng.choice(neighbours))
            dims = _vehicle_size(rng)
            p_cut = EGO_START_S_M + (EGO_LENGTH_M + dims[0]) / 2 + cut_gap
            add(p_cut, road.lateral_offset_m(lane), 1, dims, v_lead, v_cut)
            fixed[lane].append((p_cut, dims[0]))
            lane_changes.append(
                _LaneChange(
                    -1,
                    d_ego,
                    t_from,
                    t_first + 16.0,
                    rng.uniform(2.5, 4.0),
                    from_d=tuple(road.lateral_offset_m(k) for k in neighbours),
                    max_gap_m=max_gap,
                )
            )
    for lane in range(n_lanes):
        v_l = lane_speed[lane]
        for p, dims in _fill_lane(
            rng, EGO_START_S_M - 160.0, EGO_START_S_M + 380.0, v_l, density, fixed[lane]
        ):
            add(p, road.lateral_offset_m(lane), 1, dims, v_l, v_l * rng.uniform(0.95, 1.1))
    for lane in range(n_on):
        v_l = v_lim * rng.uniform(0.75, 0.95)
        for p, dims in _fill_lane(
            rng, -(road_len - 30.0), -(EGO_START_S_M - 120.0), v_l, density, []
        ):
            add(p, (lane + 0.5) * lane_w, -1, dims, v_l, v_l * rng.uniform(0.95, 1.1))

    # Kerbside use: parking on the right (cyclists ride on the left shoulder, oncoming), or a
    # bike lane on the right and no parking.
    parking = bool(rng.random() < 0.6)
    bike_dir = -1 if parking else 1
    bike_d = (edge_on + 0.9) if parking else -(edge + 0.9)
    v_bike = rng.uniform(3.5, 6.0)
    n_bikes = int(rng.integers(0, 4))
    lo, hi = (
        (-(road_len - 30.0), -EGO_START_S_M)
        if bike_dir < 0
        else (EGO_START_S_M - 50.0, EGO_START_S_M + 250.0)
    )
    for p, dims in _fill_lane(
        rng,
        lo,
        hi,
        v_bike,
        (hi - lo) / max(n_bikes, 1),
        [],
        size=lambda r: (r.uniform(1.6, 1.9), r.uniform(0.6, 0.8), r.uniform(1.6, 1.8)),
    )[:n_bikes]:
        add(p, bike_d, bike_dir, dims, v_bike, v_bike, kind=TYPE_CYCLIST, a_max=1.0, b=1.5)

    ag = _Agents(
        ids=[sp["id"] for sp in specs],
        types=np.array([sp["type"] for sp in specs]),
        direction=np.array([sp["direction"] for sp in specs], dtype=float),
        p=np.array([sp["p"] * sp["direction"] for sp in specs], dtype=float),
        d=np.array([sp["d"] for sp in specs], dtype=float),
        v=np.array([sp["v"] for sp in specs], dtype=float),
        length=np.array([sp["length"] for sp in specs]),
        width=np.array([sp["width"] for sp in specs]),
        height=np.array([sp["height"] for sp in specs]),
        colors=[sp["color"] for sp in specs],
        v_target=np.array([sp["v_target"] for sp in specs], dtype=float),
        a_max=np.array([sp["a_max"] for sp in specs]),
        b=np.array([sp["b"] for sp in specs]),
        b_free=np.array([sp["b_free"] for sp in specs]),
        headway=np.array([sp["headway"] for sp in specs]),
        s0=np.array([sp["s0"] for sp in specs]),
        tau=np.array([sp["tau"] for sp in specs]),
        jerk=np.array([sp["jerk"] for sp in specs]),
        lat_accel=np.array([sp["lat_accel"] for sp in specs]),
    )
    v_target = np.tile(ag.v_target, (n_steps, 1))
    if lead_i >= 0:
        v_target[:, lead_i] = specs[lead_i]["profile"]

    statics = _static_objects(rng, road, signals, parking, edge, edge_on, road_len)
    walkers = _pedestrians(rng, edge, edge_on, v_lim, duration_s)
    sim = _run(rng, road, ag, v_target, t_s, signals, lane_changes, ego_params, kmax_fwd, kmax_bwd)
    frames, truth = _frames(
        road, ag, sim, statics, walkers, signals, step_micros, t_s, d_ego, ego_params, scen
    )
    return Segment(
        context_name=name,
        time_of_day=tod,
        weather=weather,
        location=location,
        road=road,
        frames=frames,
        truth=truth,
    )


def _static_objects(
    rng: np.random.Generator,
    road: Road,
    signals: list[Signal],
    parking: bool,
    edge: float,
    edge_on: float,
    road_len: float,
) -> list[Actor]:
    """Parked cars along the right kerb, and signs on both roadsides."""
    out: list[Actor] = []
    near_junction = [(g.stop_s_m - 25.0, g.stop_s_m + JUNCTION_WIDTH_M + 25.0) for g in signals]

    def clear(s: float) -> bool:
        return 10.0 < s < road_len - 10.0 and all(not (a <= s <= b) for a, b in near_junction)

    if parking:
        s = EGO_START_S_M - 100.0
        while s < road_len - 20.0:
            s += rng.exponential(25.0)
            dims = _vehicle_size(rng)
            if dims[0] > 6.0:
                continue
            s_c = s + dims[0] / 2
            s = s_c + dims[0] / 2 + rng.uniform(1.0, 3.0)
            if not clear(s_c):
                continue
            d = -(edge + 0.4 + dims[1] / 2)
            out.append(_static_actor(rng, road, s_c, d, 1.0, dims, TYPE_VEHICLE, parked=True))
    for side, d in ((1.0, -(edge + 2.6)), (-1.0, edge_on + 2.6)):
        s = EGO_START_S_M - 100.0 + rng.uniform(0, 60.0)
        while s < road_len - 20.0:
            if clear(s):
                dims = (0.08, rng.uniform(0.6, 0.9), rng.uniform(0.6, 0.9))
                out.append(
                    _static_actor(rng, road, s, d, side, dims, TYPE_SIGN, z=rng.uniform(1.8, 2.4))
                )
            s += rng.uniform(50.0, 140.0)
    return out


def _static_actor(rng, road, s, d, side, dims, kind, parked=False, z=None) -> Actor:
    xy, h = road_point(road, np.float64(s), np.float64(d))
    heading = float(h) if side > 0 else float(h) + math.pi
    return Actor(
        id=object_id(rng),
        type=kind,
        center=np.array([xy[0], xy[1], dims[2] / 2 if z is None else z]),
        length_m=float(dims[0]),
        width_m=float(dims[1]),
        height_m=float(dims[2]),
        heading_rad=_wrap(heading),
        velocity=np.zeros(3),
        accel=np.zeros(3),
        color_bgr=PALETTE[int(rng.integers(len(PALETTE)))]
        if kind == TYPE_VEHICLE
        else (200, 200, 200),
        parked=parked,
    )


@dataclass(frozen=True)
class _Walkers:
    """Pedestrians on the sidewalks, walking at constant speed (or standing)."""

    ids: list[str]
    s0: np.ndarray
    d: np.ndarray
    speed: np.ndarray  # signed, along s
    size: np.ndarray  # (n, 3) length, width, height
    colors: list[tuple[int, int, int]]


def _pedestrians(rng, edge, edge_on, v_lim, duration_s) -> _Walkers:
    n = int(rng.integers(0, 16))
    side = rng.choice((-1.0, 1.0), size=n)
    d = np.where(side < 0, -(edge + 4.0), edge_on + 4.0) + rng.uniform(-0.8, 0.8, size=n)
    s0 = EGO_START_S_M + rng.uniform(-40.0, 0.9 * v_lim * duration_s + 100.0, size=n)
    walking = rng.random(n) < 0.7
    speed = np.where(walking, rng.uniform(0.9, 1.6, size=n) * rng.choice((-1, 1), size=n), 0.0)
    size = np.stack(
        [rng.uniform(0.5, 0.9, n), rng.uniform(0.5, 0.9, n), rng.uniform(1.5, 1.9, n)], axis=1
    )
    colors = [PALETTE[int(i)] for i in rng.integers(len(PALETTE), size=n)]
    return _Walkers([object_id(rng) for _ in range(n)], s0, d, speed, size, colors)


def _wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """An angle in [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


@dataclass
class _Record:
    """Simulated states at every step: arrays (n_steps, n_agents)."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    v: np.ndarray
    a: np.ndarray  # applied acceleration along the path over the step that ended here
    yaw_rate: np.ndarray
    brake: np.ndarray
    active: np.ndarray
    s: np.ndarray
    d: np.ndarray
    lead: np.ndarray  # (n_steps,) the Waymo car's lead agent, -1 without one
    lead_gap: np.ndarray  # (n_steps,) bumper to bumper along the lane, m (inf without lead)


def _leaders(
    idx: np.ndarray,
    p: np.ndarray,
    d: np.ndarray,
    d_to: np.ndarray,
    changing: np.ndarray,
    width: np.ndarray,
    length: np.ndarray,
    stretch: np.ndarray,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """For agents ``idx`` (all one direction): the nearest agent ahead that overlaps it
    laterally (or, while it changes lanes, overlaps its target lane), and the bumper-to-bumper
    gap along the lane (m). ``width`` is the lateral band each agent covers (m). Returns
    (leader index or -1, gap or inf) per agent of ``idx``."""
    pi, di = p[idx], d[idx]
    dp = pi[None, :] - pi[:, None]  # [i, j] = p_j - p_i
    reach = (width[idx][:, None] + width[idx][None, :]) / 2 + LATERAL_MARGIN_M
    over = np.abs(di[None, :] - di[:, None]) < reach
    over |= changing[idx][:, None] & (np.abs(di[None, :] - d_to[idx][:, None]) < reach)
    valid = over & (dp > 0) & active[idx][None, :] & active[idx][:, None]
    gap = dp * stretch[idx][:, None] - (length[idx][:, None] + length[idx][None, :]) / 2
    gap = np.where(valid, gap, np.inf)
    j = np.argmin(gap, axis=1)
    g = gap[np.arange(len(idx)), j]
    return np.where(np.isfinite(g), idx[j], -1), g


def _run(
    rng: np.random.Generator,
    road: Road,
    ag: _Agents,
    v_target: np.ndarray,
    t_s: np.ndarray,
    signals: list[Signal],
    lane_changes: list[_LaneChange],
    ego: policy.DriverParams,
    kmax_fwd: np.ndarray,
    kmax_bwd: np.ndarray,
) -> _Record:
    """Step every moving agent through the segment's times ``t_s``."""
    n_steps, n = len(t_s), len(ag.ids)
    p, d, v = ag.p.copy(), ag.d.copy(), ag.v.copy()
    a = np.zeros(n)  # pedal state: the acceleration being applied
    applied = np.zeros(n)
    brake = np.zeros(n, dtype=bool)
    heading_prev = None
    d_from, d_to = d.copy(), d.copy()
    changing = np.zeros(n, dtype=bool)
    lc_sigma0, lc_len = np.zeros(n), np.ones(n)
    sigma = np.zeros(n)  # path length driven so far
    active = np.ones(n, dtype=bool)
    noise = 0.0
    groups = [np.flatnonzero(ag.direction > 0), np.flatnonzero(ag.direction < 0)]
    pending = list(lane_changes)
    s_max = float(road.s_m[-1])
    accept_yellow = np.full(n, 3.5)
    accept_yellow[0] = ego.yellow_decel_mps2
    rec = _Record(
        *(np.zeros((n_steps, n)) for _ in range(6)),
        brake=np.zeros((n_steps, n), dtype=bool),
        active=np.zeros((n_steps, n), dtype=bool),
        s=np.zeros((n_steps, n)),
        d=np.zeros((n_steps, n)),
        lead=np.full(n_steps, -1),
        lead_gap=np.full(n_steps, np.inf),
    )
    for k in range(n_steps):
        s = ag.direction * p
        active &= (s > 5.0) & (s < s_max - 5.0)
        kappa = curvature_at(road, s)
        # Lateral position and slope dd/dsigma along a lane change.
        u = (sigma - lc_sigma0) / lc_len
        blend, dblend = _smoothstep(u)
        d = np.where(changing, d_from + (d_to - d_from) * blend, d)
        slope = np.where(changing, (d_to - d_from) * dblend / lc_len, 0.0)
        done = changing & (u >= 1.0)
        d[done] = d_to[done]
        changing &= ~done
        stretch = 1.0 - kappa * d

        xy, h = road_point(road, s, d)
        heading = h + np.where(ag.direction > 0, 0.0, np.pi) + ag.direction * np.arctan(slope)
        dt_prev = t_s[k] - t_s[k - 1] if k else FRAME_DT_S
        yaw_rate = np.zeros(n) if heading_prev is None else _wrap(heading - heading_prev) / dt_prev
        heading_prev = heading

        # A car turning across lanes sweeps a wider band than its width.
        yaw = np.arctan(np.abs(slope))
        band = ag.width * np.cos(yaw) + ag.length * np.sin(yaw)
        lead = np.full(n, -1)
        gap = np.full(n, np.inf)
        for idx in groups:
            if len(idx):
                lead[idx], gap[idx] = _leaders(
                    idx, p, d, d_to, changing, band, ag.length, stretch, active
                )
        rec.x[k], rec.y[k], rec.heading[k] = xy[:, 0], xy[:, 1], _wrap(heading)
        rec.v[k], rec.a[k], rec.yaw_rate[k] = v, applied, yaw_rate
        rec.brake[k], rec.active[k], rec.s[k], rec.d[k] = brake, active, s, d
        rec.lead[k], rec.lead_gap[k] = lead[0], gap[0]
        if k == n_steps - 1:
            break
        dt = t_s[k + 1] - t_s[k]

        # Scripted lane changes start once the target lane has room.
        for lc in list(pending):
            if t_s[k] > lc.t_until_s:
                pending.remove(lc)
                continue
            if t_s[k] < lc.t_from_s:
                continue
            i = lc.agent
            if i < 0:
                i = _cut_in_candidate(lc, p, d, v, ag, stretch, active)
            room = i >= 0 and _lane_has_room(i, lc.d_to, p, d, v, ag, stretch, active)
            if room and not changing[i]:
                changing[i], d_from[i], d_to[i] = True, d[i], lc.d_to
                # At least 30 m of road, so that a slow car does not turn sharply across.
                lc_sigma0[i], lc_len[i] = sigma[i], max(v[i] * lc.length_s, 30.0)
                pending.remove(lc)

        # Commands: IDM for traffic, the hidden policy for the Waymo car.
        kmax = np.where(
            ag.direction > 0,
            np.interp(s, road.s_m, kmax_fwd),
            np.interp(s, road.s_m, kmax_bwd),
        )
        v_curve = np.sqrt(ag.lat_accel / np.maximum(kmax, 1e-4))
        v0 = np.minimum(v_target[k], v_curve)
        has_lead = lead >= 0
        v_lead = np.where(has_lead, v[lead], 0.0)
        interaction = np.where(
            has_lead,
            policy.idm_interaction(v, v - v_lead, gap, ag.s0, ag.headway, ag.a_max, ag.b),
            0.0,
        )
        stop_gap = _stop_line_gaps(signals, t_s[k], p, ag, v, stretch, accept_yellow)
        stop_term = np.where(
            np.isfinite(stop_gap),
            policy.idm_interaction(v, v, stop_gap, 0.5, ag.headway, ag.a_max, ag.b),
            0.0,
        )
        cmd = policy.idm_free(v, v0, ag.a_max, ag.b_free) + np.minimum(interaction, stop_term)
        cmd = np.clip(cmd, -policy.MAX_DECEL_MPS2, policy.MAX_ACCEL_MPS2)

        decay = math.exp(-dt / ego.noise_tau_s)
        noise = noise * decay + ego.noise_std_mps2 * math.sqrt(1 - decay**2) * rng.normal()
        ego_stop = stop_gap[0] if stop_gap[0] < policy.LIGHT_RANGE_M else np.inf
        cmd[0] = policy.ego_command(
            ego,
            float(v[0]),
            float(v_curve[0]),
            float(gap[0]),
            float(v_lead[0]),
            bool(has_lead[0] and brake[lead[0]]),
            float(ego_stop),
            noise,
        )

        brake = policy.brake_light_step(brake, cmd, v)
        a = policy.pedal_step(a, cmd, dt, ag.tau, ag.jerk)
        v_new = v + a * dt
        v_new = np.maximum(v_new, 0.0)  # brakes stop a car, they never reverse it
        applied = np.where(active, (v_new - v) / dt, 0.0)
        ds_path = np.where(active, 0.5 * (v + v_new) * dt, 0.0)
        v = np.where(active, v_new, v)
        sigma += ds_path
        p += ds_path / (stretch * np.sqrt(1.0 + slope**2))
    return rec


def _cut_in_candidate(
    lc: _LaneChange,
    p: np.ndarray,
    d: np.ndarray,
    v: np.ndarray,
    ag: _Agents,
    stretch: np.ndarray,
    active: np.ndarray,
) -> int:
    """The nearest car in lanes ``lc.from_d`` that is at least a second (and 8 m, bumper to
    bumper, more when the Waymo car is faster) and at most ``lc.max_gap_m`` ahead of the Waymo
    car and has room to move in front of it; -1 if none."""
    in_lanes = np.zeros(len(p), dtype=bool)
    for dl in lc.from_d:
        in_lanes |= np.abs(d - dl) < 0.3
    gap = (p - p[0]) * stretch[0] - (ag.length + ag.length[0]) / 2
    ok = in_lanes & active & (ag.types == TYPE_VEHICLE) & (ag.direction > 0)
    # Nobody cuts in front of a car much faster than themselves.
    closing = np.maximum(v[0] - v, 0.0)
    ok &= (closing < 3.0) & (gap > np.maximum(8.0, 1.0 * v[0] + 2.0 * closing))
    ok &= gap < max(lc.max_gap_m, 10.0 + v[0])
    for i in np.flatnonzero(ok)[np.argsort(gap[ok], kind="stable")]:
        if _lane_has_room(int(i), lc.d_to, p, d, v, ag, stretch, active):
            return int(i)
    return -1


def _lane_has_room(
    i: int,
    d_target: float,
    p: np.ndarray,
    d: np.ndarray,
    v: np.ndarray,
    ag: _Agents,
    stretch: np.ndarray,
    active: np.ndarray,
) -> bool:
    """Whether agent ``i`` can move to lateral offset ``d_target``: nobody in the target lane
    closer than half a second (and 5 m) ahead of it, or 0.8 s (and 8 m) behind it."""
    if not active[i]:
        return False
    others = (
        (ag.direction == ag.direction[i])
        & active
        & (np.abs(d - d_target) < (ag.width + ag.width[i]) / 2 + LATERAL_MARGIN_M)
    )
    others[i] = False
    dp = (p[others] - p[i]) * stretch[i]
    half = (ag.length[others] + ag.length[i]) / 2
    ahead = dp >= 0
    room_ahead = dp[ahead] - half[ahead] > max(5.0, 0.5 * v[i])
    room_behind = -dp[~ahead] - half[~ahead] > np.maximum(8.0, 0.8 * v[others][~ahead])
    return bool(room_ahead.all() and room_behind.all())


def _stop_line_gaps(
    signals: list[Signal],
    t: float,
    p: np.ndarray,
    ag: _Agents,
    v: np.ndarray,
    stretch: np.ndarray,
    accept_yellow: np.ndarray,
) -> np.ndarray:
    """Per agent, the gap (m) from its front to the nearest stop line it must stop at, or inf.
    Cyclists and pedestrians are not modelled at lights."""
    out = np.full(len(p), np.inf)
    front = p + ag.length / 2
    for g in signals:
        state = g.state(t)
        if state == LIGHT_GREEN:
            continue
        # The oncoming direction stops on the far side of the junction.
        p_line = np.where(ag.direction > 0, g.stop_s_m, -(g.stop_s_m + JUNCTION_WIDTH_M))
        dist = (p_line - front) * stretch
        stop = policy.must_stop_for_light(state, dist, v, accept_yellow)
        stop &= ag.types == TYPE_VEHICLE
        out = np.where(stop & (dist < out), dist, out)
    return out


def ego_pose(center_xy: np.ndarray, heading_rad: float) -> np.ndarray:
    """The 4x4 vehicle-to-global transform of the Waymo car whose box centre is at
    ``center_xy`` (global, m) with yaw ``heading_rad``; the origin is under the rear axle."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[0, 3] = center_xy[0] - EGO_CENTER_AHEAD_M * c
    pose[1, 3] = center_xy[1] - EGO_CENTER_AHEAD_M * s
    return pose


def _frames(
    road: Road,
    ag: _Agents,
    rec: _Record,
    statics: list[Actor],
    walkers: _Walkers,
    signals: list[Signal],
    step_micros: np.ndarray,
    t_s: np.ndarray,
    d_ego: float,
    ego: policy.DriverParams,
    scenario: str,
) -> tuple[list[SceneFrame], GroundTruth]:
    """Scene frames (the recorded steps after warm-up) and the ground truth of each."""
    first = WARMUP_STEPS
    n_frames = len(t_s) - first
    static_xy = np.array([a.center[:2] for a in statics]).reshape(-1, 2)
    heads = []  # (signal, position, facing): one head over each lane of the ego's direction
    for g in signals:
        s_head = g.stop_s_m + JUNCTION_WIDTH_M
        for lane in range(road.n_lanes):
            xy, h = road_point(road, np.float64(s_head), np.float64(road.lateral_offset_m(lane)))
            heads.append((g, np.array([xy[0], xy[1], 5.5]), float(_wrap(float(h) + math.pi))))
    light_states = []
    lead_id, frames = [], []
    ego_front_s = rec.s[first:, 0] + EGO_LENGTH_M / 2
    stretch_ego = 1.0 - curvature_at(road, rec.s[first:, 0]) * d_ego
    light_distance = np.full(n_frames, np.nan)
    for f in range(n_frames):
        k = first + f
        t = float(t_s[k])
        psi, v, a, w = rec.heading[k], rec.v[k], rec.a[k], rec.yaw_rate[k]
        cos, sin = np.cos(psi), np.sin(psi)
        vel = np.stack([v * cos, v * sin, np.zeros_like(v)], axis=1)
        acc = np.stack([a * cos - v * w * sin, a * sin + v * w * cos, np.zeros_like(v)], axis=1)
        center = np.array([rec.x[k, 0], rec.y[k, 0]])
        dist = np.hypot(rec.x[k] - center[0], rec.y[k] - center[1])
        near = rec.active[k] & (dist < RENDER_RANGE_M)
        near[0] = False
        actors = [
            Actor(
                id=ag.ids[i],
                type=int(ag.types[i]),
                center=np.array([rec.x[k, i], rec.y[k, i], ag.height[i] / 2]),
                length_m=float(ag.length[i]),
                width_m=float(ag.width[i]),
                height_m=float(ag.height[i]),
                heading_rad=float(psi[i]),
                velocity=vel[i],
                accel=acc[i],
                brake_light=bool(rec.brake[k, i]),
                color_bgr=ag.colors[i],
            )
            for i in np.flatnonzero(near)
        ]
        in_range = np.hypot(*(static_xy - center).T) < RENDER_RANGE_M
        actors += [statics[i] for i in np.flatnonzero(in_range)]
        actors += _walkers_at(road, walkers, t, center)
        lights = [TrafficLight(pos, facing, g.state(t)) for g, pos, facing in heads]

        state = "none"
        for g in signals:
            dist = (g.stop_s_m - ego_front_s[f]) * stretch_ego[f]
            if 0.0 <= dist <= policy.LIGHT_RANGE_M:
                state, light_distance[f] = g.state(t), dist
                break
        light_states.append(state)
        j = int(rec.lead[k])
        seen = j >= 0 and rec.lead_gap[k] <= ego.perception_range_m
        lead_id.append(ag.ids[j] if seen else "")
        frames.append(
            SceneFrame(
                timestamp_micros=int(step_micros[k]),
                ego_pose=ego_pose(center, float(psi[0])),
                ego_velocity=vel[0],
                ego_accel=acc[0],
                ego_yaw_rate=float(w[0]),
                actors=actors,
                lights=lights,
            )
        )
    sl = slice(first, None)
    has = np.array([i != "" for i in lead_id])
    lead = np.where(has, rec.lead[sl], 0)
    rows = np.arange(n_frames) + first
    kappa = curvature_at(road, rec.s[sl, 0])
    truth = GroundTruth(
        lead_id=lead_id,
        accel_long_mps2=rec.a[sl, 0].copy(),
        accel_lat_mps2=rec.v[sl, 0] * rec.yaw_rate[sl, 0],
        light_state_ahead=light_states,
        curvature_per_m=kappa,
        speed_mps=rec.v[sl, 0].copy(),
        yaw_rate_radps=rec.yaw_rate[sl, 0].copy(),
        brake_light=rec.brake[sl, 0].copy(),
        lead_gap_m=np.where(has, rec.lead_gap[sl], np.nan),
        lead_speed_mps=np.where(has, rec.v[rows, lead], np.nan),
        lead_brake_light=has & rec.brake[rows, lead],
        lead_lane_offset_m=np.where(has, rec.d[rows, lead] - d_ego, np.nan),
        light_distance_m=light_distance,
        on_curve=np.abs(kappa) > ON_CURVE_CURVATURE_PER_M,
        scenario=scenario,
    )
    return frames, truth


def _walkers_at(road: Road, w: _Walkers, t: float, center: np.ndarray) -> list[Actor]:
    """Pedestrians at time ``t`` within render range of ``center``."""
    if not len(w.ids):
        return []
    s = w.s0 + w.speed * t
    xy, h = road_point(road, s, w.d)
    near = np.hypot(*(xy - center).T) < RENDER_RANGE_M
    heading = _wrap(h + np.where(w.speed < 0, np.pi, 0.0))
    out = []
    for i in np.flatnonzero(near):
        vel = np.array([w.speed[i] * math.cos(h[i]), w.speed[i] * math.sin(h[i]), 0.0])
        out.append(
            Actor(
                id=w.ids[i],
                type=TYPE_PEDESTRIAN,
                center=np.array([xy[i, 0], xy[i, 1], w.size[i, 2] / 2]),
                length_m=float(w.size[i, 0]),
                width_m=float(w.size[i, 1]),
                height_m=float(w.size[i, 2]),
                heading_rad=float(heading[i]),
                velocity=vel,
                accel=np.zeros(3),
                color_bgr=w.colors[i],
            )
        )
    return out
