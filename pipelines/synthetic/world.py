"""The synthetic world: roads, traffic and the 20 s drives of the Waymo car through them.

A road is a centreline of straight stretches and arcs (radius 80-400 m) with 2-3 lanes each
way (roads.py); every moving thing (the Waymo car, traffic both ways, cyclists; traffic.py)
lives in road coordinates (``s`` along the centreline, ``d`` to its left, metres) and follows
the car in front with an IDM driver (policy.py, simulation.py), so nothing overlaps; positions
are then mapped to the global frame (frames.py). The lead car of the Waymo car plays one of a
few behaviours (cruise, slow-down, stop-and-go, hard brake, cut-in from the next lane, cut-out
to it; or there is none: a free road, a light that turns ahead, a queue far ahead), traffic
lights at junctions cycle or turn when the car approaches (signals.py), and parked cars,
pedestrians and signs line the road (scenery.py). The Waymo car's hidden policy reacts to
four cues that only its cameras show (cues.py, policy.py).

This module is the entry point, ``simulate_segment``, and re-exports the names callers use.
All outputs are in the global frame (x, y in metres, z up, headings in radians from +x,
counter-clockwise) unless a name says otherwise; times in seconds or microseconds as named.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipelines.synthetic import policy
from pipelines.synthetic.ego import (
    EGO_CENTER_AHEAD_M,
    EGO_HEIGHT_M,
    EGO_ID,
    EGO_LENGTH_M,
    EGO_START_S_M,
    EGO_WIDTH_M,
    ego_pose,
)
from pipelines.synthetic.frames import ON_CURVE_CURVATURE_PER_M, RENDER_RANGE_M, scene_frames
from pipelines.synthetic.ids import context_name, object_id
from pipelines.synthetic.roads import (
    SPEED_LIMITS_MPS,
    curvature_at,
    make_road,
    max_curvature_ahead,
    road_point,
)
from pipelines.synthetic.scene import Segment
from pipelines.synthetic.scenery import pedestrians, static_objects
from pipelines.synthetic.signals import JUNCTION_WIDTH_M, Signal, place_signals
from pipelines.synthetic.simulation import run
from pipelines.synthetic.timeline import FRAME_DT_S, FRAME_JITTER_MICROS, WARMUP_STEPS, step_times
from pipelines.synthetic.traffic import PALETTE, SCENARIO_WEIGHTS, SCENARIOS, place_traffic

__all__ = [
    "EGO_CENTER_AHEAD_M",
    "EGO_HEIGHT_M",
    "EGO_ID",
    "EGO_LENGTH_M",
    "EGO_START_S_M",
    "EGO_WIDTH_M",
    "FRAME_DT_S",
    "FRAME_JITTER_MICROS",
    "JUNCTION_WIDTH_M",
    "LOCATIONS",
    "ON_CURVE_CURVATURE_PER_M",
    "PALETTE",
    "RENDER_RANGE_M",
    "SCENARIOS",
    "SCENARIO_WEIGHTS",
    "SPEED_LIMITS_MPS",
    "TIMES_OF_DAY",
    "WARMUP_STEPS",
    "WEATHERS",
    "Signal",
    "context_name",
    "curvature_at",
    "ego_pose",
    "make_road",
    "object_id",
    "road_point",
    "simulate_segment",
]

LOCATIONS = ("location_phx", "location_sf", "location_other")
TIMES_OF_DAY = ("Day", "Dawn/Dusk", "Night")
WEATHERS = ("sunny", "rain")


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
    # Every draw below comes from this one generator, in this order: reordering any two
    # calls changes every segment the writer produces.
    rng = np.random.default_rng(rng_seed)
    name = context_name(rng)
    tod = time_of_day or str(rng.choice(TIMES_OF_DAY, p=(0.6, 0.15, 0.25)))
    weather = str(rng.choice(WEATHERS, p=(0.85, 0.15)))
    location = str(rng.choice(LOCATIONS, p=(0.5, 0.35, 0.15)))
    scen = scenario or str(rng.choice(SCENARIOS, p=SCENARIO_WEIGHTS))
    if scen not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scen!r}")
    step_micros, t_s = step_times(rng, n_frames)
    duration_s = float(t_s[-1])

    v_lim = float(rng.choice(SPEED_LIMITS_MPS))
    n_lanes = int(rng.integers(2, 4))
    n_on = int(rng.integers(2, 4))
    lane_w = float(rng.uniform(3.4, 3.8))
    road_len = EGO_START_S_M + 2.2 * v_lim * duration_s + 400.0
    road = make_road(rng, road_len, v_lim, n_lanes, n_on, lane_w)
    kmax_fwd, kmax_bwd = max_curvature_ahead(road)
    edge = n_lanes * lane_w  # right road edge is at d = -edge
    edge_on = n_on * lane_w

    ego_params = policy.sample_ego_params(rng, v_lim)
    ego_lane = int(rng.integers(0, n_lanes))
    d_ego = road.lateral_offset_m(ego_lane)
    traffic = place_traffic(rng, road, road_len, v_lim, scen, ego_params, ego_lane, t_s)
    # A light that turns as the car comes up to it: placed for its expected speed (it starts
    # at its lane's speed and speeds up on the free road).
    v_expected = 0.5 * (float(traffic.agents.v[0]) + ego_params.desired_speed_mps)
    light_change = (v_expected, ego_params.reaction_s) if scen == "light_change" else None
    # A far queue stands in a jam, not at a light: no junction comes first.
    signals = place_signals(rng, v_lim, duration_s, light_change, scen != "far_queue")
    statics = static_objects(rng, road, signals, traffic.parking, edge, edge_on, road_len)
    walkers = pedestrians(rng, edge, edge_on, v_lim, duration_s)
    sim = run(
        rng,
        road,
        traffic.agents,
        traffic.v_target,
        t_s,
        signals,
        traffic.lane_changes,
        ego_params,
        kmax_fwd,
        kmax_bwd,
    )
    frames, truth = scene_frames(
        road,
        traffic.agents,
        sim,
        statics,
        walkers,
        step_micros,
        t_s,
        d_ego,
        ego_params,
        scen,
    )
    return Segment(
        context_name=name,
        time_of_day=tod,
        weather=weather,
        location=location,
        road=road,
        frames=frames,
        truth=truth,
        signals=list(sim.signals),
    )
