"""``drivecast simulate``: closed-loop replays of the dataset's test events (docs/simulation.md).

Each ``--model`` drives the follower of every event (simulation/replay.py); the command prints
how many events and seconds it found, then one row per model with 95 % event-bootstrap
intervals and the paired differences between the models (an order stated only where the
interval excludes zero). The rollouts go into the store's ``rollouts`` table (one file per
model version and dataset); the per-event figures, the summary and the plots
(simulation/figures.py) into ``--simulations``'s folder of the dataset
(training/closed_loop.py), where ``drivecast report`` finds them.

``--platoon N`` runs platoons instead (simulation/platoon.py): a scripted leader and N followers
each driven by the model from its own simulated state, per ``--perturbation``; the command
prints per model and perturbation each vehicle's peak speed deviation, the amplification ratios,
collisions and the string-stability verdict, and writes ``platoon.md``, ``platoon.json`` and a
time-space diagram per run into ``--simulations``'s ``platoons/`` folder. Platoons are not
logged events: nothing goes into the store.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from typing import Any

from drivecast.errors import UsageError, positive_int
from simulation.events import DEFAULT_MIN_EVENT_S, MAX_GAP_M
from simulation.platoon import DEFAULT_FOLLOWERS, PERTURBATIONS
from training.cli import models_flag, simulations_flag

DEFAULT_STORE = os.path.join("data", "store")
DEFAULT_MODELS = os.path.join("data", "models")
# The synthetic world's ego: its pose (vehicle-frame origin) is the box centre, 5.2 m long.
DEFAULT_EGO_FRONT_M = 2.6
PLATOONS = "platoons"  # the platoons' folder under --simulations (no dataset: not logged events)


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
    ego_front_flag(parser)
    simulations_flag(parser, "--out")  # the results go into its folder of the dataset
    add("--no-store", action="store_true",
        help="do not write the rollouts table (default: write it)")  # fmt: skip
    platoon_flags(parser, "instead of the replays: a scripted leader and N followers (N: "
                          f"{DEFAULT_FOLLOWERS} when not given) each driven by the model on a "
                          "straight road; string stability (nothing is read from or written to "
                          "the store)", "with --platoon, the leader's")  # fmt: skip


def ego_front_flag(parser: argparse.ArgumentParser) -> None:
    """``--ego-front-m``, on every verb where a model drives a car."""
    parser.add_argument("--ego-front-m", type=float, default=DEFAULT_EGO_FRONT_M, metavar="M",
                        help="the follower's front bumper ahead of its vehicle-frame origin, "
                             "which front_gap_m is measured from (default: %(default)s, the "
                             "synthetic world's ego; give the real car's for Waymo "
                             "logs)")  # fmt: skip


def platoon_flags(parser: argparse.ArgumentParser, platoon_help: str, leader: str) -> None:
    """``--platoon [N]`` (``platoon_help``) and ``--perturbation`` (``leader``: whose), on every
    verb that drives a platoon (simulation/platoon.py)."""
    add = parser.add_argument
    add("--platoon", nargs="?", const=DEFAULT_FOLLOWERS, type=positive_int, metavar="N",
        help=platoon_help)  # fmt: skip
    add("--perturbation", action="append", choices=PERTURBATIONS,
        help=f"{leader}: a dip to 10 m/s and back, a brake to a stop, a sine of 15 +- 2 m/s "
             "(repeatable; default: all three)")  # fmt: skip


def load_models(models_dir: str, store: str, refs: list[str]):
    """``(registry, predictors)``: the registry's entries of ``refs`` (``--model``), loaded as
    the server loads them; UsageError for one that is unknown, malformed, not servable (a
    paper-recipe model), that cannot drive a car or reads cameras, or is named twice."""
    from serving.predictor import load_predictor
    from simulation.policy import Policy
    from training.registry import BadReference, NotRegistered, Registry, registry_problem
    from training.servable import NotServable

    problem = registry_problem(models_dir)
    if problem:
        raise UsageError(problem)
    registry = Registry(models_dir)
    out = []
    for text in refs:
        try:
            entry = registry.resolve(text)
            p = load_predictor(entry, store, registry)
        except (BadReference, NotRegistered, NotServable) as exc:
            raise UsageError(exc) from None
        if set(p.model_inputs) - {"x"}:
            raise UsageError(
                f"{entry.ref} reads camera inputs {list(p.cameras)}: a replay moves the "
                "follower away from where the logged camera saw the scene, so the logged "
                "image would show another gap than the simulated one (and a platoon or a SUMO "
                "scenario has no image at all); simulate a model without cameras"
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
    from simulation.figures import TITLES, write_figures
    from simulation.replay import replay
    from simulation.store_io import load_events, rollout_rows, write_rollouts
    from training.closed_loop import results_dir

    if args.perturbation and args.platoon is None:
        raise UsageError("--perturbation is the platoon's leader: give --platoon N too")
    if args.platoon is not None:
        return _platoons(args, load_models(args.models_dir, args.store, args.model)[1])
    started = time.monotonic()
    if not args.min_event_s > 0:
        raise UsageError(f"--min-event-s must be above 0, not {args.min_event_s:g}")
    problem = fsio.store_problem(args.store, local_only=True)
    if problem:
        raise UsageError(problem)
    registry, models = load_models(args.models_dir, args.store, args.model)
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
    out = results_dir(args.simulations_dir, dataset_id)
    os.makedirs(out, exist_ok=True)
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
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("\n".join(lines + [""] + [f"- {x}" for x in pairs]) + "\n")
    with open(os.path.join(out, "events.csv"), "w", newline="") as f:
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
        "table": lines,
    }
    paths = write_figures(rollouts, out)
    # What drivecast report shows (training/closed_loop.py): the figures, what ran and when.
    summary |= {"figures": {n: TITLES[n] for n in map(os.path.basename, paths)},
                "command": getattr(args, "command_line", None), "created_at": fsio.utc_now(),
                "wall_s": time.monotonic() - started}  # fmt: skip
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(finite(summary), f, indent=1, allow_nan=False)
    print(f"results: {out}")
    return 0


def finite(x: Any) -> Any:
    """``x`` with every non-finite float (a minimum TTC of an event never closing in, an
    interval that one event cannot give) as None: strict JSON has no inf or NaN."""
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite(v) for v in x]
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


def _platoons(args: argparse.Namespace, models) -> int:
    out = os.path.join(args.simulations_dir, PLATOONS)
    """``--platoon``: per model a warm-up, then one platoon per perturbation, every follower of
    every perturbation in one batch per step (simulation/platoon.py); prints and writes the
    tables, the JSON and the time-space diagrams."""
    from simulation import platoon as pl
    from simulation.figures import write_time_space
    from simulation.policy import STRAIGHT_ROAD, Policy

    perturbations = list(dict.fromkeys(args.perturbation or PERTURBATIONS))
    time_s = pl.run_time_s()
    os.makedirs(out, exist_ok=True)
    summary_rows: list[dict[str, Any]] = []
    detail: list[str] = []
    out_models: dict[str, Any] = {}
    for p in models:
        policy = Policy(p)
        warm = pl.warm_up(policy, args.ego_front_m)
        runs = [] if warm.problem else pl.drive(policy, perturbations, args.platoon, warm.start,
                                                 args.ego_front_m, time_s)  # fmt: skip
        head = f"{policy.label}: warm-up {warm_text(warm)}"
        print(head)
        detail += ["", f"### {policy.label}", "", head]
        per: dict[str, Any] = {}
        for k, name in enumerate(perturbations):
            run = runs[k] if runs else None
            stable, why = pl.verdict(warm, run)
            row = _platoon_row(policy.label, name, warm, run, stable, why)
            summary_rows.append(row)
            per[name] = row
            if run is None:
                print(f"  {name}: {why}")
                continue
            lines = platoon_lines(run)
            print(f"{policy.label}, {name}: string stable: {why}")
            print("\n".join(lines))
            detail += ["", f"{name}: string stable: {why}", "", *lines]
            figure = write_time_space(run, policy.label, out, note=f"string stable: {why}")
            row["figure"] = os.path.basename(figure)
            row["vehicles"] = _vehicles_json(run)
        out_models[policy.label] = {"warmup": warm_json(warm), "perturbations": per}
    lines = summary_lines(summary_rows)
    print("\n".join(lines))
    settings = {
        "followers": args.platoon,
        "perturbations": perturbations,
        "dt_s": pl.DT_S,
        "cruise_mps": pl.CRUISE_MPS,
        "car_length_m": pl.CAR_LENGTH_M,
        "ego_front_m": args.ego_front_m,
        "warmup_s": pl.WARMUP_S,
        "start_gap_m": pl.START_GAP_M,
        "lead_in_s": pl.LEAD_IN_S,
        "run_s": pl.RUN_S,
        "straight_road_inputs": dict(STRAIGHT_ROAD),
        "models": [f"{p.name}:{p.version}" for p in models],
        "registry": args.models_dir,
    }
    with open(os.path.join(out, "platoon.md"), "w") as f:
        f.write("\n".join([f"{args.platoon} followers, {', '.join(perturbations)}; cruise "
                           f"{pl.CRUISE_MPS:g} m/s, dt {pl.DT_S:g} s, cars "
                           f"{pl.CAR_LENGTH_M:g} m; registry {args.models_dir}", "",
                           *lines, *detail]) + "\n")  # fmt: skip
    with open(os.path.join(out, "platoon.json"), "w") as f:
        json.dump(finite({"settings": settings, "models": out_models}), f, indent=1,
                  allow_nan=False)  # fmt: skip
    return 0


def warm_text(w) -> str:
    from simulation import platoon as pl

    if w.problem:
        return w.problem
    state = "settled" if w.settled else "did not settle"
    return (f"{state} at a gap of {w.gap_m:.2f} m and {w.speed_mps:.2f} m/s (last "
            f"{pl.SETTLE_S:g} s: gap range {w.gap_range_m:.2f} m, speed within "
            f"{w.speed_off_mps:.2f} m/s of the cruise)")  # fmt: skip


def warm_json(w) -> dict[str, Any]:
    return {"gap_m": w.gap_m, "speed_mps": w.speed_mps, "gap_range_m": w.gap_range_m,
            "speed_off_mps": w.speed_off_mps, "settled": w.settled, "collided_s": w.collided_s,
            "failed_s": w.failed_s, "problem": w.problem or None}  # fmt: skip


def _platoon_row(label, name, warm, run, stable, why) -> dict[str, Any]:
    """One (model, perturbation)'s summary: the verdict, collisions, failure, peaks."""
    from simulation.platoon import stability

    row: dict[str, Any] = {"model": label, "perturbation": name, "string_stable": stable,
                           "verdict": why, "warmup_gap_m": warm.gap_m,
                           "settled": warm.settled}  # fmt: skip
    if run is None:
        return row | {"collisions": None, "failed": warm.failed_s is not None}
    s = stability(run)
    return row | {
        "collisions": s.collisions,
        "failed": run.failed,
        "failed_at_s": float(run.time_s[run.failed_at]) if run.failed else None,
        "leader_peak_mps": float(s.peak_mps[0]),
        "last_peak_mps": float(s.peak_mps[-1]),
        "largest_ratio": s.largest_ratio,
    }


def _vehicles_json(run) -> list[dict[str, Any]]:
    from simulation.platoon import stability

    s = stability(run)
    out = [{"vehicle": 0, "peak_deviation_mps": float(s.peak_mps[0])}]
    for i in range(run.followers):
        e = int(run.end[i + 1])
        out.append(
            {
                "vehicle": i + 1,
                "peak_deviation_mps": float(s.peak_mps[i + 1]),
                "ratio": float(s.ratios[i]),
                "min_gap_m": float(s.min_gap_m[i]),
                "collided": bool(run.collided[i]),
                "collided_at_s": float(run.time_s[e]) if run.collided[i] else None,
            }
        )
    return out


def platoon_lines(run) -> list[str]:
    """One platoon's table: a markdown row per vehicle (the leader first)."""
    from simulation.platoon import CRUISE_MPS, stability

    s = stability(run)
    out = [f"| vehicle | peak abs(v - {CRUISE_MPS:g}) m/s | ratio to predecessor | "
           "min gap m | collision |", "|---|---|---|---|---|",
           f"| leader | {s.peak_mps[0]:.3f} | | | |"]  # fmt: skip
    for i in range(run.followers):
        hit = f"at {run.time_s[run.end[i + 1]]:.1f} s" if run.collided[i] else ""
        out.append(f"| {i + 1} | {s.peak_mps[i + 1]:.3f} | {_ratio(s.ratios[i])} | "
                   f"{s.min_gap_m[i]:.2f} | {hit} |")  # fmt: skip
    return out


def _ratio(r: float) -> str:
    return "-" if math.isnan(r) else f"{r:.3f}"


def summary_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The platoons' table: a markdown row per model and perturbation."""
    out = ["| model | perturbation | warm-up gap m | settled | leader peak m/s | last follower "
           "peak m/s | largest ratio | string stable | collisions | failed |",
           "|" + "---|" * 10]  # fmt: skip
    for r in rows:
        if r["collisions"] is None:  # no platoon: the warm-up collided or failed
            out.append(f"| {r['model']} | {r['perturbation']} | | | | | | {r['verdict']} | | "
                       f"{'yes' if r['failed'] else ''} |")  # fmt: skip
            continue
        stable = {True: "yes", False: "no", None: "not judged"}[r["string_stable"]]
        out.append(
            f"| {r['model']} | {r['perturbation']} | {r['warmup_gap_m']:.2f} | "
            f"{'yes' if r['settled'] else 'no'} | {r['leader_peak_mps']:.2f} | "
            f"{r['last_peak_mps']:.2f} | {_ratio(r['largest_ratio'])} | {stable} | "
            f"{r['collisions']} | {'yes' if r['failed'] else ''} |"
        )
    return out
