"""The simulation loop: every moving agent steps through the segment's times, following the
car in front with an IDM driver (the Waymo car with its hidden policy, policy.py), stopping at
lights and changing lanes when scripted (a cutting-in car indicates first), so that nothing
overlaps. Actuated lights turn when the Waymo car approaches (signals.py); what the Waymo car
notices of the camera-only cues, and when it reacts, is recorded per step (cues.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipelines.synthetic import cues, policy
from pipelines.synthetic.labels import LABEL_RANGE_M
from pipelines.synthetic.roads import curvature_at, road_point, wrap_angle
from pipelines.synthetic.scene import LIGHT_GREEN, TYPE_VEHICLE, Road
from pipelines.synthetic.signals import JUNCTION_WIDTH_M, Signal, should_turn
from pipelines.synthetic.timeline import FRAME_DT_S
from pipelines.synthetic.traffic import Agents, LaneChange, cut_in_band

# Cars overlap laterally (one follows the other) when their sides are closer than this (m).
LATERAL_MARGIN_M = 0.3


@dataclass
class Record:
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
    indicator: np.ndarray  # (n_steps, n_agents) int8: +1 left / -1 right indicator lit, else 0
    ego_cues: cues.CueRecord  # what the Waymo car noticed and reacted to, per step
    signals: list[Signal]  # the lights as they ran (actuated ones with their change times)


def smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosine blend 0 -> 1 over u in [0, 1] and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u), 0.5 * np.pi * np.sin(np.pi * u)


def leaders(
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


def run(
    rng: np.random.Generator,
    road: Road,
    ag: Agents,
    v_target: np.ndarray,
    t_s: np.ndarray,
    signals: list[Signal],
    lane_changes: list[LaneChange],
    ego: policy.DriverParams,
    kmax_fwd: np.ndarray,
    kmax_bwd: np.ndarray,
) -> Record:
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
    lanes = LaneChanges(lane_changes, n)
    signals = list(signals)  # actuated ones are replaced when they turn
    s_max = float(road.s_m[-1])
    accept_yellow = np.full(n, 3.5)
    accept_yellow[0] = ego.yellow_decel_mps2
    eyes = cues.Eyes(ego, n_steps, FRAME_DT_S, LABEL_RANGE_M)
    committed: set[int] = set()  # lights the Waymo car has decided to stop for
    rec = Record(
        *(np.zeros((n_steps, n)) for _ in range(6)),
        brake=np.zeros((n_steps, n), dtype=bool),
        active=np.zeros((n_steps, n), dtype=bool),
        s=np.zeros((n_steps, n)),
        d=np.zeros((n_steps, n)),
        lead=np.full(n_steps, -1),
        lead_gap=np.full(n_steps, np.inf),
        indicator=np.zeros((n_steps, n), dtype=np.int8),
        ego_cues=eyes.rec,
        signals=signals,
    )
    for k in range(n_steps):
        s = ag.direction * p
        active &= (s > 5.0) & (s < s_max - 5.0)
        kappa = curvature_at(road, s)
        # Lateral position and slope dd/dsigma along a lane change.
        u = (sigma - lc_sigma0) / lc_len
        blend, dblend = smoothstep(u)
        d = np.where(changing, d_from + (d_to - d_from) * blend, d)
        slope = np.where(changing, (d_to - d_from) * dblend / lc_len, 0.0)
        done = changing & (u >= 1.0)
        d[done] = d_to[done]
        changing &= ~done
        lanes.finished(done)
        stretch = 1.0 - kappa * d

        xy, h = road_point(road, s, d)
        heading = h + np.where(ag.direction > 0, 0.0, np.pi) + ag.direction * np.arctan(slope)
        dt_prev = t_s[k] - t_s[k - 1] if k else FRAME_DT_S
        yaw_rate = (
            np.zeros(n) if heading_prev is None else wrap_angle(heading - heading_prev) / dt_prev
        )
        heading_prev = heading

        # A car turning across lanes sweeps a wider band than its width.
        yaw = np.arctan(np.abs(slope))
        band = ag.width * np.cos(yaw) + ag.length * np.sin(yaw)
        lead = np.full(n, -1)
        gap = np.full(n, np.inf)
        for idx in groups:
            if len(idx):
                lead[idx], gap[idx] = leaders(
                    idx, p, d, d_to, changing, band, ag.length, stretch, active
                )
        rec.x[k], rec.y[k], rec.heading[k] = xy[:, 0], xy[:, 1], wrap_angle(heading)
        rec.v[k], rec.a[k], rec.yaw_rate[k] = v, applied, yaw_rate
        rec.brake[k], rec.active[k], rec.s[k], rec.d[k] = brake, active, s, d
        rec.lead[k], rec.lead_gap[k] = lead[0], gap[0]
        rec.indicator[k] = lanes.lit(t_s[k])

        # Actuated lights turn as the Waymo car approaches with nobody of its lane between.
        ego_front = p[0] + ag.length[0] / 2
        for i, g in enumerate(signals):
            dist = (g.stop_s_m - ego_front) * stretch[0]
            between = bool(lead[0] >= 0 and gap[0] < dist)
            # One step more than the reaction time: it acts on what it saw at the next step.
            rt = ego.reaction_s + FRAME_DT_S
            # A car speeding up (off again after the last light) is judged at the speed it
            # will have when its brakes bite, so that the stop stays within what it accepts.
            v_turn = float(v[0] + max(float(a[0]), 0.0) * (rt + ego.pedal_tau_s))
            if should_turn(g, dist, v_turn, rt, ego.yellow_decel_mps2, between):
                signals[i] = replace(g, t_change_s=float(t_s[k]))

        # What the Waymo car sees, and the braking terms of its hidden policy.
        stop_gap = stop_line_gaps(signals, t_s[k], p, ag, v, stretch, accept_yellow)
        # The light as it looked a reaction time ago decides, at today's distance and speed;
        # a stop once decided on at yellow is carried through.
        now_gap, _ = ego_stop_line(signals, t_s[k], ego_front, v[0], stretch[0], ego, committed)
        seen_gap, seen_i = ego_stop_line(
            signals, t_s[k] - ego.reaction_s, ego_front, v[0], stretch[0], ego, committed
        )
        if seen_i >= 0:
            committed.add(seen_i)
        j = int(lead[0])
        merger, merger_gap = lanes.merger(p, d[0], ag.length, stretch[0], j)
        seen = eyes.see(
            k,
            float(v[0]),
            j,
            float(gap[0]),
            float(v[j]) if j >= 0 else 0.0,
            bool(j >= 0 and brake[j]),
            float(np.hypot(xy[j, 0] - xy[0, 0], xy[j, 1] - xy[0, 1])) if j >= 0 else np.inf,
            now_gap,
            seen_gap,
            merger,
            merger_gap,
            float(v[merger]) if merger >= 0 else 0.0,
            bool(merger >= 0 and rec.indicator[k, merger] != 0),
        )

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
        stop_term = np.where(
            np.isfinite(stop_gap),
            policy.idm_interaction(v, v, stop_gap, 0.5, ag.headway, ag.a_max, ag.b),
            0.0,
        )
        cmd = policy.idm_free(v, v0, ag.a_max, ag.b_free) + np.minimum(interaction, stop_term)
        cmd = np.clip(cmd, -policy.MAX_DECEL_MPS2, policy.MAX_ACCEL_MPS2)

        dt = t_s[k + 1] - t_s[k] if k < n_steps - 1 else FRAME_DT_S
        decay = math.exp(-dt / ego.noise_tau_s)
        noise = noise * decay + ego.noise_std_mps2 * math.sqrt(1 - decay**2) * rng.normal()
        decision = policy.ego_decision(ego, float(v[0]), float(v_curve[0]), seen, noise)
        eyes.record(k, decision)
        cmd[0] = decision.command_mps2
        if k == n_steps - 1:
            break

        # Scripted lane changes start once the target lane has room.
        for i, d_target, length_s in lanes.starting(t_s[k], p, d, v, ag, stretch, active, changing):
            changing[i], d_from[i], d_to[i] = True, d[i], d_target
            # At least 30 m of road, so that a slow car does not turn sharply across.
            lc_sigma0[i], lc_len[i] = sigma[i], max(v[i] * length_s, 30.0)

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


class LaneChanges:
    """The scripted lane changes of a segment as they play out, and the indicators they set.

    A lane change is tried from ``t_from_s`` until ``t_until_s``. One with ``indicate_s`` picks
    its car (a cut-in: ``cut_in_candidate``) and blinks towards the target lane for that long
    before it moves over, keeping the indicator on until it is in the lane.
    """

    def __init__(self, lane_changes: list[LaneChange], n_agents: int) -> None:
        self.todo = list(lane_changes)
        self.agent = {id(lc): lc.agent for lc in lane_changes}
        self.move_at = {id(lc): -math.inf for lc in lane_changes}
        self.side = np.zeros(n_agents, dtype=np.int8)  # +1 left, -1 right while indicating
        self.t_on = np.zeros(n_agents)
        self.target = np.full(n_agents, np.nan)  # the lateral offset an indicator points to

    def lit(self, t_s: float) -> np.ndarray:
        """(n_agents,) int8: the side whose indicator lamps are lit at ``t_s``, else 0."""
        return np.where(cues.blink_lit(t_s, self.t_on), self.side, 0).astype(np.int8)

    def finished(self, done: np.ndarray) -> None:
        """Agents ``done`` (bool) have completed their lane change: indicators off."""
        self.side[done] = 0

    def merger(
        self, p: np.ndarray, d_ego: float, length: np.ndarray, stretch_ego: float, lead: int
    ) -> tuple[int, float]:
        """The nearest car ahead of the Waymo car indicating towards its lane, within
        ``cues.MERGER_RANGE_M`` and not yet its lead, and its bumper gap (m); (-1, inf) if
        none."""
        towards = (self.side != 0) & (np.abs(self.target - d_ego) < 0.5)
        towards[0] = False
        if lead >= 0:
            towards[lead] = False
        gap = (p - p[0]) * stretch_ego - (length + length[0]) / 2
        ok = towards & (gap > 0.0) & (gap < cues.MERGER_RANGE_M)
        if not ok.any():
            return -1, math.inf
        i = int(np.flatnonzero(ok)[np.argmin(gap[ok])])
        return i, float(gap[i])

    def starting(self, t_s: float, p, d, v, ag: Agents, stretch, active, changing):
        """The lane changes that start at ``t_s``: (agent, target offset, duration s); an
        agent already ``changing`` lanes waits."""
        out = []
        for lc in list(self.todo):
            key = id(lc)
            i = self.agent[key]
            if t_s > lc.t_until_s:
                self.todo.remove(lc)
                if i >= 0 and self.side[i] and self.move_at[key] > -math.inf:
                    self.side[i] = 0  # gave up before moving over
                continue
            if t_s < lc.t_from_s:
                continue
            if i < 0:
                i = cut_in_candidate(lc, p, d, v, ag, stretch, active)
                if i >= 0 and lc.indicate_s > 0.0:
                    self.agent[key], self.move_at[key] = i, t_s + lc.indicate_s
                    self.side[i] = 1 if lc.d_to > d[i] else -1
                    self.t_on[i], self.target[i] = t_s, lc.d_to
                    continue
            if t_s < self.move_at[key] or i < 0:
                continue
            if not changing[i] and lane_has_room(i, lc.d_to, p, d, v, ag, stretch, active):
                self.todo.remove(lc)
                out.append((i, lc.d_to, lc.length_s))
        return out


def cut_in_candidate(
    lc: LaneChange,
    p: np.ndarray,
    d: np.ndarray,
    v: np.ndarray,
    ag: Agents,
    stretch: np.ndarray,
    active: np.ndarray,
) -> int:
    """The nearest car in lanes ``lc.from_d`` within ``cut_in_band`` ahead of the Waymo car
    (bumper to bumper), less than 6 m/s slower, with room to move in front of it; -1 if
    none."""
    in_lanes = np.zeros(len(p), dtype=bool)
    for dl in lc.from_d:
        in_lanes |= np.abs(d - dl) < 0.3
    gap = (p - p[0]) * stretch[0] - (ag.length + ag.length[0]) / 2
    ok = in_lanes & active & (ag.types == TYPE_VEHICLE) & (ag.direction > 0)
    # Nobody cuts in front of a car much faster than themselves.
    closing = np.maximum(v[0] - v, 0.0)
    lo, hi = cut_in_band(v[0], closing, lc.max_gap_m)
    ok &= (closing < 6.0) & (gap > lo) & (gap < hi)
    for i in np.flatnonzero(ok)[np.argsort(gap[ok], kind="stable")]:
        if lane_has_room(int(i), lc.d_to, p, d, v, ag, stretch, active):
            return int(i)
    return -1


def lane_has_room(
    i: int,
    d_target: float,
    p: np.ndarray,
    d: np.ndarray,
    v: np.ndarray,
    ag: Agents,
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


def ego_stop_line(
    signals: list[Signal],
    t: float,
    front_p: float,
    v: float,
    stretch: float,
    ego: policy.DriverParams,
    committed: set[int],
) -> tuple[float, int]:
    """The Waymo car's stop line at time ``t`` (its front at ``front_p``): the gap (m) to the
    nearest light within ``policy.LIGHT_RANGE_M`` it must stop at, and that light's index;
    (inf, -1) if none. A light in ``committed`` is stopped for at yellow whenever the car
    still can (a stop once begun is not given up)."""
    best, index = math.inf, -1
    for i, g in enumerate(signals):
        state = g.state(t)
        if state == LIGHT_GREEN:
            continue
        dist = (g.stop_s_m - front_p) * stretch
        accept = policy.MAX_DECEL_MPS2 if i in committed else ego.yellow_decel_mps2
        if dist < best and bool(policy.must_stop_for_light(state, dist, v, accept)):
            best, index = dist, i
    if best > policy.LIGHT_RANGE_M:
        return math.inf, -1
    return float(best), index


def stop_line_gaps(
    signals: list[Signal],
    t: float,
    p: np.ndarray,
    ag: Agents,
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
