"""From the simulated steps to scene frames (what the cameras see and the labels hold) and
the ground truth of each frame."""

from __future__ import annotations

import math

import numpy as np

from pipelines.synthetic import cues, policy
from pipelines.synthetic.ego import EGO_LENGTH_M, ego_pose
from pipelines.synthetic.roads import curvature_at, road_point, wrap_angle
from pipelines.synthetic.scene import Actor, GroundTruth, Road, SceneFrame, TrafficLight
from pipelines.synthetic.scenery import Walkers, walkers_at
from pipelines.synthetic.signals import JUNCTION_WIDTH_M
from pipelines.synthetic.simulation import Record
from pipelines.synthetic.timeline import WARMUP_STEPS
from pipelines.synthetic.traffic import Agents

ON_CURVE_CURVATURE_PER_M = 1.0 / 1000.0  # |curvature| above this counts as a curve
RENDER_RANGE_M = 160.0  # actors farther than this from the Waymo car are left out of a frame


def scene_frames(
    road: Road,
    ag: Agents,
    rec: Record,
    statics: list[Actor],
    walkers: Walkers,
    step_micros: np.ndarray,
    t_s: np.ndarray,
    d_ego: float,
    ego: policy.DriverParams,
    scenario: str,
) -> tuple[list[SceneFrame], GroundTruth]:
    """Scene frames (the recorded steps after warm-up) and the ground truth of each; the
    lights are those of ``rec`` (as they ran)."""
    first = WARMUP_STEPS
    n_frames = len(t_s) - first
    static_xy = np.array([a.center[:2] for a in statics]).reshape(-1, 2)
    heads = []  # (signal, position, facing): one head over each lane of the ego's direction
    signals = rec.signals  # as they ran: actuated ones with their change times
    for g in signals:
        s_head = g.stop_s_m + JUNCTION_WIDTH_M
        for lane in range(road.n_lanes):
            xy, h = road_point(road, np.float64(s_head), np.float64(road.lateral_offset_m(lane)))
            heads.append((g, np.array([xy[0], xy[1], 5.5]), float(wrap_angle(float(h) + math.pi))))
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
                indicator=int(rec.indicator[k, i]),
                beacon=bool(ag.beacon[i]),
            )
            for i in np.flatnonzero(near)
        ]
        in_range = np.hypot(*(static_xy - center).T) < RENDER_RANGE_M
        actors += [statics[i] for i in np.flatnonzero(in_range)]
        actors += walkers_at(road, walkers, t, center, RENDER_RANGE_M)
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
        **cues.cue_flags(rec.ego_cues, sl),
        policy_reacting_to=cues.reacting_to(rec.ego_cues, sl),
    )
    return frames, truth
