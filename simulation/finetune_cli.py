"""``drivecast finetune``: closed-loop fine-tuning of a registered torch model
(simulation/finetune.py, docs/simulation.md).

``--model NAME[:VERSION]`` names the base: a torch model without cameras of a causal recipe
(``lstm_12``, ``nn``, ...; the rule of what can drive a car is simulate's,
``simulation.cli.load_models``). Its events are those of the **training** and
**validation** segments of its own dataset (or of ``--dataset``), found by the replay's event
rule (``--min-event-s``); none may be a test segment of the model's dataset or of the
retraining's frozen benchmark. The command prints the events, one progress line per epoch
(the training loss, the validation replay's spacing RMSE, collisions and low-TTC steps, the
best epoch, the time), then registers the chosen epoch's weights as a new version of the same
model name (the same architecture, inputs, normalisers and form, so every verb serves,
evaluates and simulates it as any other version), with ``meta.json``'s ``finetune`` record:
the base version, the settings, the events, the history and the choice. Last it evaluates the
new version open loop on its dataset's test split, as ``drivecast train`` does (``--no-store``:
the store's ``predictions`` table is not written), and prints its test MAE beside the base's.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import time
from typing import Any

from drivecast.errors import (
    RunFailed,
    UsageError,
    non_negative_number,
    positive_int,
    positive_number,
)
from simulation.cli import DEFAULT_MODELS, DEFAULT_STORE, ego_front_flag
from simulation.events import DEFAULT_MIN_EVENT_S, MAX_GAP_M
from simulation.finetune import FinetuneConfig
from training.cli import bind_verb, dispatch, models_flag

log = logging.getLogger("drivecast.finetune")
_D = FinetuneConfig()


def configure(parser: argparse.ArgumentParser) -> None:
    from feature_store.dataset_cli import datasets_flag

    bind_verb(parser, ("finetune",), "simulation.finetune_cli")
    add = parser.add_argument
    add("--model", required=True, metavar="NAME[:VERSION]",
        help="the registered torch model to fine-tune (a name: its newest version)")  # fmt: skip
    add("--store", default=DEFAULT_STORE, help="feature store (default: %(default)s)")
    models_flag(parser, DEFAULT_MODELS)
    datasets_flag(parser)
    add("--dataset", default=None, metavar="ID",
        help="the dataset whose training and validation segments give the events (default: "
             "the model's own)")  # fmt: skip
    add("--min-event-s", type=positive_number, default=DEFAULT_MIN_EVENT_S, metavar="SECONDS",
        help="shortest event: the same front car, gap under "
             f"{MAX_GAP_M:g} m (default: %(default)s)")  # fmt: skip
    ego_front_flag(parser)  # simulate's own definition
    add("--epochs", type=positive_int, default=_D.epochs,
        help="most epochs (default: %(default)s)")  # fmt: skip
    add("--patience", type=positive_int, default=_D.patience,
        help="stop after this many epochs without a better validation (default: "
             "%(default)s)")  # fmt: skip
    add("--horizon-s", type=positive_number, default=_D.horizon_s, metavar="SECONDS",
        help="each rollout's length (default: %(default)s)")  # fmt: skip
    add("--stride", type=positive_int, default=_D.stride, metavar="FRAMES",
        help="a rollout starts every this many frames of an event "
             "(default: %(default)s)")  # fmt: skip
    add("--batch-size", type=positive_int, default=_D.batch_size,
        help="rollouts per step (default: %(default)s)")  # fmt: skip
    add("--lr", type=positive_number, default=_D.lr,
        help="Adam's learning rate (default: %(default)s)")  # fmt: skip
    add("--speed-weight", type=non_negative_number, default=_D.speed_weight,
        help="the speed error's weight beside the gap error's 1 "
             "(default: %(default)s)")  # fmt: skip
    add("--safety-weight", type=non_negative_number, default=_D.safety_weight,
        help="the weight of the barrier as the gap approaches 0 or the TTC "
             f"{_D.safe_ttc_s:g} s (default: %(default)s)")  # fmt: skip
    add("--perturb-speed-mps", type=non_negative_number, default=_D.perturb_speed_mps,
        metavar="MPS",
        help="standard deviation of each rollout's start speed off the log's (default: "
             "%(default)s)")  # fmt: skip
    add("--perturb-gap-m", type=non_negative_number, default=_D.perturb_gap_m, metavar="M",
        help="standard deviation of each rollout's start position off the log's (default: "
             "%(default)s)")  # fmt: skip
    add("--seed", type=int, default=_D.seed, help="seed of the sampling (default: %(default)s)")
    add("--threads", type=positive_int, default=None,
        help="torch CPU threads (default: torch's own, one per core)")  # fmt: skip
    add("--no-store", action="store_true",
        help="do not write the new version's test predictions into the store's predictions "
             "table (default: write them, as drivecast train does)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    return dispatch(args, {"finetune": _finetune})


def _config(args: argparse.Namespace) -> FinetuneConfig:
    return FinetuneConfig(
        epochs=args.epochs, patience=args.patience, horizon_s=args.horizon_s,
        stride=args.stride, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
        speed_weight=args.speed_weight, safety_weight=args.safety_weight,
        perturb_speed_mps=args.perturb_speed_mps, perturb_gap_m=args.perturb_gap_m,
    )  # fmt: skip


def _event_record(e) -> dict[str, Any]:
    return dataclasses.asdict(e.event)


def _finetune(args: argparse.Namespace) -> int:
    import torch

    from feature_store import fsio
    from feature_store.datasets import find_dataset, load_dataset
    from simulation import finetune as ft
    from simulation.cli import load_models
    from simulation.policy import Policy
    from simulation.store_io import load_events
    from training.evaluate import check_disjoint

    started = time.perf_counter()
    problem = fsio.store_problem(args.store, local_only=True)
    if problem:
        raise UsageError(problem)
    cfg = _config(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    registry, (p,) = load_models(args.models_dir, args.store, [args.model])
    ref = p.entry.ref
    if p.kind != "torch":
        raise UsageError(
            f"{ref} is not a torch model ({p.kind}): closed-loop fine-tuning backpropagates "
            "through the rollout, so it needs a torch model (lstm_12, nn, ...)"
        )
    meta = p.entry.meta()
    try:
        ds = (load_dataset(args.dataset, args.store, args.datasets_dir) if args.dataset
              else find_dataset(meta, args.store, args.datasets_dir))  # fmt: skip
    except FileNotFoundError as exc:
        raise UsageError(f"dataset not found: {exc}") from None
    if ds.recipe.recipe_id != meta["recipe_id"]:
        raise UsageError(
            f"{ref} was trained on recipe {meta['recipe']}; dataset {ds.dataset_id} is recipe "
            f"{ds.recipe.name}: its inputs differ"
        )
    segments = {split: ds.split_segments(split) for split in ("train", "val")}
    held_out = set(meta.get("test_segments") or [])
    bench = registry.benchmark_record()
    held_out |= set(bench["segments"]) if bench else set()
    try:
        check_disjoint(held_out, segments["train"] + segments["val"])
    except ValueError as exc:
        raise UsageError(f"dataset {ds.dataset_id}: {exc} (of {ref} or the frozen benchmark): "
                         "fine-tuning never reads a test segment") from None  # fmt: skip
    policy = Policy(p)
    events = {split: load_events(args.store, segs, list(p.inputs), args.min_event_s,
                                 policy.history + 1)
              for split, segs in segments.items()}  # fmt: skip
    for split, name in (("train", "training"), ("val", "validation")):
        found = events[split]
        seconds = sum(e.event.duration_s for e in found)
        print(f"{name}: {len(found)} events, {seconds:.1f} s, in "
              f"{len({e.event.segment for e in found})} of {len(segments[split])} {name} "
              f"segments of dataset {ds.dataset_id}", flush=True)  # fmt: skip
        if not found:
            raise UsageError(
                f"no {name} events: no stretch of at least {args.min_event_s:g} s and "
                f"{policy.history + 1} frames behind the same front car under {MAX_GAP_M:g} m "
                "(try a smaller --min-event-s)"
            )

    def on_epoch(out: ft.Finetuned) -> None:
        r = out.history[-1]
        v = r["validation"]
        train = (f"train loss {r['train_loss']:.4f} (gap {r['train_gap']:.4f}, speed "
                 f"{r['train_speed']:.4f}, safety {r['train_safety']:.4f}); " if "train_loss"
                 in r else "the base: ")  # fmt: skip
        done = r["epoch"]
        spent = sum(h["seconds"] for h in out.history[1:])
        eta = f", ETA <= {spent / done * (cfg.epochs - done):.0f} s" if done else ""
        log.info(f"{ref} epoch {done}/{cfg.epochs}: {train}validation spacing RMSE "
                 f"{v['spacing_rmse_m']:.3f} m, speed RMSE {v['speed_rmse_mps']:.3f} m/s, "
                 f"{v['collisions']} collisions, {v['ttc_under_steps']} steps under "
                 f"{ft.m.TTC_THRESHOLD_S:g} s TTC (log {v['log_ttc_under_steps']}), "
                 f"{v['stress_collisions']} of {v['stress_runs']} stress starts collided; "
                 f"best epoch {out.best_epoch}; {r['seconds']:.1f} s{eta}")  # fmt: skip

    try:
        result = ft.finetune(policy, events["train"], events["val"], args.ego_front_m, cfg,
                             on_epoch)  # fmt: skip
    except ft.Diverged as exc:
        raise RunFailed(exc) from None
    except ValueError as exc:
        raise UsageError(exc) from None
    record = {
        "method": "closed-loop fine-tuning through the replay (simulation/finetune.py)",
        "base": ref,
        "dataset_id": ds.dataset_id,
        "settings": dataclasses.asdict(cfg) | {"ego_front_m": args.ego_front_m,
                                               "min_event_s": args.min_event_s,
                                               "steps": result.steps,
                                               "samples": result.samples},
        "selection": ft.SELECTION,
        "train_events": [_event_record(e) for e in events["train"]],
        "val_events": [_event_record(e) for e in events["val"]],
        "history": result.history,
        "best_epoch": result.best_epoch,
        "validation_base": result.base,
        "validation_best": result.best,
        "seconds": result.seconds,
        "command": getattr(args, "command_line", None),
    }  # fmt: skip
    entry = ft.register(registry, p, record, segments)
    print(f"{entry.ref}: fine-tuned from {ref}, epoch {result.best_epoch} of "
          f"{len(result.history) - 1} kept; validation spacing RMSE "
          f"{result.base['spacing_rmse_m']:.3f} -> {result.best['spacing_rmse_m']:.3f} m, "
          f"collisions {result.base['collisions']} -> {result.best['collisions']}, stress "
          f"collisions {result.base['stress_collisions']} -> "
          f"{result.best['stress_collisions']} of {result.best['stress_runs']} "
          f"({time.perf_counter() - started:.0f} s)", flush=True)  # fmt: skip
    _evaluate(entry, p.entry, args)
    return 0


def _evaluate(entry, base, args: argparse.Namespace) -> None:
    """The new version's open-loop test evaluation (as ``drivecast train`` registers one), and
    its test MAE beside the base's."""
    from training.session import evaluate_entry

    ev = evaluate_entry(
        entry, args.store, datasets_dir=args.datasets_dir, write_store=not args.no_store
    )
    new = ev.metrics()
    try:
        old = base.metrics()
    except FileNotFoundError:
        old = {}
    parts = []
    for axis in "xyz":
        key = f"mae_{axis}"
        if key in new:
            before = f"{old[key]:.4f} -> " if key in old else ""
            parts.append(f"{axis} {before}{new[key]:.4f}")
    print(f"{entry.ref} open-loop test MAE (m/s^2, {base.ref} -> {entry.ref}): "
          f"{'; '.join(parts)} ({len(ev.pred)} windows)")  # fmt: skip
    if not args.no_store:
        print(f"predictions: the store's predictions table, {entry.ref}")
    print(f"registered: {os.path.join(args.models_dir, entry.name, entry.version)}")
