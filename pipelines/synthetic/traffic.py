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

SCENARIOS = (
    "cruise",
    "slow_down",
    "stop_and_go",
    "hard_brake",
    "cut_in",
    "cut_out",
    "free",
    "light_change",
    "far_queue",
)
SCENARIO_WEIGHTS = (0.04, 0.06, 0.1, 0.06, 0.12, 0.04, 0.06, 0.34, 0.18)
# A far queue's tail is first within the Waymo car's sight this long into the recorded frames.
FAR_QUEUE_SEEN_S = (0.5, 8.0)
FAR_QUEUE_SIGHT_M = 150.0  # the farthest the policy notices one (policy.sight_range_m)
SLOW_VEHICLE_SHARE = 0.4  # of far queues: a lone works vehicle with an amber beacon instead
QUEUE_MOVES_OFF_SHARE = 0.5  # of stopped far queues
INDICATE_S = (1.0, 2.0)  # a cutting-in car indicates this long before it moves over
# Scenarios in which a car of the next lane may also merge in front (with this chance). Not
# on a street of lights that turn for the car (light_change): a car between would keep them
# green.
MERGE_SCENARIOS = ("cruise", "free")
MERGE_SHARE = 1.0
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
    beacon: np.ndarray  # bool: an amber roof beacon (a slow works vehicle)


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


def _far_queue(
    rng,
    add,
    ego_params: policy.DriverParams,
    v_ego: float,
    d_ego: float,
    fixed: list[tuple[float, float]],
    t_s: np.ndarray,
    v_lane: float,
) -> None:
    """A stopped queue of 2-4 cars, or a lone works vehicle crawling at 2-5 m/s with an amber
    beacon, in the Waymo car's lane, placed so that its tail comes within
    ``FAR_QUEUE_SIGHT_M`` of the car ``FAR_QUEUE_SEEN_S`` into the recorded frames (the car
    starts at ``v_ego`` m/s); the lane between is kept clear (``fixed`` reservations). Half the
    stopped queues move off again (towards ``v_lane``) 4-12 s into the recorded frames, as
    when the light they wait at turns green."""
    t_first = WARMUP_STEPS * FRAME_DT_S
    t_seen = t_first + float(rng.uniform(*FAR_QUEUE_SEEN_S))
    slow = bool(rng.random() < SLOW_VEHICLE_SHARE)
    v_far = float(rng.uniform(2.0, 5.0)) if slow else 0.0
    profile = np.full(len(t_s), v_far)
    if not slow and rng.random() < QUEUE_MOVES_OFF_SHARE:
        profile[t_s >= t_first + rng.uniform(4.0, 12.0)] = v_lane
    v_approach = 0.5 * (v_ego + ego_params.desired_speed_mps)
    tail_gap = FAR_QUEUE_SIGHT_M + (v_approach - v_far) * t_seen
    p = EGO_START_S_M + EGO_LENGTH_M / 2 + tail_gap
    for k in range(1 if slow else int(rng.integers(2, 5))):
        dims = (rng.uniform(7.0, 9.0), 2.5, 3.0) if slow else vehicle_size(rng)
        if k:
            p += rng.uniform(1.5, 3.0)  # standing bumper to bumper
        p += dims[0] / 2
        add(p, d_ego, 1, dims, v_far, v_far, beacon=slow, profile=profile)
        p += dims[0] / 2
    fixed.append((0.5 * (EGO_START_S_M + p), p - EGO_START_S_M + 10.0))


def cut_in_band(v_ego: float, closing_mps, max_gap_m: float) -> tuple:
    """The bumper gaps (m) ahead of a Waymo car at ``v_ego`` m/s, closing in at
    ``closing_mps``, in which a car of the next lane cuts in: at least 0.8 s (and 8 m, more
    when closing; broadcasts over an array of ``closing_mps``), at most ``max_gap_m`` or
    15 m + 1.2 s."""
    lo = np.maximum(8.0, 0.8 * v_ego + 1.5 * np.asarray(closing_mps))
    return lo, max(max_gap_m, 15.0 + 1.2 * v_ego)


@dataclass(frozen=True)
class CutInPlan:
    """Where a car that will cut in starts: its speed, bumper gap ahead of the Waymo car
    (placed so that it is inside ``cut_in_band`` when the cut-in may start), and the try."""

    v_mps: float
    gap_m: float
    t_from_s: float
    max_gap_m: float


def _plan_cut_in(rng, v_ego: float, v_cut: float, t_range_s: tuple[float, float]) -> CutInPlan:
    """A cut-in by a car at ``v_cut`` m/s in front of a Waymo car at about ``v_ego``, tried
    from ``t_range_s`` (drawn) after the first recorded frame."""
    t_from = WARMUP_STEPS * FRAME_DT_S + float(rng.uniform(*t_range_s))
    max_gap = float(rng.uniform(15.0, 30.0))
    closing = max(v_ego - v_cut, 0.5)
    lo, hi = cut_in_band(v_ego, closing, max_gap)
    return CutInPlan(v_cut, 0.5 * (float(lo) + hi) + closing * t_from, t_from, max_gap)


def _place_cut_in(rng, add, road: Road, fixed, neighbours: list[int], d_ego: float,
                  plan: CutInPlan) -> LaneChange:  # fmt: skip
    """Add the car of ``plan`` to a neighbouring lane; its lane change (which car cuts in is
    decided at the time, see simulation.cut_in_candidate), indicating first."""
    lane = int(rng.choice(neighbours))
    dims = vehicle_size(rng)
    p_cut = EGO_START_S_M + (EGO_LENGTH_M + dims[0]) / 2 + plan.gap_m
    add(p_cut, road.lateral_offset_m(lane), 1, dims, plan.v_mps, plan.v_mps)
    fixed[lane].append((p_cut, dims[0]))
    return LaneChange(
        -1,
        d_ego,
        plan.t_from_s,
        WARMUP_STEPS * FRAME_DT_S + 16.0,
        rng.uniform(2.5, 4.0),
        from_d=tuple(road.lateral_offset_m(k) for k in neighbours),
        max_gap_m=plan.max_gap_m,
        indicate_s=float(rng.uniform(*INDICATE_S)),
    )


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
    indicate_s: float = 0.0  # the indicator blinks this long before the move (0: none)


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
                beacon=False,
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
    if scen in ("free", "light_change"):  # no car ahead for the first 200 m
        fixed[ego_lane].append((EGO_START_S_M + 100.0, 200.0))
    if scen == "far_queue":
        _far_queue(rng, add, ego_params, v_lead, d_ego, fixed[ego_lane], t_s,
                   lane_speed[ego_lane])  # fmt: skip

    lead_i = -1
    lane_changes: list[LaneChange] = []
    t_first = WARMUP_STEPS * FRAME_DT_S
    neighbours = [k for k in (ego_lane - 1, ego_lane + 1) if 0 <= k < n_lanes]
    if scen not in ("free", "light_change", "far_queue"):
        lead_dims = vehicle_size(rng)
        base_gap = ego_params.min_gap_m + ego_params.time_headway_s * v_lead
        gap = base_gap + rng.uniform(0.0, 12.0)
        if scen == "cut_in":
            # A car in a neighbouring lane, a little slower than the Waymo car can go behind
            # its lead (which it starts at, speeding up while the lead is out of reach).
            v_ego = 0.5 * (v_lead + max(ego_params.desired_speed_mps, v_lead))
            plan = _plan_cut_in(rng, v_ego, max(3.0, v_lead - rng.uniform(0.5, 2.0)), (0.0, 4.0))
            gap = max(gap, plan.gap_m + rng.uniform(30.0, 45.0))
        p_lead = EGO_START_S_M + (EGO_LENGTH_M + lead_dims[0]) / 2 + gap
        profile, b_free = lead_speed_profile(rng, scen, t_s, v_lead, t_first)
        lead_i = add(p_lead, d_ego, 1, lead_dims, v_lead, v_lead, b_free=b_free, profile=profile)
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
            lane_changes.append(_place_cut_in(rng, add, road, fixed, neighbours, d_ego, plan))
    if scen in MERGE_SCENARIOS and neighbours and rng.random() < MERGE_SHARE:
        # A car of the next lane, a little slower than the Waymo car's free speed, merges in
        # front of it.
        v_ego = 0.5 * (v_lead + ego_params.desired_speed_mps)
        plan = _plan_cut_in(rng, v_ego, max(3.0, v_ego - rng.uniform(0.5, 2.5)), (0.0, 10.0))
        lane_changes.append(_place_cut_in(rng, add, road, fixed, neighbours, d_ego, plan))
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
        beacon=np.array([sp["beacon"] for sp in specs], dtype=bool),
    )
    v_target = np.tile(ag.v_target, (n_steps, 1))
    for i, sp in enumerate(specs):
        if "profile" in sp:  # a scripted desired speed over time
            v_target[:, i] = sp["profile"]
    return Traffic(ag, v_target, lane_changes, parking)
