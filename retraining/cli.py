"""The retraining verbs: ``drivecast retrain | schedule | runs``.

``retrain`` runs one cycle (retraining/cycle.py) and exits 0 when it ended ``ok`` or ``skipped``,
1 when it failed (one line: the run and its error; the row in ``runs`` says the same), 2 for a
user's mistake (a bad flag or config: one line), 75 (EX_TEMPFAIL: try again later) when another
cycle holds the registry (the line names the running one). ``schedule`` runs cycles on a cron
and, with ``--on-new-data``, when new input files appear (retraining/schedule.py), until SIGTERM
or Ctrl-C. ``runs list`` prints the ``runs`` table, ``runs show RUN`` one run in full.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from typing import Any

from drivecast.errors import CommandError, RunFailed, UsageError, positive_int
from retraining.config import DEFAULT_CHALLENGERS
from training.cli import (
    bind_verb,
    config_errors,
    dispatch,
    models_flag,
)
from training.tracking import tracking_flag

VERBS = ("retrain", "schedule", "runs")
BUSY = 75  # EX_TEMPFAIL


def configure(parser: argparse.ArgumentParser) -> None:
    verb = bind_verb(parser, VERBS, "retraining.cli")
    if verb == "runs":
        _configure_runs(parser)
        return
    _cycle_flags(parser)
    if verb == "schedule":
        add = parser.add_argument
        add("--cron", default=None, help='crontab fields, e.g. "0 3 * * *" (default: config\'s)')
        add("--no-cron", action="store_true", help="no timed runs (only --on-new-data)")
        add("--on-new-data", action="store_true", default=None,
            help="also run a cycle when new input files appear")  # fmt: skip
        add("--poll", "--poll-s", dest="poll_s", type=float, default=None, metavar="SECONDS",
            help="seconds between checks for new input files (default 300)")  # fmt: skip
        add("--timezone", default=None, help="the cron's time zone (default UTC)")


def _cycle_flags(parser: argparse.ArgumentParser) -> None:
    from feature_store.dataset_cli import datasets_flag

    add = parser.add_argument
    add("--config", default=None, help="YAML file of cycle settings (flags win)")
    add("--input", action="append", default=None, metavar="GLOB",
        help="tars, tfrecords, folders or globs (repeatable)")  # fmt: skip
    add("--store", default=None, help="feature store (default data/store)")
    models_flag(parser)
    datasets_flag(parser)
    add("--recipe", default=None,
        help="the challengers' recipe (default: the champion's, else corrected)")  # fmt: skip
    _, *rest = DEFAULT_CHALLENGERS
    add("--challengers", default=None, metavar="NAME,NAME",
        help="models to train, champion for the champion's model (default: the champion's "
        f"model and {', '.join(rest)}; before the first champion "
        f"{','.join(DEFAULT_CHALLENGERS)})")  # fmt: skip
    add("--quick", action="store_true", default=None,
        help="few epochs, small models: a smoke run (the registry marks it quick)")  # fmt: skip
    add("--cameras", default=None, choices=["FRONT", "all", "none"],
        help="ETL cameras to embed (default: the store's last ETL, else all)")  # fmt: skip
    add("--threads", type=int, default=None,
        help="torch CPU threads (default: torch's own, one per core)")  # fmt: skip
    add("--rebase-benchmark", action="store_true", default=None,
        help="make every test segment of the new dataset the frozen benchmark")  # fmt: skip
    add("--force", action="store_true", default=None,
        help="train and judge even when nothing is new")  # fmt: skip
    tracking_flag(parser)  # each cycle a run in MLflow (training/tracking.py)


def _configure_runs(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    ls = sub.add_parser("list", help="one line per retraining cycle, oldest first")
    ls.add_argument("--last", type=positive_int, default=None, metavar="N",
                    help="only the last N runs, N >= 1 (default: all)")  # fmt: skip
    show = sub.add_parser("show", help="one run in full: reasons, metrics, steps")
    show.add_argument("run_id", metavar="RUN", help="a run id (or a unique prefix), or 'last'")
    for p in (ls, show):
        p.add_argument("--store", default="data/store", help="default: %(default)s")


def config_from_args(args: argparse.Namespace):
    """The CycleConfig of ``--config`` and the flags; UsageError naming a bad field."""
    from drivecast.config import load_config
    from retraining.config import CycleConfig

    top_keys = ("input", "store", "models_dir", "datasets_dir", "recipe", "force",
                "rebase_benchmark")  # fmt: skip
    top = {k: getattr(args, k, None) for k in top_keys}
    if args.challengers is not None:
        top["challengers"] = [c.strip() for c in args.challengers.split(",") if c.strip()]
    with config_errors():
        base = load_config(CycleConfig, args.config, {})
        data = base.model_dump(mode="json", exclude_unset=True)
        data |= {k: v for k, v in top.items() if v is not None}
        training = dict(data.get("training", {}))
        training |= {k: v for k, v in (("quick", args.quick), ("threads", args.threads),
                                       ("tracking", args.tracking)) if v is not None}  # fmt: skip
        etl = dict(data.get("etl", {})) | ({"cameras": args.cameras} if args.cameras else {})
        schedule = dict(data.get("schedule", {}))
        if args._verb == "schedule":
            schedule |= {
                k: getattr(args, k)
                for k in ("cron", "on_new_data", "poll_s", "timezone")
                if getattr(args, k) is not None
            }
            if args.no_cron:
                schedule["cron"] = None
        data |= {"training": training, "etl": etl, "schedule": schedule}
        return CycleConfig.model_validate(data)


def run(args: argparse.Namespace) -> int:
    return dispatch(args, {"retrain": _retrain, "schedule": _schedule, "runs": _runs})


def _check_inputs(cfg, exist: bool = False) -> None:
    """The inputs named and the store usable; ``exist``: each input matches a file now (a
    ``schedule`` may wait for its first files, a ``retrain`` has none to wait for)."""
    from feature_store.fsio import store_problem
    from pipelines.waymo.sources import MissingFilesystemError, check_inputs

    if not cfg.input:
        raise UsageError("name the inputs: --input GLOB (or input: in --config)")
    problem = store_problem(cfg.store, create=True)  # the cycle's ETL makes a missing one
    if problem:
        raise UsageError(problem)
    if exist:
        try:
            check_inputs(cfg.input)
        except (FileNotFoundError, MissingFilesystemError) as exc:
            raise UsageError(f"--input {exc}") from None


def _check_challengers(cfg) -> None:
    """``champion`` among the challengers of a registry that has none: the user's mistake."""
    from training.registry import CHAMPION, NotRegistered, Registry

    if cfg.challengers and CHAMPION in cfg.challengers:
        try:
            Registry(cfg.models_dir).resolve(CHAMPION)
        except NotRegistered as exc:
            raise UsageError(f"--challengers: {exc}") from None


def _retrain(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    _check_inputs(cfg, exist=True)
    _check_challengers(cfg)
    from retraining.cycle import StopFlag, run_cycle
    from retraining.lock import CycleBusy
    from retraining.runs import FAILED
    from training.tracking import TrackingFailed, open_tracking

    tracking = open_tracking(cfg.training.get("tracking"), cfg.models_dir)
    stop = StopFlag()
    signal.signal(signal.SIGTERM, lambda *_: stop.set("SIGTERM"))
    try:
        run = run_cycle(cfg, "manual", stop)
    except CycleBusy as exc:
        raise CommandError(exc, BUSY) from None
    if tracking is not None:
        from retraining.cycle import track_cycle

        try:
            track_cycle(tracking, run)
        except TrackingFailed as exc:
            raise RunFailed(f"{exc} (run {run.run_id} {run.status} all the same: "
                            f"drivecast runs show {run.run_id})") from None  # fmt: skip
    if run.status == FAILED:
        raise RunFailed(f"run {run.run_id} failed: {run.error}")
    print(_summary(run))
    return 0


def _summary(run) -> str:
    if run.decision == "skipped":
        return f"run {run.run_id}: {run.reason}"
    change = (f"champion {run.champion_before or 'none'} -> {run.champion_after}"
              if run.champion_after != run.champion_before
              else f"champion {run.champion_before or 'none'} stays")  # fmt: skip
    return (f"run {run.run_id}: {run.decision}, {change} ({run.seconds:.1f} s; "
            f"drivecast runs show {run.run_id} gives every reason)")  # fmt: skip


def _schedule(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    _check_inputs(cfg)
    _check_challengers(cfg)
    if cfg.schedule.cron is None and not cfg.schedule.on_new_data:
        raise UsageError("nothing to schedule: give --cron or --on-new-data")
    from retraining.schedule import serve_schedule
    from training.tracking import open_tracking

    return serve_schedule(cfg, tracking=open_tracking(cfg.training.get("tracking"),
                                                      cfg.models_dir))  # fmt: skip


# ------------------------------------------------------------------------------------ runs

RUN_COLUMNS = ("RUN", "TRIGGER", "STARTED", "SECONDS", "STATUS", "DECISION", "+SEGMENTS",
               "CHAMPION BEFORE", "CHAMPION AFTER", "ERROR")  # fmt: skip


def run_rows(runs) -> list[tuple[str, ...]]:
    """One row of ``RUN_COLUMNS`` per run."""
    return [(r.run_id, r.trigger, r.started_at, "-" if r.seconds is None else f"{r.seconds:.1f}",
             r.status, r.decision or "-", str(r.segments_added), r.champion_before or "-",
             r.champion_after or "-", (r.error[:60] + "...") if len(r.error) > 60
             else r.error or "-") for r in runs]  # fmt: skip


def _runs(args: argparse.Namespace) -> int:
    from feature_store.fsio import store_problem
    from retraining.runs import read_runs
    from training.cli import format_table

    problem = store_problem(args.store)
    if problem:
        raise UsageError(problem)
    runs = read_runs(args.store)
    if args.action == "list":
        if not runs:
            print(f"no runs in {args.store}: run drivecast retrain", file=sys.stderr)
            return 0
        print(format_table(RUN_COLUMNS, run_rows(runs[-args.last :] if args.last else runs)))
        return 0
    want = args.run_id
    found = runs[-1:] if want == "last" else [r for r in runs if r.run_id.startswith(want)]
    if len(found) != 1:
        raise UsageError(f"{'no' if not found else 'more than one'} run matches {want!r} in "
                        f"{args.store}")  # fmt: skip
    print(json.dumps(_shown(found[0]), indent=2, default=float))
    return 0


def _shown(run) -> dict[str, Any]:
    row = run.row()
    for k in ("metrics_json", "steps_json", "config_json"):
        row[k.removesuffix("_json")] = json.loads(row.pop(k) or "{}")
    return row
