"""``drivecast simulate``: closed-loop replays of the dataset's test events (docs/simulation.md).

Each ``--model`` drives the follower of every event (simulation/replay.py); the command prints
how many events and seconds it found, then one row per model with 95 % event-bootstrap
intervals and the paired differences between the models (an order stated only where the
interval excludes zero). The rollouts go into the store's ``rollouts`` table (one file per
model version and dataset); the per-event figures, the summary and the plots
(simulation/figures.py) into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
from typing import Any

from drivecast.errors import UsageError
from feature_store.fsio import local_output_arg
from simulation.events import DEFAULT_MIN_EVENT_S, MAX_GAP_M
from training.cli import models_flag

DEFAULT_STORE = os.path.join("data", "store")
DEFAULT_MODELS = os.path.join("data", "models")
DEFAULT_OUT = os.path.join("data", "simulations")
# The synthetic world's ego: its pose (vehicle-frame origin) is the box centre, 5.2 m long.
DEFAULT_EGO_FRONT_M = 2.6


def configure(parser: argparse.ArgumentParser) -> None:
    from feature_store.dataset_cli import datasets_flag

    add = parser.add_argument
    add("--model", action="append", required=True, metavar="NAME[:VERSION]|champion",
        help="a registered model to drive the follower (repeatable; no default)")  # fmt: skip
    add("--store", default=DEFAULT_STORE, help="feature store (default: %(default)s)")
    models_flag(parser, DEFAULT_MODELS)
    datasets_flag(parser)
    add("--dataset", default=None, metavar="ID",
        help="the dataset whose test segments give the events (default: the retraining's "
             "frozen benchmark when one exists, else the first model's own dataset)")  # fmt: skip
    add("--min-event-s", type=float, default=DEFAULT_MIN_EVENT_S, metavar="SECONDS",
        help="shortest event: the same front car, gap under "
             f"{MAX_GAP_M:g} m (default: %(default)s)")  # fmt: skip
    add("--ego-front-m", type=float, default=DEFAULT_EGO_FRONT_M, metavar="M",
        help="the follower's front bumper ahead of its vehicle-frame origin, which "
             "front_gap_m is measured from (default: %(default)s, the synthetic world's ego; "
             "give the real car's for Waymo logs)")  # fmt: skip
    add("--out", default=DEFAULT_OUT, type=local_output_arg,
        help="folder of the summary and per-event figures (default: %(default)s)")  # fmt: skip
    add("--no-store", action="store_true",
        help="do not write the rollouts table (default: write it)")  # fmt: skip


def _models(args: argparse.Namespace):
    """The registry's entries of ``--model``, loaded as the server loads them; UsageError for
    one that is unknown, malformed, not servable (a paper-recipe model) or reads cameras."""
    from serving.predictor import load_predictor
    from simulation.policy import Policy
    from training.registry import BadReference, NotRegistered, Registry, registry_problem
    from training.servable import NotServable

    problem = registry_problem(args.models_dir)
    if problem:
        raise UsageError(problem)
    registry = Registry(args.models_dir)
    out = []
    for text in args.model:
        try:
            entry = registry.resolve(text)
            p = load_predictor(entry, args.store, registry)
        except (BadReference, NotRegistered, NotServable) as exc:
            raise UsageError(exc) from None
        if set(p.model_inputs) - {"x"}:
            raise UsageError(
                f"{entry.ref} reads camera inputs {list(p.cameras)}: a replay moves the "
                "follower away from where the logged camera saw the scene, so the logged "
                "image would show another gap than the simulated one; simulate a model "
                "without cameras"
            )
        try:
            Policy(p)  # the rule of what can drive a car is the policy's
        except ValueError as exc:
            raise UsageError(exc) from None
        if any(f"{q.name}:{q.version}" == entry.ref for q in out):
            raise UsageError(f"{entry.ref} is named twice; name each model once")
        out.append(p)
    return registry, out


def _segments(args: argparse.Namespace, registry, first) -> tuple[str, list[str], str]:
    """``(dataset id, test segments, where they came from)``."""
    from feature_store.datasets import find_dataset, load_dataset

    record = None if args.dataset else registry.benchmark_record()
    if record is not None:
        return record["dataset_id"], list(record["segments"]), "the frozen benchmark"
    try:
        if args.dataset:
            ds = load_dataset(args.dataset, args.store, args.datasets_dir)
        else:
            ds = find_dataset(first.entry.meta(), args.store, args.datasets_dir)
    except FileNotFoundError as exc:
        raise UsageError(f"dataset not found: {exc}") from None
    keys = ds.frame_keys()
    split = keys.column("dataset_split").to_pylist()
    seg = keys.column("segment").to_pylist()
    tests = sorted({s for s, d in zip(seg, split, strict=True) if d == "test"})
    return ds.dataset_id, tests, f"dataset {ds.dataset_id}'s test split"


def run(args: argparse.Namespace) -> int:
    from feature_store import fsio
    from simulation import metrics as m
    from simulation.figures import write_figures
    from simulation.replay import replay
    from simulation.store_io import load_events, rollout_rows, write_rollouts

    if not args.min_event_s > 0:
        raise UsageError(f"--min-event-s must be above 0, not {args.min_event_s:g}")
    problem = fsio.store_problem(args.store, local_only=True)
    if problem:
        raise UsageError(problem)
    registry, models = _models(args)
    dataset_id, segments, origin = _segments(args, registry, models[0])
    inputs = sorted({c for p in models for c in p.inputs})
    history = max(p.history for p in models)
    events = load_events(args.store, segments, inputs, args.min_event_s, history + 1)
    if not events:
        raise UsageError(
            f"no events in {len(segments)} test segments of {origin}: no stretch of at least "
            f"{args.min_event_s:g} s and {history + 1} frames behind the same front car under "
            f"{MAX_GAP_M:g} m (try a smaller --min-event-s)"
        )
    seconds = sum(e.event.duration_s for e in events)
    print(f"{len(events)} events, {seconds:.1f} s, in {len({e.event.segment for e in events})} "
          f"of {len(segments)} test segments of {origin}")  # fmt: skip
    w = m.draws(len(events))
    per_model: dict[str, list[m.EventMetrics]] = {}
    rollouts = {}
    summaries: list[m.Summary] = []
    os.makedirs(args.out, exist_ok=True)
    rows_out: list[dict[str, Any]] = []
    for p in models:
        label = f"{p.name}:{p.version}"
        # Every model drives from the same frame, the one the longest history allows.
        result = replay(p, events, args.ego_front_m, start=history)
        ev = [m.event_metrics(r) for r in result.rollouts]
        per_model[label] = ev
        rollouts[label] = result.rollouts
        summaries.append(m.summarise(label, ev, w))
        for i, (r, e) in enumerate(zip(result.rollouts, ev, strict=True)):
            rows_out.append({"model": label, "event": i, "segment": r.event.segment,
                             "leader_id": r.event.leader_id, "steps": int(e.value("steps")),
                             "collided": r.collided, "failed": r.failed,
                             "min_ttc_s": e.min_ttc_s, "log_min_ttc_s": e.log_min_ttc_s}
                            | {k: e.value(k) for k in m.SUMS[1:3]})  # fmt: skip
        if not args.no_store:
            meta = {
                "model": p.name,
                "version": p.version,
                "dataset_id": dataset_id,
                "ego_front_m": args.ego_front_m,
                "min_event_s": args.min_event_s,
            }
            write_rollouts(args.store, rollout_rows(result.rollouts, p.name, p.version,
                                                    dataset_id), p.name, p.version,
                           dataset_id, meta)  # fmt: skip
    lines = table_lines(summaries)
    pairs = [
        m.ordering(a, b, name, m.paired_difference(name, per_model[a], per_model[b], w))
        for i, a in enumerate(per_model) for b in list(per_model)[i + 1 :]
        for name in m.COMPARED
    ]  # fmt: skip
    print("\n".join(lines))
    if pairs:
        print("paired differences (95 % event-bootstrap):")
        print("\n".join(f"  {line}" for line in pairs))
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write("\n".join(lines + [""] + [f"- {x}" for x in pairs]) + "\n")
    with open(os.path.join(args.out, "events.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows_out[0]))
        writer.writeheader()
        writer.writerows(rows_out)
    summary = {
        "dataset_id": dataset_id,
        "events": len(events),
        "seconds": seconds,
        "segments": segments,
        "origin": origin,
        "ego_front_m": args.ego_front_m,
        "min_event_s": args.min_event_s,
        "models": {s.label: _summary_json(s) for s in summaries},
        "pairs": pairs,
    }
    write_figures(rollouts, args.out)
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(_finite(summary), f, indent=1, allow_nan=False)
    return 0


def _finite(x: Any) -> Any:
    """``x`` with every non-finite float (a minimum TTC of an event never closing in, an
    interval that one event cannot give) as None: strict JSON has no inf or NaN."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _summary_json(s) -> dict[str, Any]:
    figs = {k: {"value": v.value, "low": v.low, "high": v.high} for k, v in s.figures.items()}
    return {
        "events": s.events,
        "collisions": s.collisions,
        "failures": s.failures,
        "min_ttc_s": s.min_ttc_s,
        "log_min_ttc_s": s.log_min_ttc_s,
        "figures": figs,
    }


def table_lines(summaries) -> list[str]:
    """The replay table, one markdown row per model (values with their 95 % intervals)."""
    head = ("| model | events | spacing RMSE m | spacing MSE m² | speed RMSE m/s | collisions "
            "(per 1,000) | failures | TTC<1.5 s share | min TTC s | RMS jerk m/s³ | "
            "log TTC<1.5 s share | log min TTC s | log RMS jerk m/s³ |")  # fmt: skip
    out = [head, "|" + "---|" * 13]
    for s in summaries:
        f = s.figures
        out.append(
            f"| {s.label} | {s.events} | {f['spacing_rmse_m'].text(2)} | "
            f"{f['spacing_mse_m2'].text(2)} | {f['speed_rmse_mps'].text(3)} | {s.collisions} "
            f"({f['collisions_per_1000'].value:.1f}) | {s.failures} | "
            f"{f['ttc_under_share'].text(3)} | {s.min_ttc_s:.2f} | "
            f"{f['rms_jerk_mps3'].text(2)} | {f['log_ttc_under_share'].value:.3f} | "
            f"{s.log_min_ttc_s:.2f} | {f['log_rms_jerk_mps3'].value:.2f} |"
        )
    return out
