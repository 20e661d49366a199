"""Closed-loop fine-tuning: a registered open-loop torch model trained through the replay.

A model fitted open loop (behaviour cloning, training/) always sees the logged history, in
which the follower never drifts: its own recent acceleration explains almost everything, so it
never learns to correct a drift (covariate shift), and in a replay its drift compounds into
collisions (docs/simulation.md). Fine-tuning rolls the model out in torch behind the logged
leaders of the **training** events, over short horizons from many start points, and
backpropagates a loss on the simulated trajectory against the log through the whole rollout.

**The rollout is the replay's, by the same code** (``rollout``): every step the window of the
simulated history goes through ``simulation.policy.Policy.step_tensor`` (the recipe's trailing
smoothing as ``serving.predictor.smoothing_weights``, the smoothing's own code run on the
identity; training's ``Predictor.differentiable``, the checkpoint's normalisers, model and
persistence for a residual form; the clip to ``ACCEL_BOUNDS_MPS2`` and speed >= 0 of
``simulation.policy.applied``), and ``simulation.replay.moved`` gives the new position
(trapezoid), path gap (logged gap + logged position - simulated position) and relative speed
(the front car's logged speed minus the simulated one); the columns ``simulation.replay.
SIMULATED`` take those values, every other input is the log's. Tests check that a rollout
reproduces the numpy replay's trajectory.

**Samples** (``starts``): every ``stride``-th frame ``s`` of a training event that has the
policy's ``history`` frames up to it and ``steps`` frames after it; the follower starts there
and drives ``steps`` steps (the horizon). An epoch is every sample once, in shuffled batches.
**Perturbed starts** (``draw_offsets``, ``perturbed``): each sample of each epoch starts off
its logged state by a fresh normal draw of speed (s.d. ``perturb_speed_mps``) and position
(s.d. ``perturb_gap_m``), cut at two s.d.: as if it had driven that much faster all through
its history (its speed, gap and relative speed in the window changed to match; acceleration
and the rest as logged) and were that far ahead now, while the leader and the targets stay the
log's, so the loss teaches it to come back to the logged gap: the drift a logged follower never
shows. A draw whose history would drive backwards or come within ``MIN_START_GAP_M`` of the
leader is not applied. Without it the fine-tuning overfitted the few training events and never
beat the base on validation (docs/simulation.md).

**The loss** of a batch, means over its samples and steps (``FinetuneConfig``): the Huber loss
of the simulated gap minus the logged gap (delta ``gap_delta_m``), plus ``speed_weight`` times
the Huber loss of the speed error (delta ``speed_delta_mps``), plus ``safety_weight`` times the
mean square of how far the bumper-to-bumper gap falls short of ``max(safe_gap_m, safe_ttc_s x
closing speed)`` (capped at the log's own gap, which the model is not punished for matching):
a barrier as the gap approaches 0 or the time-to-collision 1.5 s. Adam, the gradient's norm
clipped to ``grad_clip``.

**Validation and the choice of epoch** (``validate``): after every epoch the numpy replay
itself (``simulation.replay.replay``, what ``drivecast simulate`` runs) drives the
**validation** events from the frame simulate starts at, and ``stress`` drives each of them
all through again from the ``STRESS`` starts (2 m/s faster and 5 m ahead, 3 m/s and 8 m,
2 m/s slower and 5 m behind: the drifts the replay shows), counting the runs that collide; the
epoch kept is the best by (replay collisions and failures, then stress collisions, then steps
under 1.5 s TTC beyond the log's own, then the pooled spacing RMSE: ``selection_key``), and
training stops after ``patience`` epochs without a better one. Epoch 0 is the base model, so
the result is never worse than the base on validation by that order; the test events are never
read here.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from simulation import metrics as m
from simulation.policy import GAP, REL_SPEED, SPEED, Policy
from simulation.replay import LEAD_SPEED, SIMULATED, EventData, moved, replay


@dataclass(frozen=True)
class FinetuneConfig:
    """The fine-tuning's settings (module docstring)."""

    epochs: int = 20
    horizon_s: float = 6.0
    stride: int = 2
    batch_size: int = 32
    lr: float = 1e-4
    patience: int = 6
    seed: int = 0
    gap_delta_m: float = 1.0
    speed_weight: float = 1.0
    speed_delta_mps: float = 0.5
    safety_weight: float = 1.0
    safe_gap_m: float = 2.0
    safe_ttc_s: float = m.TTC_THRESHOLD_S
    grad_clip: float = 1.0
    perturb_speed_mps: float = 3.0
    perturb_gap_m: float = 8.0


@dataclass(frozen=True)
class Starts:
    """Samples of ``history + steps`` logged frames each, float64 tensors ``(S, history +
    steps)`` (``x``: ``(S, history + steps, F)`` raw inputs in the policy's order): ``dt``
    (s since the frame before), ``position`` (the logged position along the path, m, 0 at the
    start frame, the ``history``-th), ``gap`` (logged ``front_gap_m``), ``speed`` (logged own
    speed) and ``lead`` (the front car's logged speed); ``event`` and ``frame`` ``(S,)``: the
    event (its index) and its frame the follower starts at."""

    x: Tensor
    dt: Tensor
    position: Tensor
    gap: Tensor
    speed: Tensor
    lead: Tensor
    event: np.ndarray
    frame: np.ndarray

    def __len__(self) -> int:
        return len(self.event)

    def take(self, idx: np.ndarray) -> Starts:
        t = torch.as_tensor(idx)
        return Starts(self.x[t], self.dt[t], self.position[t], self.gap[t], self.speed[t],
                      self.lead[t], self.event[idx], self.frame[idx])  # fmt: skip


def starts(
    events: list[EventData], inputs: tuple[str, ...], history: int, steps: int, stride: int = 1
) -> Starts:
    """Every ``stride``-th start frame of ``events`` with ``history`` frames up to it (itself
    the last) and ``steps`` after it (module docstring)."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "dt", "position", "gap",
                                                          "speed", "lead")}  # fmt: skip
    event, frame = [], []
    span = history + steps
    for i, d in enumerate(events):
        x = np.stack([d.columns[c] for c in inputs], axis=1)
        pos = d.logged_position_m()
        for s in range(history - 1, d.n - steps, stride):
            rows = slice(s - history + 1, s + steps + 1)
            parts["x"].append(x[rows])
            parts["dt"].append(d.dt_s[rows])
            parts["position"].append(pos[rows] - pos[s])
            parts["gap"].append(d.columns[GAP][rows])
            parts["speed"].append(d.columns[SPEED][rows])
            parts["lead"].append(d.columns[LEAD_SPEED][rows])
            event.append(i)
            frame.append(s)
    if not event:
        empty = {k: torch.zeros((0, span), dtype=torch.float64) for k in parts}
        empty["x"] = torch.zeros((0, span, len(inputs)), dtype=torch.float64)
        return Starts(**empty, event=np.zeros(0, int), frame=np.zeros(0, int))
    tensors = {k: torch.from_numpy(np.stack(v)).double() for k, v in parts.items()}
    return Starts(**tensors, event=np.array(event), frame=np.array(frame))


@dataclass(frozen=True)
class Trajectory:
    """A rollout's simulated states after each step, ``(S, steps)`` float64 tensors: the path
    gap (m, from the follower's vehicle-frame origin, as ``front_gap_m``), the speed (m/s) and
    the applied acceleration (m/s^2)."""

    gap: Tensor
    speed: Tensor
    accel: Tensor


def rollout(
    policy: Policy, s: Starts, speed_offset: Tensor | None = None,
    position_offset: Tensor | None = None,
) -> Trajectory:  # fmt: skip
    """Drive every sample of ``s`` with ``policy`` for its ``steps`` steps, differentiably
    (module docstring: the replay's rules, the same code). ``speed_offset`` and
    ``position_offset`` ``(S,)`` (m/s, m; default 0) start the follower off its logged state:
    as if it had driven that much faster all through its history and were that far ahead now
    (``perturbed``); the leader and the targets stay the log's."""
    h = policy.history
    names = list(policy.inputs)
    which = [k for k, c in enumerate(SIMULATED) if c in names]
    cols = torch.tensor([names.index(SIMULATED[k]) for k in which])
    x, v, pos = s.x[:, :h], s.speed[:, h - 1], s.position[:, h - 1]
    if speed_offset is not None or position_offset is not None:
        zero = torch.zeros(len(s), dtype=s.x.dtype)
        dv = zero if speed_offset is None else speed_offset
        ds = zero if position_offset is None else position_offset
        x = perturbed(s, names, h, dv, ds)
        v, pos = v + dv, pos + ds
    frames = list(x.unbind(1))  # (S, F) per frame, oldest first
    gaps, speeds, accels = [], [], []
    for j in range(h - 1, s.x.shape[1] - 1):
        dt = s.dt[:, j + 1]
        accel, v_new = policy.step_tensor(torch.stack(frames[-h:], 1), v, dt)
        pos, gap, rel = moved(pos, v, v_new, dt, s.gap[:, j + 1], s.position[:, j + 1],
                              s.lead[:, j + 1])  # fmt: skip
        values = torch.stack((v_new, accel, gap, rel), 1)[:, which]
        frames.append(s.x[:, j + 1].index_copy(1, cols, values))
        v = v_new
        gaps.append(gap)
        speeds.append(v_new)
        accels.append(accel)
    return Trajectory(torch.stack(gaps, 1), torch.stack(speeds, 1), torch.stack(accels, 1))


def _to_last(s: Starts, history: int) -> Tensor:
    """``(S, history)`` s from each history frame to the last (0 there)."""
    ahead = s.dt[:, 1:history].flip(1).cumsum(1).flip(1)
    return torch.cat([ahead, torch.zeros((len(s), 1), dtype=s.dt.dtype)], 1)


def perturbed(s: Starts, names: list[str], history: int, dv: Tensor, ds: Tensor) -> Tensor:
    """The ``history`` logged frames of ``s`` ``(S, history, F)`` of a follower that drove
    ``dv`` m/s faster than logged all through them and is ``ds`` m ahead of its logged
    position at the last one: its speed ``+ dv``, its gap ``- (ds - dv x time to the last
    frame)``, its relative speed ``- dv``; its acceleration and the rest as logged."""
    x = s.x[:, :history].clone()
    ahead = ds[:, None] - dv[:, None] * _to_last(s, history)
    for name, change in ((SPEED, dv[:, None]), (GAP, -ahead), (REL_SPEED, -dv[:, None])):
        if name in names:
            x[:, :, names.index(name)] += change
    return x


MIN_START_GAP_M = 1.0  # a perturbed history keeps at least this bumper-to-bumper gap


def draw_offsets(
    s: Starts, history: int, ego_front_m: float, cfg: FinetuneConfig, rng: np.random.Generator
) -> tuple[Tensor, Tensor] | tuple[None, None]:
    """Start offsets ``(speed, position)`` ``(S,)`` for a batch: normal with standard
    deviations ``perturb_speed_mps`` and ``perturb_gap_m``, cut at two of them; 0 for a
    sample whose perturbed history would drive backwards or come closer than
    ``MIN_START_GAP_M`` to its leader. ``(None, None)`` when both deviations are 0."""
    if not (cfg.perturb_speed_mps > 0 or cfg.perturb_gap_m > 0):
        return None, None
    draw = rng.standard_normal((2, len(s))).clip(-2, 2)
    dv = torch.from_numpy(draw[0] * cfg.perturb_speed_mps)
    ds = torch.from_numpy(draw[1] * cfg.perturb_gap_m)
    ok = _possible(s, history, ego_front_m, dv, ds)
    return dv * ok, ds * ok


def _possible(s: Starts, history: int, ego_front_m: float, dv: Tensor, ds: Tensor) -> Tensor:
    """``(S,)`` bool: the history perturbed by ``dv``, ``ds`` (``perturbed``) never drives
    backwards and keeps ``MIN_START_GAP_M`` to the leader."""
    gap = s.gap[:, :history] - ego_front_m - (ds[:, None] - dv[:, None] * _to_last(s, history))
    return ((s.speed[:, :history] + dv[:, None]) >= 0).all(1) & (gap >= MIN_START_GAP_M).all(1)


def loss_terms(
    traj: Trajectory, s: Starts, history: int, ego_front_m: float, cfg: FinetuneConfig
) -> dict[str, Tensor]:
    """The loss's terms (module docstring), scalars: ``gap``, ``speed``, ``safety`` and their
    weighted sum ``loss``."""
    huber = torch.nn.functional.huber_loss
    log_gap, log_speed, lead = (t[:, history:] for t in (s.gap, s.speed, s.lead))
    gap = huber(traj.gap, log_gap, delta=cfg.gap_delta_m)
    speed = huber(traj.speed, log_speed, delta=cfg.speed_delta_mps)
    bumper, log_bumper = traj.gap - ego_front_m, log_gap - ego_front_m
    need = (cfg.safe_ttc_s * (traj.speed - lead)).clamp(min=cfg.safe_gap_m)
    short = (torch.minimum(need, log_bumper) - bumper).clamp(min=0.0)
    safety = (short**2).mean()
    total = gap + cfg.speed_weight * speed + cfg.safety_weight * safety
    return {"loss": total, "gap": gap, "speed": speed, "safety": safety}


# The stress starts of the validation: the follower (m/s, m) faster and ahead of its logged
# state at each validation event's first simulated frame, much more so, and slower and behind.
STRESS = ((2.0, 5.0), (3.0, 8.0), (-2.0, -5.0))


def validate(policy: Policy, events: list[EventData], ego_front_m: float) -> dict[str, Any]:
    """The numpy replay of ``events`` from the frame ``drivecast simulate`` starts at: pooled
    spacing and speed RMSE, collisions, failures, steps under the TTC threshold (and the
    log's over the same steps); and ``stress``'s runs and collisions."""
    result = replay(policy.model, events, ego_front_m, start=policy.history)
    ev = [m.event_metrics(r) for r in result.rollouts]
    s = m.summarise("validation", ev, np.ones((1, len(ev))))
    return {
        "spacing_rmse_m": s.figures["spacing_rmse_m"].value,
        "speed_rmse_mps": s.figures["speed_rmse_mps"].value,
        "collisions": s.collisions,
        "failures": s.failures,
        "ttc_under_steps": int(sum(e.value("ttc_under") for e in ev)),
        "log_ttc_under_steps": int(sum(e.value("log_ttc_under") for e in ev)),
        "steps": int(sum(e.value("steps") for e in ev)),
    } | stress(policy, events, ego_front_m)


def stress(
    policy: Policy, events: list[EventData], ego_front_m: float, offsets=STRESS
) -> dict[str, Any]:
    """Each event driven all through (from the replay's first simulated frame) from each start
    of ``offsets`` (``(speed, position)`` off the logged state, ``rollout``) that its history
    allows (``_possible``): ``stress_runs``, ``stress_collisions`` (runs whose bumper gap
    reached 0) and ``stress_min_gap_m`` (the smallest bumper gap of any run)."""
    h, runs, hits, low = policy.history, 0, 0, float("inf")
    dv = torch.tensor([o[0] for o in offsets], dtype=torch.float64)
    ds = torch.tensor([o[1] for o in offsets], dtype=torch.float64)
    for d in events:
        one = starts([d], policy.inputs, h, d.n - h)
        s = one.take(np.zeros(len(offsets), int))
        ok = _possible(s, h, ego_front_m, dv, ds)
        if not ok.any():
            continue
        with torch.no_grad():
            bumper = rollout(policy, s.take(np.flatnonzero(ok.numpy())), dv[ok], ds[ok]).gap
        bumper = bumper - ego_front_m
        runs += int(ok.sum())
        hits += int((bumper <= 0).any(1).sum())
        low = min(low, float(bumper.min()))
    return {"stress_runs": runs, "stress_collisions": hits, "stress_min_gap_m": low}


def selection_key(v: dict[str, Any]) -> tuple[float, ...]:
    """The order epochs are chosen by (lower first): collisions and failures, then stress
    collisions, then steps under the TTC threshold beyond the log's own, then the spacing RMSE
    (NaN last)."""
    rmse = v["spacing_rmse_m"]
    return (v["collisions"] + v["failures"], v["stress_collisions"],
            max(0, v["ttc_under_steps"] - v["log_ttc_under_steps"]),
            rmse if np.isfinite(rmse) else float("inf"))  # fmt: skip


SELECTION = (
    "on the validation events: fewest collisions and failures, then fewest collisions from "
    "the stress starts, then fewest steps under 1.5 s TTC beyond the log's own, then the "
    "lowest pooled spacing RMSE"
)


@dataclass
class Finetuned:
    """The fine-tuning's outcome: the policy's model holds the chosen epoch's weights.
    ``history``: one record per epoch (0: the base, before any step), ``best_epoch`` the one
    kept, ``steps`` the horizon in steps, ``samples`` the training samples per epoch."""

    history: list[dict[str, Any]] = field(default_factory=list)
    best_epoch: int = 0
    steps: int = 0
    samples: int = 0
    seconds: float = 0.0

    @property
    def base(self) -> dict[str, Any]:
        return self.history[0]["validation"]

    @property
    def best(self) -> dict[str, Any]:
        return self.history[self.best_epoch]["validation"]


class Diverged(RuntimeError):
    """A fine-tuning loss became NaN or infinite."""


def horizon_steps(events: list[EventData], horizon_s: float) -> int:
    """The horizon in steps: ``horizon_s`` over the events' median frame interval (at least
    1)."""
    dts = np.concatenate([d.dt_s[1:] for d in events]) if events else np.array([0.1])
    return max(1, round(horizon_s / float(np.median(dts))))


def finetune(
    policy: Policy,
    train: list[EventData],
    val: list[EventData],
    ego_front_m: float,
    cfg: FinetuneConfig = FinetuneConfig(),
    on_epoch: Callable[[Finetuned], None] | None = None,
) -> Finetuned:
    """Fine-tune ``policy``'s torch model in place on the ``train`` events, choosing the epoch
    on the ``val`` events (module docstring); ValueError when no sample fits the horizon or
    the model has no differentiable forward, Diverged for a non-finite loss."""
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = policy.model.trained.model
    out = Finetuned(steps=horizon_steps(train, cfg.horizon_s))
    samples = starts(train, policy.inputs, policy.history, out.steps, cfg.stride)
    out.samples = len(samples)
    if not len(samples):
        raise ValueError(
            f"no training event has {policy.history + out.steps} frames: the {policy.history} "
            f"frames of history and a horizon of {cfg.horizon_s:g} s ({out.steps} steps)"
        )
    # A model without a differentiable forward says so now, not after the base's validation.
    policy.step_tensor(samples.x[:1, : policy.history], samples.speed[:1, 0], samples.dt[:1, 1])
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    model.eval()  # no dropout or batch norm in these models: one mode for rollouts and replays
    out.history.append({"epoch": 0, "validation": validate(policy, val, ego_front_m),
                        "seconds": time.perf_counter() - t0})  # fmt: skip
    best_state, since = copy.deepcopy(model.state_dict()), 0
    if on_epoch:
        on_epoch(out)
    for epoch in range(1, cfg.epochs + 1):
        start = time.perf_counter()
        order = rng.permutation(len(samples))
        sums = {"loss": 0.0, "gap": 0.0, "speed": 0.0, "safety": 0.0}
        for b in range(0, len(order), cfg.batch_size):
            batch = samples.take(order[b : b + cfg.batch_size])
            dv, ds = draw_offsets(batch, policy.history, ego_front_m, cfg, rng)
            traj = rollout(policy, batch, dv, ds)
            terms = loss_terms(traj, batch, policy.history, ego_front_m, cfg)
            if not torch.isfinite(terms["loss"]):
                raise Diverged(f"epoch {epoch}: the loss became {terms['loss'].item()}")
            opt.zero_grad()
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            for k, v in terms.items():
                sums[k] += v.item() * len(batch)
        record = {"epoch": epoch} | {f"train_{k}": v / len(samples) for k, v in sums.items()}
        record["validation"] = validate(policy, val, ego_front_m)
        record["seconds"] = time.perf_counter() - start
        out.history.append(record)
        if selection_key(record["validation"]) < selection_key(out.best):
            out.best_epoch, best_state, since = epoch, copy.deepcopy(model.state_dict()), 0
        else:
            since += 1
        if on_epoch:
            on_epoch(out)
        if since >= cfg.patience:
            break
    model.load_state_dict(best_state)
    out.seconds = time.perf_counter() - t0
    return out


# The base's meta.json fields a fine-tuned version does not inherit: the registry sets the
# first four, and the base's open-loop history and timings are not the new version's.
NOT_INHERITED = ("model", "version", "created_at", "code_version", "history", "timing")


def register(registry, base, record: dict[str, Any], segments: dict[str, list[str]]):
    """Register ``base``'s model (a serving ``Predictor``, holding the fine-tuned weights) as
    a new version of its name: the base's checkpoint with the new weights (the same arch,
    normalisers, recipe and form) and the base's meta, with ``finetune`` (``record``), the
    fine-tuning's timing, and the events' ``segments`` (``train``, ``val``) added to its
    training and validation segments; the new Entry."""
    from training.checkpoint import load_checkpoint, save_checkpoint

    _, norms, ckpt_meta = load_checkpoint(base.entry.checkpoint)
    meta = {k: v for k, v in base.entry.meta().items() if k not in NOT_INHERITED}
    for split in ("train", "val"):
        key = f"{split}_segments"
        meta[key] = sorted(set(meta.get(key) or []) | set(segments[split]))
    epochs = record["history"][1:]
    spent = sum(r["seconds"] for r in epochs)
    meta["timing"] = {"fit_seconds": record["seconds"], "epochs": len(epochs),
                      "epochs_seconds": spent,
                      "seconds_per_epoch": spent / len(epochs) if epochs else None,
                      "best_epoch": record["best_epoch"]}  # fmt: skip
    meta["finetune"] = record
    ckpt = {k: v for k, v in ckpt_meta.items() if k not in NOT_INHERITED}
    ckpt |= {k: meta[k] for k in ("train_segments", "val_segments", "finetune")}
    with registry.draft(base.name) as d:
        save_checkpoint(d.checkpoint, base.trained.model, normalizer=norms, meta=ckpt)
        return registry.commit(d, meta)
