"""Closed-loop calibration of the IDM: ``drivecast simulate --calibrate-idm --model idm``
(docs/simulation.md, "Calibrating the IDM in closed loop").

The registered IDM is fitted open loop (training/idm.py, training/trainers.py: one-step or
5-step accelerations); here its parameters are calibrated against the trajectory, as the
car-following literature calibrates it (Punzo & Montanino; Treiber & Kesting): the IDM drives
the follower behind the logged leader and the spacing error is minimised.

- **Events** (simulation/events.py's rule, ``--min-event-s``): the training events are those of
  the dataset's training-split segments (``--dataset``, else the model's own dataset), the
  validation events those of its validation split; segments of the registry's frozen benchmark
  are left out of both. The test split is not read (``drivecast simulate`` reports it).
- **A candidate** (``a_max``, ``v0``, ``time_headway``, ``s0``, ``b``; ``delta`` stays the
  model's) drives every event's follower through simulation/replay.py, the same Policy and
  server Predictor as a replay of the registered model (``with_params``: the recipe's causal
  smoothing of the simulated window, the IDM's own prediction, the first step applied), from
  the frame ``drivecast simulate`` starts at (the model's history).
- **Objective** (``Score.objective``): the spacing RMSE (m, simulation/metrics.py's
  ``spacing_rmse_m``, pooled over every step of the events) plus ``COLLISION_PENALTY_M`` times
  the share of events that collided or failed (a collision ends its event early, and would
  otherwise drop its worst steps from the RMSE).
- **Optimiser**: scipy's bounded Nelder-Mead on the unit box (``Box``: each parameter within
  training/idm.py's ``BOUNDS``, on a log scale but for ``s0``'s linear 0-20 m), from each of
  the starts (``start_points``): the model's own fit and ``STANDARD`` textbook values with
  ``v0`` a multiple of the 95th percentile of the training segments' logged speeds without a
  front car (a desired speed shows on a free road); at most
  ``MAX_EVALS`` training replays per start.
- **Early stopping and the choice, on validation**: the start point, and every point that
  becomes a start's best on training (and its end), is replayed on the validation events; a
  start stops after ``PATIENCE`` such checks without a validation improvement. The chosen
  parameters are the checked point, over all starts, with the lowest validation objective (the
  model's own fit is one of them, so the choice is never worse than it on validation).
- **Registered** as a new version of the model (``register``): the same kind, recipe and
  inputs, so every verb reads it; its meta's ``idm`` report holds the parameters, the
  calibration (objective, events, starts, every start's best point with its training and
  validation spacing RMSE) and its open-loop validation MAE against zero's, as the trainer
  records them; its test MAE is evaluated as a trained model's is.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import minimize

from drivecast.errors import UsageError
from simulation import metrics as m
from simulation.events import MAX_GAP_M
from simulation.replay import EventData, replay
from simulation.store_io import free_road_speeds, load_events
from training.idm import BOUNDS, IDM, PARAM_NAMES, IDMParams, at_bounds

if TYPE_CHECKING:  # the server's code loads torch
    from serving.predictor import Predictor

FREE = PARAM_NAMES[:-1]  # a_max, v0, time_headway, s0, b; delta stays the model's
OBJECTIVE = "spacing_rmse_m"  # simulation/metrics.py's figure
FIT_LABEL = "closed-loop/spacing_rmse"  # the report's ``fit`` (models show prints it)
# A collided or failed event adds this times its share of the events: a wall, not a trade.
COLLISION_PENALTY_M = 100.0
MAX_EVALS = 300  # training replays per start
PATIENCE = 15  # validation checks without an improvement that end a start
MIN_GAIN_M = 1e-3  # a validation improvement smaller than this is none
SIMPLEX_STEP = 0.1  # the initial simplex's edge on the unit box (x 1.6-1.8, or 2 m for s0)
TOLERANCE = 1e-3  # Nelder-Mead's xatol (unit box) and fatol (m)
V0_PERCENTILE = 95.0
# The standard starts: (label, a_max m/s^2, b m/s^2, T s, s0 m, v0 as a multiple of the 95th
# percentile of the training segments' free-road speeds, where a car drives as fast as it wants).
STANDARD = (
    ("textbook", 1.5, 2.0, 1.5, 2.0, 1.0),
    ("cautious", 1.0, 1.5, 2.0, 3.0, 1.0),
    ("brisk", 2.0, 3.0, 1.0, 1.5, 1.5),
)
ProgressFn = Callable[[str], None]
OBJECTIVE_TEXT = (f"{OBJECTIVE} over the training events' steps + {COLLISION_PENALTY_M:g} m x "
                  "the share of events that collided or failed")  # fmt: skip


@dataclass(frozen=True)
class Score:
    """One candidate's replay of a set of events: the spacing RMSE (m) pooled over all their
    steps, the events that collided or failed, and the objective it makes."""

    spacing_rmse_m: float
    collisions: int
    failures: int
    events: int

    @property
    def objective(self) -> float:
        bad = (self.collisions + self.failures) / self.events
        rmse = self.spacing_rmse_m if np.isfinite(self.spacing_rmse_m) else np.inf
        return float(rmse + COLLISION_PENALTY_M * bad)

    def to_json(self) -> dict[str, Any]:
        return {"spacing_rmse_m": self.spacing_rmse_m, "collisions": self.collisions,
                "failures": self.failures, "events": self.events,
                "objective": self.objective}  # fmt: skip


def with_params(base: Predictor, params: IDMParams) -> Predictor:
    """``base`` (a loaded IDM) with ``params`` instead of its own fit: the same recipe, inputs,
    smoothing and prediction; only the parameters differ."""
    idm = base.trained.model
    state = {"params": asdict(params), "shape": idm.shape, "report": {}}
    model = IDM.from_state_dict(idm.arch, state)
    return replace(base, trained=replace(base.trained, model=model))


def score(model: Predictor, events: list[EventData], ego_front_m: float, start: int) -> Score:
    """``model`` driving every event's follower (simulation/replay.py) from frame ``start``."""
    rollouts = replay(model, events, ego_front_m, start=start).rollouts
    ev = [m.event_metrics(r) for r in rollouts]
    return Score(m.pooled(OBJECTIVE, ev), sum(r.collided for r in rollouts),
                 sum(r.failed for r in rollouts), len(rollouts))  # fmt: skip


class Box:
    """The unit box ``u`` in [0, 1]^5 (``FREE`` order) and the IDM's parameters within
    ``BOUNDS``: log scale where the lower bound is above 0 (their ranges span decades), linear
    for ``s0`` (0-20 m)."""

    def __init__(self, delta: float) -> None:
        self.delta = delta
        lo, hi = (np.array([BOUNDS[n][i] for n in FREE], float) for i in (0, 1))
        self.log = lo > 0
        self.lo = np.where(self.log, np.log(np.where(self.log, lo, 1.0)), lo)
        self.hi = np.where(self.log, np.log(hi), hi)

    def params(self, u: np.ndarray) -> IDMParams:
        x = self.lo + (self.hi - self.lo) * np.clip(u, 0.0, 1.0)
        x = np.where(self.log, np.exp(x), x)
        return IDMParams(**dict(zip(FREE, map(float, x), strict=True)), delta=self.delta)

    def unit(self, p: IDMParams) -> np.ndarray:
        x = np.array([getattr(p, n) for n in FREE], float)
        x = np.where(self.log, np.log(np.maximum(x, 1e-12)), x)
        return np.clip((x - self.lo) / (self.hi - self.lo), 0.0, 1.0)


def simplex(u0: np.ndarray, step: float = SIMPLEX_STEP) -> np.ndarray:
    """Nelder-Mead's first simplex: ``u0`` and one point ``step`` from it along each axis,
    towards the box's inside (a start at a bound moves off it)."""
    out = np.repeat(u0[None], len(u0) + 1, axis=0)
    for i, u in enumerate(u0):
        out[i + 1, i] = u + step if u <= 0.5 else u - step
    return out


@dataclass(frozen=True)
class Point:
    """A point a start checked on validation: its parameters, training and validation scores,
    the training replays made by then and the Nelder-Mead iteration (0: the start point)."""

    params: IDMParams
    train: Score
    val: Score
    evals: int
    iteration: int

    def to_json(self) -> dict[str, Any]:
        return {"params": asdict(self.params), "train": self.train.to_json(),
                "val": self.val.to_json(), "replays": self.evals,
                "iteration": self.iteration}  # fmt: skip


@dataclass
class Search:
    """One start's Nelder-Mead run: its start, every validation check, why it stopped."""

    label: str
    start: IDMParams
    points: list[Point] = field(default_factory=list)
    evals: int = 0
    iterations: int = 0
    stopped: str = ""
    seconds: float = 0.0

    @property
    def best(self) -> Point:
        """The checked point with the lowest validation objective (the earliest of ties)."""
        return min(self.points, key=lambda p: p.val.objective)

    def to_json(self) -> dict[str, Any]:
        return {"label": self.label, "start": asdict(self.start), "replays": self.evals,
                "iterations": self.iterations, "stopped": self.stopped,
                "seconds": self.seconds, "best": self.best.to_json(),
                "checks": [p.to_json() for p in self.points]}  # fmt: skip


def start_points(
    fitted: IDMParams, label: str, speeds_mps: np.ndarray
) -> list[tuple[str, IDMParams]]:
    """The model's own fit (``label``), then ``STANDARD``'s starts with ``v0`` a multiple of
    the ``V0_PERCENTILE``th percentile of ``speeds_mps`` (the training segments' free-road
    speeds: ``store_io.free_road_speeds``); a start outside ``BOUNDS`` is moved inside by
    ``Box``."""
    v_high = float(np.percentile(speeds_mps, V0_PERCENTILE))
    out = [(label, fitted)]
    for name, a_max, b, t, s0, v0 in STANDARD:
        out.append((name, IDMParams(a_max, v0 * v_high, t, s0, b, fitted.delta)))
    return out


def search(
    base: Predictor,
    label: str,
    p0: IDMParams,
    train: list[EventData],
    val: list[EventData],
    ego_front_m: float,
    start: int,
    progress: ProgressFn = print,
    max_evals: int | None = None,
) -> Search:
    """One start's bounded Nelder-Mead on the training objective, checked on validation
    (module docstring); at most ``max_evals`` (default ``MAX_EVALS``) training replays."""
    began = time.monotonic()
    box = Box(p0.delta)
    cache: dict[bytes, Score] = {}
    out = Search(label, p0)
    stale = 0

    def train_score(u: np.ndarray) -> Score:
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        key = u.tobytes()
        if key not in cache:
            cache[key] = score(with_params(base, box.params(u)), train, ego_front_m, start)
        return cache[key]

    def check(u: np.ndarray, iteration: int) -> None:
        nonlocal stale
        p = box.params(u)
        tr = train_score(u)
        va = score(with_params(base, p), val, ego_front_m, start)
        best = min((q.val.objective for q in out.points), default=np.inf)
        stale = 0 if va.objective < best - MIN_GAIN_M else stale + 1
        out.points.append(Point(p, tr, va, len(cache), iteration))
        progress(f"  {label}, iteration {iteration} ({len(cache)} replays): spacing RMSE "
                 f"training {_score_text(tr)}, validation {_score_text(va)}; "
                 f"{params_text(p)}")  # fmt: skip

    u0 = box.unit(p0)
    check(u0, 0)
    iterations = 0

    def callback(intermediate_result) -> None:
        nonlocal iterations
        iterations += 1
        if box.params(intermediate_result.x) != out.points[-1].params:  # a new best point
            check(intermediate_result.x, iterations)
            if stale >= PATIENCE:
                raise StopIteration

    res = minimize(
        lambda u: train_score(u).objective, u0, method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * len(FREE), callback=callback,
        options={"maxfev": max_evals or MAX_EVALS, "xatol": TOLERANCE, "fatol": TOLERANCE,
                 "initial_simplex": simplex(u0)},
    )  # fmt: skip
    if box.params(res.x) != out.points[-1].params:
        check(res.x, iterations)
    out.evals, out.iterations = len(cache), iterations
    # validation: PATIENCE checks without a gain; converged: Nelder-Mead's tolerances met;
    # budget: the replays ran out first.
    out.stopped = "validation" if stale >= PATIENCE else "converged" if res.success else "budget"
    out.seconds = time.monotonic() - began
    return out


def calibrate(
    base: Predictor,
    train: list[EventData],
    val: list[EventData],
    ego_front_m: float,
    starts: list[tuple[str, IDMParams]],
    progress: ProgressFn = print,
    max_evals: int | None = None,
) -> tuple[list[Search], Search]:
    """Every start's ``search``, and the one whose best validation point is chosen (the
    lowest validation objective; the earlier start of ties). Replays start at ``base``'s
    history, as ``drivecast simulate``'s do."""
    searches = []
    max_evals = max_evals or MAX_EVALS
    for k, (label, p0) in enumerate(starts, 1):
        progress(f"start {k}/{len(starts)}: {label}: {params_text(p0)} (Nelder-Mead, at most "
                 f"{max_evals} training replays)")  # fmt: skip
        searches.append(search(base, label, p0, train, val, ego_front_m, base.history,
                               progress, max_evals))  # fmt: skip
    chosen = min(searches, key=lambda s: s.best.val.objective)
    return searches, chosen


def params_text(p: IDMParams) -> str:
    return (f"a_max {p.a_max:.3f} m/s^2, v0 {p.v0:.2f} m/s, T {p.time_headway:.3f} s, "
            f"s0 {p.s0:.2f} m, b {p.b:.3f} m/s^2")  # fmt: skip


def _score_text(s: Score) -> str:
    hit = s.collisions + s.failures
    note = f" ({hit} of {s.events} events collided or failed)" if hit else ""
    return f"{s.spacing_rmse_m:.3f} m{note}"


def events_json(events: list[EventData]) -> list[dict[str, Any]]:
    return [{"segment": e.event.segment, "first": e.event.first, "last": e.event.last,
             "leader_id": e.event.leader_id, "duration_s": e.event.duration_s}
            for e in events]  # fmt: skip


def table_lines(searches: list[Search], chosen: Search) -> list[str]:
    """One markdown row per start: the spacing RMSE at the start point, its best validation
    point's scores (the iteration it was reached at) and parameters."""
    out = ["| start | replays | stopped | at start: train / val spacing RMSE m | best at "
           "iteration | train spacing RMSE m | val spacing RMSE m | collisions train / val | "
           "a_max m/s² | v0 m/s | T s | s0 m | b m/s² | chosen |",
           "|" + "---|" * 14]  # fmt: skip
    for s in searches:
        b, first = s.best, s.points[0]
        p = b.params
        out.append(
            f"| {s.label} | {s.evals} | {s.stopped} | {first.train.spacing_rmse_m:.3f} / "
            f"{first.val.spacing_rmse_m:.3f} | {b.iteration} | {b.train.spacing_rmse_m:.3f} | "
            f"{b.val.spacing_rmse_m:.3f} | {b.train.collisions} / {b.val.collisions} | "
            f"{p.a_max:.3f} | {p.v0:.2f} | {p.time_headway:.3f} | {p.s0:.2f} | {p.b:.3f} | "
            f"{'yes' if s is chosen else ''} |"
        )
    return out


# ------------------------------------------------------------------------------ the command


def calibrate_command(args: argparse.Namespace, registry, models: list[Predictor], ds) -> int:
    """``simulate --calibrate-idm``: the events of ``ds``'s training and validation splits,
    the calibration, the new version registered; prints progress, the starts' table and the
    version. UsageError for anything but one IDM, or no events in a split."""
    began = time.monotonic()
    if len(models) != 1 or models[0].kind != "idm":
        named = ", ".join(f"{p.name}:{p.version} ({p.kind})" for p in models)
        raise UsageError(f"--calibrate-idm calibrates one IDM: give one --model of kind idm "
                         f"(e.g. --model idm), not {named}")  # fmt: skip
    base = models[0]
    record = registry.benchmark_record()
    held = set(record["segments"]) if record else set()
    sets: dict[str, tuple[list[str], list[EventData]]] = {}
    for split, word in (("train", "training"), ("val", "validation")):
        segments = [s for s in ds.split_segments(split) if s not in held]
        events = load_events(args.store, segments, list(base.inputs), args.min_event_s,
                             base.history + 1)  # fmt: skip
        if not events:
            raise UsageError(
                f"no events in the {len(segments)} {word} segments of dataset {ds.dataset_id}: "
                f"no stretch of at least {args.min_event_s:g} s and {base.history + 1} frames "
                f"behind the same front car under {MAX_GAP_M:g} m (try a smaller --min-event-s)"
            )
        sets[split] = (segments, events)
        seconds = sum(e.event.duration_s for e in events)
        print(f"{word}: {len(events)} events, {seconds:.1f} s, in "
              f"{len({e.event.segment for e in events})} of {len(segments)} {word} segments "
              f"of dataset {ds.dataset_id}", flush=True)  # fmt: skip
    train, val = sets["train"][1], sets["val"][1]
    fitted = base.trained.model.params
    speeds = free_road_speeds(args.store, sets["train"][0])
    starts = start_points(fitted, f"{base.name}:{base.version} fit", speeds)

    def progress(line: str) -> None:
        print(line, flush=True)

    searches, chosen = calibrate(base, train, val, args.ego_front_m, starts, progress)
    best = chosen.best
    lines = table_lines(searches, chosen)
    print("\n".join(lines))
    print(f"chosen on validation: {chosen.label}'s iteration {best.iteration}: "
          f"{params_text(best.params)}")  # fmt: skip
    calibration = {
        "objective": OBJECTIVE_TEXT,
        "optimiser": (
            f"scipy Nelder-Mead, bounded, on the unit box (log scale; s0 linear), "
            f"at most {MAX_EVALS} training replays a start; each new best point "
            f"checked on validation, patience {PATIENCE} checks"
        ),  # fmt: skip
        "bounds": {n: list(BOUNDS[n]) for n in FREE},
        "ego_front_m": args.ego_front_m,
        "min_event_s": args.min_event_s,
        "start_frame": base.history,
        "dataset_id": ds.dataset_id,
        "left_out_benchmark_segments": sorted(held),
        "events": {
            split: {
                "segments": segs,
                "events": events_json(ev),
                "seconds": sum(e.event.duration_s for e in ev),
            }
            for split, (segs, ev) in sets.items()
        },  # fmt: skip
        "v0_start": {
            "percentile": V0_PERCENTILE,
            "of": "free-road speeds of the training segments (front_found false)",
            "frames": int(speeds.size),
            "speed_mps": float(np.percentile(speeds, V0_PERCENTILE)),
        },  # fmt: skip
        "starts": [{"label": label, "params": asdict(p)} for label, p in starts],
        "searches": [s.to_json() for s in searches],
        "chosen": {
            "start": chosen.label,
            "iteration": best.iteration,
            "train": best.train.to_json(),
            "val": best.val.to_json(),
        },  # fmt: skip
        "table": lines,
        "command": getattr(args, "command_line", None),
    }
    calibration["wall_s"] = time.monotonic() - began
    entry = register(registry, base, best.params, calibration, ds, args.store, not args.no_store)
    print(f"registered {entry.ref}: spacing RMSE training {best.train.spacing_rmse_m:.3f} m, "
          f"validation {best.val.spacing_rmse_m:.3f} m ({time.monotonic() - began:.0f} s); "
          f"drivecast models show {entry.ref}")  # fmt: skip
    return 0


def register(registry, base: Predictor, params: IDMParams, calibration: dict[str, Any], ds,
             store: str, write_store: bool = True):  # fmt: skip
    """Register ``params`` as a new version of ``base``'s model (module docstring); its
    Entry. The open-loop validation MAE (the IDM's and zero's) is the trainer's own
    (``IDMTrainer.against_zero``), the test evaluation a trained model's
    (``training.session.test_evaluation``); ``write_store``: write the test predictions into
    the store's ``predictions`` table too. UsageError when a test segment of ``ds`` is one the
    model was fitted on."""
    from feature_store.datasets import dataset_record
    from training.checkpoint import save_checkpoint
    from training.evaluate import write_predictions
    from training.predictor import Predictor as Core
    from training.session import predictor_tensors, test_evaluation
    from training.trainers import Fitted, IDMTrainer

    core = base.trained
    base_meta = base.entry.meta()
    if ds.recipe.recipe_id != base_meta["recipe_id"]:
        raise UsageError(f"{base.entry.ref} is recipe {base_meta['recipe']}; dataset "
                         f"{ds.dataset_id} is recipe {ds.recipe.name}: calibrate on a dataset of "
                         "its recipe")  # fmt: skip
    model = with_params(base, params).trained.model
    t = predictor_tensors(core, ds, store)
    norms = {"x": core.x_norm} if core.x_norm is not None else {}
    trainer = IDMTrainer()
    open_loop = trainer.against_zero(Fitted(model, norms), t)
    before = trainer.against_zero(Fitted(core.model, norms), t)
    old = core.model.report
    model.report = {
        "fit": FIT_LABEL,
        "params": asdict(params),
        "at_bound": at_bounds(params, FREE),
        "calibrated_from": {
            "model": base.entry.ref,
            "fit": old.get("fit"),
            "params": old.get("params"),
            "val_mae": before["val_mae"]["idm"],
            "val_mae_x": before["val_mae_x"]["idm"],
        },  # fmt: skip
        "calibration": calibration,
    } | open_loop
    seen = {k: sorted(set(base_meta[k]) | set(ds.split_segments(split)))
            for k, split in (("train_segments", "train"), ("val_segments", "val"))}  # fmt: skip
    new = {
        **dataset_record(ds, store),
        "idm": model.report,
        "calibrated_from": base.entry.ref,
        **seen,
        "test_segments": ds.split_segments("test"),
        "timing": {"fit_seconds": calibration["wall_s"]},
    }
    drop = ("model", "version", "created_at", "code_version", "timing")
    meta = {k: v for k, v in base_meta.items() if k not in drop} | new
    ckpt_meta = dict(core.meta) | new
    try:
        ev = test_evaluation(Core(model, ckpt_meta, x_norm=core.x_norm, name=base.name), t)
    except ValueError as exc:
        raise UsageError(f"dataset {ds.dataset_id}: {exc}") from None
    with registry.draft(base.name) as d:
        save_checkpoint(d.checkpoint, model, normalizer=norms or None, meta=ckpt_meta)
        ev.save(d.path)
        entry = registry.commit(d, meta)
    ev.version = entry.version
    if write_store:
        write_predictions(store, ev)
    return entry
