"""The replay: every event's leader moves as logged, a registered model drives its follower.

All events step together: at each step the windows of every event still running go through
one batched forward (``serving.predictor.Predictor.forward``, the server's own). Per event:

- The first ``history`` frames (the model's 10 observed frames plus the 4 its trailing average
  reads before them) are the log's: the follower starts at its logged state at the last of
  them (step 0).
- At step k the model sees the window of its *simulated* history and drives through
  ``simulation.policy.Policy``: the recipe's causal smoothing, one batched forward, the first
  predicted step's ``accel_long_mps2`` applied over the log's real dt to frame k + 1, clipped
  to ``ACCEL_BOUNDS_MPS2``; speed never goes below 0 (the applied acceleration is the speed
  change actually made).
- Motion is along the follower's logged path (arc length s, m): ``s_{k+1} = s_k + (v_k +
  v_{k+1}) / 2 * dt`` (the trapezoid), and the logged position is the same integral of the
  logged speed. The leader stays where the log has it on that path (logged position + logged
  gap), so the simulated gap is ``logged gap + logged position - simulated position``.
- The follower's simulated columns are the ones its motion changes, computed as the ETL
  computes them (feature_store/features.py): ``speed_long_mps`` (own speed),
  ``accel_long_mps2`` (the velocity difference over dt), ``front_gap_m`` (path gap) and
  ``front_rel_speed_long_mps`` (the front car's logged speed minus the simulated one). Every
  other input (lateral speed and acceleration, yaw rate, curvature, the front car's lateral
  offset, speeds and acceleration, the traffic count) is the log's at the same step.
- ``moved`` is that step's rule (the trapezoid, the path gap, the relative speed) and
  ``SIMULATED`` the columns it changes, on numpy arrays or torch tensors alike: closed-loop
  fine-tuning (simulation/finetune.py) rolls the same rule out differentiably.
- An event ends at its last frame, at a collision (the bumper-to-bumper gap ``gap - ego
  front`` reaches 0: the step is kept and the follower stops there), or when the model
  returns a non-finite acceleration (a failure: the steps before it are kept).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from serving.predictor import Predictor
from simulation.events import Event
from simulation.policy import ACCEL, ACCEL_BOUNDS_MPS2, GAP, REL_SPEED, SPEED, Policy

LEAD_SPEED = "front_speed_long_mps"
# Columns the replay reads from the log besides the model's inputs.
LOGGED_COLUMNS = (SPEED, ACCEL, GAP, LEAD_SPEED)
# The inputs the follower's motion changes: own speed, own acceleration, gap, relative speed.
SIMULATED = (SPEED, ACCEL, GAP, REL_SPEED)


def moved(position_m, speed_mps, new_speed_mps, dt_s, logged_gap_m, logged_position_m,
          lead_speed_mps):  # fmt: skip
    """The follower's next ``(position, gap, relative speed)`` once it goes from
    ``speed_mps`` to ``new_speed_mps`` over ``dt_s`` (module docstring): the trapezoid along
    its path, the leader where the log has it (``logged_gap_m + logged_position_m`` at the new
    frame; the path gap from the vehicle-frame origin, as ``front_gap_m``) and the front car's
    logged speed minus the new one. Numpy arrays or torch tensors alike."""
    position = position_m + (speed_mps + new_speed_mps) / 2 * dt_s
    return position, logged_gap_m + logged_position_m - position, lead_speed_mps - new_speed_mps


@dataclass(frozen=True)
class EventData:
    """One event's logged frames: ``timestamp_micros`` ``(n,)`` int64, ``dt_s`` ``(n,)`` s
    since the previous frame, and ``columns``: frames column name → ``(n,)`` float64 raw
    values as the store holds them (vehicle frame of each frame)."""

    event: Event
    timestamp_micros: np.ndarray
    dt_s: np.ndarray
    columns: dict[str, np.ndarray]

    @property
    def n(self) -> int:
        return len(self.timestamp_micros)

    def logged_position_m(self) -> np.ndarray:
        """``(n,)`` m along the follower's path from the event's first frame: the trapezoid
        integral of the logged ``speed_long_mps``."""
        v, dt = self.columns[SPEED], self.dt_s
        steps = np.zeros(self.n)
        steps[1:] = (v[1:] + v[:-1]) / 2 * dt[1:]
        return np.cumsum(steps)


@dataclass
class Rollout:
    """One event driven by one model: rows from step 0 (the start state, the log's) to the
    event's end; every array ``(steps,)``. Positions m along the path, speeds m/s,
    accelerations m/s^2, gaps m bumper to bumper."""

    event: Event
    timestamp_micros: np.ndarray
    dt_s: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    gap_m: np.ndarray
    logged_position_m: np.ndarray
    logged_speed_mps: np.ndarray
    logged_accel_mps2: np.ndarray
    logged_gap_m: np.ndarray
    leader_speed_mps: np.ndarray
    collided: bool = False
    failed: bool = False

    @property
    def steps(self) -> int:
        return len(self.timestamp_micros)


@dataclass
class Replay:
    """The rollouts of one model, in the events' order; ``windows`` (when kept) are the
    smoothed windows of each step's batched forward, for the benchmark."""

    rollouts: list[Rollout]
    follower_steps: int
    windows: list[np.ndarray] = field(default_factory=list)


def replay(
    model: Predictor,
    events: list[EventData],
    ego_front_m: float,
    bounds: tuple[float, float] = ACCEL_BOUNDS_MPS2,
    keep_windows: bool = False,
    start: int | None = None,
) -> Replay:
    """Drive every event's follower with ``model`` (module docstring). ``ego_front_m``: the
    follower's front bumper ahead of its vehicle-frame origin (m), which ``front_gap_m``
    measures from. ``start`` (at least, and by default, ``model.history``): the logged frames
    before the first simulated one, the same for every model of a comparison. Events need more
    frames than ``start``."""
    policy = Policy(model, bounds)
    h = policy.history
    first = max(h, start or h)
    names = list(policy.inputs)
    short = [d.event for d in events if d.n <= first]
    if short:
        raise ValueError(f"{len(short)} events have no more than the {first} logged frames")
    e_count, width = len(events), max(d.n for d in events)
    n = np.array([d.n for d in events])

    def padded(get) -> np.ndarray:
        out = np.zeros((e_count, width))
        for i, d in enumerate(events):
            out[i, : d.n] = get(d)
        return out

    x = np.zeros((e_count, width, len(names)))  # (E, L, F) raw inputs, simulated in place
    for i, d in enumerate(events):
        x[i, : d.n] = np.stack([d.columns[c] for c in names], axis=1)
    col = {c: names.index(c) for c in SIMULATED if c in names}
    dt = padded(lambda d: d.dt_s)
    pos_log = padded(EventData.logged_position_m)
    v_log, a_log = padded(lambda d: d.columns[SPEED]), padded(lambda d: d.columns[ACCEL])
    gap_log, lead = padded(lambda d: d.columns[GAP]), padded(lambda d: d.columns[LEAD_SPEED])
    pos, v, a, gap = pos_log.copy(), v_log.copy(), a_log.copy(), gap_log.copy()
    end = np.full(e_count, first - 1)  # last local index each event has reached
    done = np.zeros(e_count, bool)
    failed = np.zeros(e_count, bool)
    collided = np.zeros(e_count, bool)
    windows: list[np.ndarray] = []
    steps = 0
    for k in range(first - 1, width - 1):
        idx = np.flatnonzero(~done & (k + 1 < n))
        if idx.size == 0:
            break
        act = policy.step(x[idx, k - h + 1 : k + 1], v[idx, k], dt[idx, k + 1])
        if keep_windows:
            windows.append(act.inputs)
        bad = act.failed
        failed[idx[bad]] = done[idx[bad]] = True
        idx, v_new = idx[~bad], act.speed_mps[~bad]
        steps += idx.size
        step_dt = dt[idx, k + 1]
        a[idx, k + 1] = act.accel_mps2[~bad]
        pos[idx, k + 1], gap[idx, k + 1], rel = moved(
            pos[idx, k], v[idx, k], v_new, step_dt, gap_log[idx, k + 1], pos_log[idx, k + 1],
            lead[idx, k + 1],
        )  # fmt: skip
        v[idx, k + 1] = v_new
        for name, values in zip(SIMULATED, (v_new, a[idx, k + 1], gap[idx, k + 1], rel),
                                strict=True):  # fmt: skip
            if name in col:
                x[idx, k + 1, col[name]] = values
        end[idx] = k + 1
        hit = gap[idx, k + 1] - ego_front_m <= 0
        collided[idx[hit]] = done[idx[hit]] = True
    out = []
    for i, d in enumerate(events):
        s = slice(first - 1, end[i] + 1)
        out.append(
            Rollout(
                d.event,
                d.timestamp_micros[s],
                d.dt_s[s],
                pos[i, s],
                v[i, s],
                a[i, s],
                gap[i, s] - ego_front_m,
                pos_log[i, s],
                v_log[i, s],
                a_log[i, s],
                gap_log[i, s] - ego_front_m,
                lead[i, s],
                bool(collided[i]),
                bool(failed[i]),
            )  # fmt: skip
        )
    return Replay(out, steps, windows)
