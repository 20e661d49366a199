"""The figures of a ``drivecast sumo`` run, from what SUMO recorded (simulation/sumo_loop.py).

Per run (the policy's, and SUMO-IDM's in its place), over each controlled vehicle's steps up to
its collision (where it became a wreck, simulation/sumo_loop.py) or its last:

- ``collisions``: the controlled vehicles that drove into another car (every collider and
  victim pair SUMO reported, a car that hits a wreck included, is in ``collision_list`` and
  in SUMO's collision output), and the failures (a non-finite prediction);
- TTC (``simulation.metrics.ttc_s``: bumper gap over closing speed while closing): the
  smallest, and the share of vehicle-steps under ``TTC_THRESHOLD_S``; the smallest gap.

For the generated platoon, the run as a ``simulation.platoon.Platoon`` (``as_platoon``): the
leader and the followers' trajectories on the platoon's clock, a follower's ending at its
collision, every one at a failure, so that its string stability (peak speed deviations,
amplification ratios, the verdict) is the platoon's own (``simulation.platoon.stability``).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

import numpy as np

from simulation.metrics import TTC_THRESHOLD_S, ttc_s
from simulation.platoon import Platoon
from simulation.sumo_loop import Collision, SumoRun
from simulation.sumo_scenario import Scenario


def ends(run: SumoRun) -> tuple[dict[str, int], list[Collision]]:
    """``(last, counted)``: each controlled vehicle's last counted step (its first collision as
    the collider, where it became a wreck, else its last step in the network) and the
    collisions counted (each such first one)."""
    counted: dict[str, Collision] = {}
    for c in run.collisions:  # in the order SUMO reported them
        if c.collider in run.controlled:
            counted.setdefault(c.collider, c)
    last = {}
    for veh in run.controlled:
        steps = run.tracks[veh].step
        last[veh] = counted[veh].step if veh in counted else (steps[-1] if steps else -1)
    return last, list(counted.values())


def safety(run: SumoRun) -> dict[str, Any]:
    """The run's safety figures (module docstring)."""
    last, counted = ends(run)
    ttc, gaps = [], []
    for veh in run.controlled:
        t = run.tracks[veh]
        keep = np.asarray(t.step) <= last[veh]
        gap = t.array("gap_m")[keep]
        has = np.isfinite(gap)
        ttc.append(np.where(has, ttc_s(np.where(has, gap, 0.0), t.array("speed_mps")[keep],
                                       np.where(has, t.array("leader_speed_mps")[keep], 0.0)),
                            np.inf))  # fmt: skip
        gaps.append(gap[has])
    all_ttc = np.concatenate(ttc) if ttc else np.zeros(0)
    all_gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    return {
        "vehicles": len(run.controlled),
        "vehicle_steps": int(all_ttc.size),
        "collisions": len(counted),
        "failures": len(run.failures),
        "min_ttc_s": float(all_ttc.min()) if all_ttc.size else math.inf,
        "ttc_under_share": float(np.mean(all_ttc < TTC_THRESHOLD_S)) if all_ttc.size else 0.0,
        "min_gap_m": float(all_gaps.min()) if all_gaps.size else math.inf,
        "collision_list": [asdict(c) for c in run.collisions],
        "failure_list": [{"vehicle": v, "step": k} for v, k in run.failures.items()],
    }


def as_platoon(run: SumoRun, scenario: Scenario, perturbation: str, time_s: np.ndarray):
    """The generated platoon's run as a ``Platoon`` (module docstring): vehicle 0 the leader,
    positions from the leader's first one (as the platoon's), one frame per step."""
    names = [scenario.leader, *scenario.followers]
    n, frames = len(scenario.followers), len(time_s)
    pos, speed, accel = (np.full((n + 1, frames), np.nan) for _ in range(3))
    gap = np.full((n, frames), np.nan)
    for i, veh in enumerate(names):
        t = run.tracks.get(veh)
        if t is None:
            continue
        at = np.asarray(t.step, int)
        pos[i, at] = t.array("position_m")
        speed[i, at] = t.array("speed_mps")
        accel[i, at] = t.array("accel_mps2")
        if i:
            gap[i - 1, at] = t.array("gap_m")
    pos -= pos[0, 0]
    end = np.full(n + 1, frames - 1)
    last, counted = ends(run)
    colliders = {c.collider for c in counted}
    collided = np.array([veh in colliders for veh in scenario.followers], bool)
    for i, veh in enumerate(scenario.followers):
        if veh in last:
            end[i + 1] = last[veh]
    failed_at = min(run.failures.values(), default=-1)
    if failed_at >= 0:
        end[1:] = np.minimum(end[1:], failed_at)
    after = np.arange(frames)[None, :] > end[:, None]
    for arr in (pos, speed, accel):
        arr[after] = np.nan
    gap[after[1:]] = np.nan
    return Platoon(perturbation, np.asarray(time_s), pos, speed, accel, gap, end, collided,
                   int(failed_at))  # fmt: skip


def safety_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The runs' table: a markdown row per driver (and perturbation)."""
    out = ["| driver | scenario | vehicles | collisions | failures | min TTC s | "
           f"TTC < {TTC_THRESHOLD_S:g} s share | min gap m | largest ratio | string stable |",
           "|" + "---|" * 10]  # fmt: skip
    for r in rows:
        s = r["safety"]
        ratio = r.get("largest_ratio")
        ratio_text = "" if ratio is None or math.isnan(ratio) else f"{ratio:.3f}"
        stable = {True: "yes", False: "no", None: "not judged"}.get(r.get("string_stable"), "")
        out.append(f"| {r['driver']} | {r['scenario']} | {s['vehicles']} | {s['collisions']} | "
                   f"{s['failures']} | {_num(s['min_ttc_s'])} | {s['ttc_under_share']:.3f} | "
                   f"{_num(s['min_gap_m'])} | {ratio_text} | "
                   f"{stable if 'string_stable' in r else ''} |")  # fmt: skip
    return out


def _num(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:.2f}"
