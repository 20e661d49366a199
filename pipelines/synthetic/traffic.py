"""Traffic of the synthetic world: the moving agents (the Waymo car, its lead, cars in every
lane both ways, cyclists), where they start and how they mean to drive.

Agents live in road coordinates: ``p = direction * s`` is progress along each agent's own
direction of travel (m), ``d`` the lateral offset of its box centre from the centreline (m,
left positive). The lead car of the Waymo car plays one of ``SCENARIOS``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipelines.synthetic import policy
from pipelines.synthetic.ego import EGO_HEIGHT_M, EGO_ID, EGO_LENGTH_M, EGO_START_S_M, EGO_WIDTH_M
from pipelines.synthetic.ids import object_id
from pipelines.synthetic.scene import TYPE_CYCLIST, TYPE_VEHICLE, Road
from pipelines.synthetic.timeline import FRAME_DT_S, WARMUP_STEPS

SCENARIOS = ("cruise", "slow_down", "stop_and_go", "hard_brake", "cut_in", "cut_out", "free")
SCENARIO_WEIGHTS = (0.2, 0.16, 0.14, 0.14, 0.15, 0.15, 0.06)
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


@dataclass
class Agents:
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


def vehicle_size(rng: np.random.Generator) -> tuple[float, float, float]:
    kind = rng.random()
    if kind < 0.80:  # cars
        return rng.uniform(4.2, 5.0), rng.uniform(1.75, 1.95), rng.uniform(1.4, 1.6)
    if kind < 0.94:  # SUVs and vans
        return rng.uniform(4.8, 5.4), rng.uniform(1.9, 2.1), rng.uniform(1.7, 2.0)
    return rng.uniform(8.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.4)  # trucks, buses


def fill_lane(
    rng: np.random.Generator,
    p_lo: float,
    p_hi: float,
    speed_mps: float,
    mean_extra_gap_m: float,
    fixed: Sequence[tuple[float, float]],
    size=vehicle_size,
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


def lead_speed_profile(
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


@dataclass
class LaneChange:
    """A scripted lane change, tried from ``t_from_s`` until ``t_until_s``."""

    agent: int  # -1: a car ahead of the Waymo car in one of the lanes ``from_d``
    d_to: float
    t_from_s: float
    t_until_s: float
    length_s: float  # manoeuvre duration at the speed it starts with
    from_d: tuple[float, ...] = ()
    max_gap_m: float = 40.0  # a cut-in starts at most this far ahead of the Waymo car


@dataclass
class Traffic:
    """The moving agents of a segment, ready to simulate."""

    agents: Agents
    v_target: np.ndarray  # (n_steps, n_agents) desired speed at each step, m/s
    lane_changes: list[LaneChange]
    parking: bool  # parked cars line the right kerb (else it has a bike lane)


def place_traffic(
    rng: np.random.Generator,
    road: Road,
    road_len: float,
    v_lim: float,
    scen: str,
    ego_params: policy.DriverParams,
    ego_lane: int,
    t_s: np.ndarray,
) -> Traffic:
    """Agents for scenario ``scen`` on ``road`` (``road_len`` m long, speed limit ``v_lim``
    m/s), the Waymo car in lane ``ego_lane``; ``t_s`` are the step times (s)."""
    n_lanes, n_on, lane_w = road.n_lanes, road.n_oncoming_lanes, road.lane_width_m
    edge = n_lanes * lane_w  # right road edge is at d = -edge
    edge_on = n_on * lane_w
    d_ego = road.lateral_offset_m(ego_lane)
    n_steps = len(t_s)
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
    lane_changes: list[LaneChange] = []
    t_first = WARMUP_STEPS * FRAME_DT_S
    neighbours = [k for k in (ego_lane - 1, ego_lane + 1) if 0 <= k < n_lanes]
    if scen != "free":
        lead_dims = vehicle_size(rng)
        base_gap = ego_params.min_gap_m + ego_params.time_headway_s * v_lead
        gap = base_gap + rng.uniform(0.0, 12.0)
        if scen == "cut_in":
            # A car in a neighbouring lane, a little slower than the Waymo car wants to go,
            # which the Waymo car comes up to; placed so that it is within the cut-in's band
            # once the cut-in may start. Which car cuts in is decided at the time (see
            # cut_in_candidate).
            t_from = t_first + rng.uniform(0.0, 6.0)
            max_gap = rng.uniform(15.0, 30.0)
            v_cut = ego_params.desired_speed_mps - rng.uniform(1.0, 3.0)
            closing = max(ego_params.desired_speed_mps - v_cut, 0.5)
            cut_gap = max_gap + 0.8 * closing * t_from
            gap = max(gap, cut_gap + rng.uniform(30.0, 45.0))
        p_lead = EGO_START_S_M + (EGO_LENGTH_M + lead_dims[0]) / 2 + gap
        profile, b_free = lead_speed_profile(rng, scen, t_s, v_lead, t_first)
        lead_i = add(p_lead, d_ego, 1, lead_dims, v_lead, v_lead, b_free=b_free)
        specs[lead_i]["profile"] = profile
        # Keep the lane clear between the Waymo car and its lead (one long reservation).
        fixed[ego_lane].append((0.5 * (EGO_START_S_M + p_lead), p_lead - EGO_START_S_M))
        if scen == "cut_out":
            # The car the lead hides: slower, revealed when the lead leaves the lane.
            dims = vehicle_size(rng)
            p_rev = p_lead + (lead_dims[0] + dims[0]) / 2 + rng.uniform(30.0, 50.0)
            v_rev = v_lead * rng.uniform(0.3, 0.7)
            add(p_rev, d_ego, 1, dims, v_lead, v_rev, b_free=1.5)
            fixed[ego_lane].append((p_rev, dims[0]))
            lane_changes.append(
                LaneChange(
                    lead_i,
                    road.lateral_offset_m(int(rng.choice(neighbours))),
                    t_first + rng.uniform(2.0, 10.0),
                    t_first + 14.0,
                    rng.uniform(3.0, 4.5),
                )
            )
        if scen == "cut_in":
            lane = int(rng.choice(neighbours))
            dims = vehicle_size(rng)
            p_cut = EGO_START_S_M + (EGO_LENGTH_M + dims[0]) / 2 + cut_gap
            add(p_cut, road.lateral_offset_m(lane), 1, dims, v_lead, v_cut)
            fixed[lane].append((p_cut, dims[0]))
            lane_changes.append(
                LaneChange(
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
        for p, dims in fill_lane(
            rng, EGO_START_S_M - 160.0, EGO_START_S_M + 380.0, v_l, density, fixed[lane]
        ):
            add(p, road.lateral_offset_m(lane), 1, dims, v_l, v_l * rng.uniform(0.95, 1.1))
    for lane in range(n_on):
        v_l = v_lim * rng.uniform(0.75, 0.95)
        for p, dims in fill_lane(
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
    for p, dims in fill_lane(
        rng,
        lo,
        hi,
        v_bike,
        (hi - lo) / max(n_bikes, 1),
        [],
        size=lambda r: (r.uniform(1.6, 1.9), r.uniform(0.6, 0.8), r.uniform(1.6, 1.8)),
    )[:n_bikes]:
        add(p, bike_d, bike_dir, dims, v_bike, v_bike, kind=TYPE_CYCLIST, a_max=1.0, b=1.5)

    ag = Agents(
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
    return Traffic(ag, v_target, lane_changes, parking)
