"""The training verbs: ``drivecast train | evaluate | report | models``.

The dispatcher (drivecast/cli.py) imports this one module for all four verbs and calls
``configure(parser)`` on the verb's subparser; the verb is the subparser's own name (its
``prog`` ends with it), recorded in the parsed arguments for ``run``.

``train`` builds a ``TrainingConfig`` (training/config.py) from ``--config FILE`` and the flags
(a flag given wins over the file); the flags' choices come from the registries (recipes,
models, embedding models) and ``--help`` shows each default. A user's mistake (no store, an
empty store, a bad value, a model or dataset that does not exist) is one line on stderr and
exit status 2; a fit that diverges is exit status 1. The retraining verbs (retraining/cli.py)
share this module's ``dispatch``, ``bind_verb``, ``config_errors`` and ``UsageError``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from drivecast.errors import RunFailed, UsageError, positive_int
from feature_store.fsio import local_output_arg
from training.tracking import tracking_flag

VERBS = ("train", "evaluate", "report", "models")
DEFAULT_STORE, DEFAULT_MODELS = "data/store", "data/models"
# The registry's flag on every verb that reads or writes it; --models-dir is its older name.
MODELS_FLAGS = ("--models", "--models-dir")


def models_root(text: str) -> str:
    """argparse ``type`` of MODELS_FLAGS: a local folder or an object-storage URL, checked by
    training.registry.registry_location (an unknown scheme, a missing bucket: one line)."""
    from training.registry import registry_location

    try:
        return registry_location(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def models_flag(
    parser: argparse.ArgumentParser,
    default: str | None = None,
    help: str = f"model registry (default: {DEFAULT_MODELS})",
) -> None:
    """The registry's flag (MODELS_FLAGS), a folder or a URL (``models_root``), on every verb."""
    parser.add_argument(*MODELS_FLAGS, dest="models_dir", metavar="DIR|URL", default=default,
                        type=models_root, help=help)  # fmt: skip


def simulations_flag(parser: argparse.ArgumentParser, *older: str) -> None:
    """The flag of drivecast simulate's results folder (one folder per dataset:
    training/closed_loop.py), on the verb that writes it and the report that reads it."""
    from training.closed_loop import DEFAULT_SIMULATIONS

    parser.add_argument(
        "--simulations", *older, dest="simulations_dir", metavar="DIR",
        default=DEFAULT_SIMULATIONS, type=local_output_arg,
        help="closed-loop results, one folder per dataset id (default: %(default)s)",
    )  # fmt: skip


def bind_verb(parser: argparse.ArgumentParser, verbs: tuple[str, ...], module: str) -> str:
    """The verb a subparser is for (the last word of its ``prog``), recorded in the parsed
    arguments as ``_verb`` for ``dispatch``; ValueError if ``module`` does not serve it."""
    verb = parser.prog.split()[-1]
    if verb not in verbs:
        raise ValueError(f"{module} serves {verbs}, not {verb!r}")
    parser.set_defaults(_verb=verb)
    return verb


def dispatch(
    args: argparse.Namespace, verbs: Mapping[str, Callable[[argparse.Namespace], int]]
) -> int:
    """Run ``verbs[args._verb](args)``, the ``drivecast`` logger's progress lines shown (INFO).

    A ``UsageError`` propagates: drivecast/cli.py prints it as ``drivecast VERB: message``
    and exits 2.
    """
    logger = logging.getLogger("drivecast")
    if logger.level == logging.NOTSET:
        logger.setLevel(logging.INFO)  # the progress lines
    return verbs[args._verb](args)


@contextlib.contextmanager
def config_errors(flags: Mapping[str, str] | None = None) -> Iterator[None]:
    """A config that cannot be built inside becomes a ``UsageError`` of one line: the file's
    own problem (``ConfigError``, which names the file), or pydantic's first error as
    ``field: message (got value)``. ``flags`` maps a field set by a flag to the flag's name,
    so that the user reads what they typed (``--model``, not ``models``)."""
    from pydantic import ValidationError

    from drivecast.config import ConfigError

    try:
        yield
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "config"
        msg = err["msg"].removeprefix("Value error, ")  # pydantic's prefix of a validator's
        raise UsageError(
            f"{(flags or {}).get(field, field)}: {msg} (got {err['input']!r})"
        ) from None
    except ConfigError as exc:
        raise UsageError(exc) from None


def configure(parser: argparse.ArgumentParser) -> None:
    verb = bind_verb(parser, VERBS, "training.cli")
    {
        "train": _configure_train,
        "evaluate": _configure_evaluate,
        "report": _configure_report,
        "models": _configure_models,
    }[verb](parser)


def _configure_train(parser: argparse.ArgumentParser) -> None:
    from feature_store.dataset_cli import datasets_flag
    from feature_store.recipes import RECIPES
    from pipelines.embedding.ids import DEFAULT_EMBEDDING_MODEL, FEATURE_DIMS
    from training.config import DEFAULT_WEIGHTS, TrainingConfig
    from training.specs import MODELS

    d = {k: f.default for k, f in TrainingConfig.model_fields.items()}
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (
        "Train models on a recipe's dataset of the store, evaluate each on its test split, "
        "register it and write its predictions into the store.\n\nmodels: " + ", ".join(MODELS)
    )
    add = parser.add_argument
    add("--config", default=None, help="YAML file of training settings (flags win)")
    add("--store", default=None, help=f"feature store folder (default: {d['store']})")
    models_flag(parser, help=f"model registry (default: {d['models_dir']})")
    datasets_flag(parser)
    add("--recipe", default=None, choices=sorted(RECIPES), help=f"default: {d['recipe']}")
    add(
        "--model",
        default=None,
        metavar="NAME[,NAME]",
        help="all, or model names separated by commas; champion: the champion's model "
        "(default: all)",
    )
    add(
        "--quick",
        action="store_true",
        default=None,
        help="few epochs, small models: a smoke run, marked QUICK in every report",
    )
    add("--cell", default=None, choices=["lstm", "gru"], help=f"default: {d['cell']}")
    add("--target", default=None, choices=["search", "absolute", "residual"],
        help="what learned models predict: the accelerations (absolute, the paper's), their "
        "change over persistence (residual), or whichever is better on validation (search; "
        f"quick runs: absolute) (default: {d['target']})")  # fmt: skip
    add("--loss", default=None, choices=["search", "mse", "l1", "huber"],
        help="the loss learned models fit (mse: the paper's; l1: the report's MAE), or "
        "whichever is better on validation (search; quick runs: mse) "
        f"(default: {d['loss']})")  # fmt: skip
    add(
        "--epochs",
        type=positive_int,
        default=None,
        help="maximum epochs, >= 1 (default: 150, --quick 3)",
    )
    add(
        "--train-seed",
        type=int,
        default=None,
        help=f"seed of initialisation, shuffling, ensembles (default: {d['train_seed']})",
    )
    add(
        "--embedding-model",
        default=None,
        choices=sorted(FEATURE_DIMS),
        help="the camera models' embedding model, as for drivecast etl (default: the one whose "
        f"ETL vectors the store holds; if none, {DEFAULT_EMBEDDING_MODEL})",
    )
    add(
        "--weights",
        default=None,
        help="imagenet | random | PATH, as for drivecast etl (default: the store's ETL "
        f"vectors'; if none, {DEFAULT_WEIGHTS})",
    )
    add(
        "--seed",
        type=int,
        default=None,
        help="seed of --weights random, as for drivecast etl (default: 0)",
    )
    add("--threads", type=positive_int, default=None,
        help="torch CPU threads (default: torch's own, one per core)")  # fmt: skip
    add("--tree-jobs", type=positive_int, default=None,
        help=f"XGBoost / LightGBM / scikit-learn threads (default: {d['tree_jobs']})")  # fmt: skip
    add("--image-size", type=int, default=None,
        help=f"embedding model input side, px (default: {d['image_size']})")  # fmt: skip
    add("--max-batches", type=positive_int, default=None,
        help="at most this many batches per epoch (benchmarks; default: all)")  # fmt: skip
    add(
        "--no-embedding-cache",
        dest="embedding_cache",
        action="store_false",
        default=None,
        help="recompute embeddings from the images per batch (benchmarks only)",
    )
    add(
        "--cam-dropout",
        type=float,
        default=None,
        help=f"dropout on the camera models' embeddings (default: {d['cam_dropout']}, chosen "
        "on validation)",
    )
    add("--report-dir", default=None, help="also write the report here (default: none)")
    tracking_flag(parser)


def _configure_evaluate(parser: argparse.ArgumentParser) -> None:
    from feature_store.dataset_cli import datasets_flag

    parser.description = (
        "Evaluate registered versions on the test split of their own or another compatible "
        "dataset; the predictions go into the store's predictions table."
    )
    parser.add_argument(
        "--store", default=DEFAULT_STORE, help="feature store (default: %(default)s)"
    )
    _models_flag(parser)
    parser.add_argument(
        "--model",
        default="all",
        metavar="NAME[:VERSION]",
        help="a version, a name (its newest), champion, or all (default)",
    )
    parser.add_argument(
        "--dataset",
        default=None,
        metavar="ID",
        help="a built dataset of the same recipe (default: the model's own)",
    )
    datasets_flag(parser)


def _configure_report(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write the MAE table (with 95 % segment-bootstrap intervals and the trivial baselines), "
        "the timing table and the figures for the models of one dataset, and the closed-loop "
        "section of drivecast simulate's latest results on it."
    )
    _models_flag(parser)
    parser.add_argument(
        "--out",
        default="data/reports",
        type=local_output_arg,
        help="report folder (default: %(default)s)",
    )
    parser.add_argument(
        "--dataset",
        default=None,
        metavar="ID",
        help="the dataset whose models to report (default: the newest trained)",
    )
    parser.add_argument(
        "--store", default=None, help="only models trained on datasets of this store"
    )
    simulations_flag(parser)


def _configure_models(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    ls = sub.add_parser(
        "list",
        help="every registered version: created, dataset, quick, test MAE, alias",
        description="List every registered model version, oldest first per model: "
        "creation time, dataset id, whether it was a --quick smoke run, its test MAE, and "
        "the word champion beside the version the champion alias names.",
    )
    promote = sub.add_parser(
        "promote",
        help="point the champion alias at NAME[:VERSION] (atomically)",
        description="Point the champion alias at a registered version (NAME alone: its "
        "newest). The alias file is replaced atomically, so a server following it sees the "
        "old champion or the new one. A version drivecast serve would refuse (a recipe that "
        "reads the future, e.g. paper) is refused here too; a --quick smoke model needs "
        "--force.",
    )
    promote.add_argument("ref", metavar="NAME[:VERSION]", help="e.g. lstm_12 or lstm_12:v0003")
    show = sub.add_parser(
        "show",
        help="one version's provenance, test MAE and what was fitted (IDM: its parameters)",
        description="Show one registered version (NAME alone: its newest; an alias such as "
        "champion): its dataset, recipe, test MAE, the form a learned model chose on "
        "validation and every candidate's validation MAE; for the IDM the fit chosen on "
        "validation, its fitted parameters (those at a bound marked), every candidate fit's "
        "validation MAE, and its and zero's validation MAE over all windows and over those "
        "with a front car. --json prints the whole meta.json instead.",
    )
    show.add_argument("ref", metavar="NAME[:VERSION]", help="e.g. idm or idm:v0002")
    show.add_argument("--json", action="store_true", help="print the version's meta.json")
    promote.add_argument("--reason", default="", help="why (kept in the alias record)")
    promote.add_argument(
        "--force", action="store_true", help="promote a --quick smoke model all the same"
    )
    tracking_flag(promote)  # the champion alias in MLflow too
    for p in (ls, promote, show):
        _models_flag(p)


def _models_flag(parser: argparse.ArgumentParser) -> None:
    models_flag(parser, DEFAULT_MODELS)


def run(args: argparse.Namespace) -> int:
    return dispatch(
        args, {"train": _train, "evaluate": _evaluate, "report": _report, "models": _models}
    )


def _check_store(store: str, verb: str, frames: bool = True) -> None:
    from feature_store.fsio import store_problem
    from feature_store.schema import FRAMES

    problem = store_problem(store, FRAMES.name if frames else None)
    if problem:
        raise UsageError(problem)


def config_from_args(args: argparse.Namespace):
    """The TrainingConfig of ``--config`` and the flags; UsageError naming a bad field."""
    from drivecast.config import load_config
    from training.config import TrainingConfig
    from training.specs import MODELS

    # Each flag's destination is its config key (one to one: docs/training.md), --model's
    # words read below.
    overrides: dict[str, Any] = {
        k: getattr(args, k)
        for k in TrainingConfig.model_fields
        if k != "model" and hasattr(args, k)
    }
    named = {"models_dir": "--models", "datasets_dir": "--datasets",
             "embedding_cache": "--no-embedding-cache"}  # fmt: skip
    flags = {  # a value that came from a flag is named as the flag
        k: named.get(k, "--" + k.replace("_", "-")) for k, v in overrides.items() if v is not None
    }
    if args.model is not None:
        words = [m.strip() for m in args.model.split(",") if m.strip()]
        if any(w not in ("all", *MODELS) for w in words):  # champion, or a typo to report
            with config_errors(flags):
                models_dir = load_config(TrainingConfig, args.config, overrides).models_dir
            words = list(dict.fromkeys(w if w == "all" else _model_name(models_dir, w)
                                       for w in words))  # fmt: skip
        overrides["model"] = words
        flags["model"] = "--model"
    with config_errors(flags):
        return load_config(TrainingConfig, args.config, overrides)


def _model_name(models_dir: str, word: str) -> str:
    """A ``--model`` word of ``train`` read by the registry's parser: a name, or ``champion``
    (the champion's model); UsageError for a version or an alias that is not set."""
    from training.registry import NotRegistered, Registry

    try:
        return Registry(models_dir).model_name(word)
    except (NotRegistered, ValueError) as exc:
        raise UsageError(f"--model: {exc}") from None


def _train(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    _check_store(cfg.store, "train")
    from feature_store.store import StoreBusy
    from pipelines.embedding.ids import WeightsUnavailable
    from training.session import TrainingSession
    from training.tracking import open_tracking
    from training.train import TrainingDiverged

    tracking = open_tracking(cfg.tracking, cfg.models_dir)  # a mistake here costs no training
    try:
        session = TrainingSession(cfg)
        entries = session.train_all()
    except TrainingDiverged as exc:
        raise RunFailed(exc) from None
    except (ValueError, FileNotFoundError, WeightsUnavailable, StoreBusy) as exc:
        raise UsageError(exc) from None
    report_dir = None
    if cfg.report_dir and len(session.skipped) < len(cfg.model_names):
        from training.registry import Registry
        from training.report import write_report

        print(write_report(Registry(cfg.models_dir), cfg.report_dir, session.dataset.dataset_id))
        report_dir = cfg.report_dir
    if tracking is not None:
        _track_train(tracking, args, cfg, session.dataset.dataset_id, entries, report_dir)
    if session.skipped and "all" not in cfg.model:
        # Named models the store cannot feed: the others trained, but the user asked for these.
        raise UsageError(
            f"could not train {', '.join(session.skipped)}: the store has no images or crops of "
            f"{', '.join(sorted(set().union(*session.skipped.values())))} (see above)"
        )
    return 0


def _track_train(tracking, args, cfg, dataset_id: str, entries, report_dir) -> None:
    """Log a finished ``train`` to MLflow (training/tracking.py); RunFailed when MLflow fails,
    naming the versions that are registered all the same."""
    from drivecast.version import code_version
    from training.registry import TRAINING_CODE
    from training.tracking import TrackingFailed

    tags = {"dataset_id": dataset_id, "code_version": code_version(TRAINING_CODE),
            "drivecast.command": args.command_line}  # fmt: skip
    try:
        tracking.log_verb("train", cfg.model_dump(mode="json"), tags, entries,
                          report_dir=report_dir)  # fmt: skip
    except TrackingFailed as exc:
        done = ", ".join(e.ref for e in entries) or "nothing"
        raise RunFailed(f"{exc} (trained and registered: {done})") from None


def _evaluate(args: argparse.Namespace) -> int:
    _check_store(args.store, "evaluate")
    from training.registry import NotRegistered, Registry
    from training.session import IncompatibleDataset, evaluate_entry
    from training.specs import ENCODERS
    from training.uncertainty import segment_bootstrap

    reg = Registry(args.models_dir)
    try:
        if args.model == "all":
            entries = [reg.latest(n) for n in reg.names() if n not in ENCODERS]
            if not entries:
                raise UsageError(f"no models in {args.models_dir}: run drivecast train")
        else:
            entries = [reg.resolve(args.model)]
        for entry in entries:
            ev = evaluate_entry(entry, args.store, args.dataset, args.datasets_dir)
            cis = segment_bootstrap(ev.window_errors(), ev.segment)
            parts = [f"{n} {ci.text()}" for n, ci in zip(ev.target_names, cis, strict=True)]
            print(
                f"{entry.ref} on {ev.dataset_id}: test MAE (m/s^2, 95 % segment-bootstrap "
                f"interval) {'; '.join(parts)} ({len(ev.pred)} windows, "
                f"{len(set(ev.segment.tolist()))} segments)"
            )
    except (NotRegistered, IncompatibleDataset, FileNotFoundError, ValueError) as exc:
        raise UsageError(exc) from None
    return 0


def _report(args: argparse.Namespace) -> int:
    if args.store is not None:
        _check_store(args.store, "report", frames=False)
    from training.registry import Registry
    from training.report import NoModels, write_report

    try:
        print(write_report(Registry(args.models_dir), args.out, args.dataset, args.store,
                           args.simulations_dir))  # fmt: skip
    except (NoModels, ValueError, FileNotFoundError) as exc:
        raise UsageError(exc) from None
    return 0


def _models(args: argparse.Namespace) -> int:
    from training.registry import CHAMPION, NotRegistered, Registry, registry_problem

    reg = Registry(args.models_dir)
    if args.action == "promote":
        from training.tracking import TrackingFailed, open_tracking

        tracking = open_tracking(args.tracking, args.models_dir)
        try:
            _check_promotable(reg.resolve(args.ref), args.force)
            entry = reg.promote(args.ref, reason=args.reason)
        except (NotRegistered, ValueError) as exc:
            raise UsageError(exc) from None
        print(f"{CHAMPION} -> {entry.ref}")
        if tracking is not None:
            try:
                tracking.sync_champion()
            except TrackingFailed as exc:
                raise RunFailed(f"{exc} ({CHAMPION} is {entry.ref} in {args.models_dir} all "
                                "the same)") from None  # fmt: skip
        return 0
    problem = registry_problem(args.models_dir)
    if problem:
        raise UsageError(problem)
    if args.action == "show":
        try:
            entry = reg.resolve(args.ref)
        except (NotRegistered, ValueError) as exc:
            raise UsageError(exc) from None
        meta = entry.meta()
        print(json.dumps(meta, indent=2, sort_keys=True) if args.json else describe(entry))
        return 0
    rows = model_rows(reg)
    if not rows:
        print(f"no models in {args.models_dir}: run drivecast train", file=sys.stderr)
        return 0
    print(format_table(MODEL_COLUMNS, rows))
    return 0


def _check_promotable(entry, force: bool) -> None:
    """ValueError when ``entry`` must not become the champion: the server's own rule
    (training/servable.py), and a ``--quick`` smoke model unless ``force``."""
    from training.predictor import load
    from training.servable import servable_recipe

    if _is_quick(entry.meta()) and not force:
        raise ValueError(
            f"{entry.ref} is a --quick smoke model (few epochs, small model): pass --force to "
            "make it the champion all the same"
        )
    try:
        core = load(entry)
    except Exception as exc:  # noqa: BLE001 (a checkpoint the server could not load either)
        raise ValueError(
            f"{entry.ref}: its checkpoint cannot be loaded ({type(exc).__name__}: {exc})"
        ) from None
    servable_recipe(core, entry.ref)


def _is_quick(meta: dict[str, Any]) -> bool | None:
    """Whether a version was a ``--quick`` smoke run (None: not said, or a trivial baseline,
    which has no size or epochs for --quick to shrink)."""
    return meta.get("options", {}).get("quick") if meta.get("kind") != "trivial" else None


MODEL_COLUMNS = (
    "MODEL",
    "VERSION",
    "CREATED",
    "DATASET",
    "QUICK",
    "TEST MAE X",
    "TEST MAE Y",
    "ALIAS",
)


def model_rows(reg) -> list[tuple[str, ...]]:
    """One row of ``MODEL_COLUMNS`` per registered version."""
    aliases: dict[tuple[str, str], list[str]] = {}
    for a in reg.aliases():
        e = reg.alias(a)
        if e is not None:
            aliases.setdefault((e.name, e.version), []).append(a)
    rows = []
    for name in reg.names():
        for e in reg.versions(name):
            meta = e.meta()
            try:
                m = e.metrics()
            except FileNotFoundError:
                m = {}
            maes = [
                f"{m[k]:.4f}" if isinstance(m.get(k), float) else "-" for k in ("mae_x", "mae_y")
            ]
            quick = _is_quick(meta)
            rows.append(
                (
                    name,
                    e.version,
                    meta.get("created_at", "-"),
                    meta.get("dataset_id", "-"),
                    {True: "yes", False: "no"}.get(quick, "-"),
                    *maes,
                    ",".join(aliases.get((name, e.version), [])) or "-",
                )
            )
    return rows


def _num(v: Any, digits: int = 4) -> str:
    return f"{v:.{digits}f}" if isinstance(v, float) else "-" if v is None else str(v)


# The IDM's parameters in IDMParams order, with their units.
IDM_UNITS = {"a_max": "m/s^2", "v0": "m/s", "time_headway": "s", "s0": "m", "b": "m/s^2",
             "delta": ""}  # fmt: skip


def idm_lines(r: dict[str, Any]) -> list[str]:
    """What ``models show`` says of an IDM's report (its meta's ``idm``)."""
    at_bound = set(r.get("at_bound") or [])
    lines = [f"IDM fit: {r.get('fit', 'linear/all/first')}"
             + (" (chosen on validation)" if r.get("fit_search") else ""),
             "fitted parameters:"]  # fmt: skip
    params = r["params"]
    for name in sorted(params, key=lambda n: list(IDM_UNITS).index(n) if n in IDM_UNITS else 99):
        value = params[name]
        note = " (at its bound)" if name in at_bound else ""
        lines.append(f"  {name:<13} {_num(float(value))} {IDM_UNITS.get(name, '')}{note}".rstrip())
    if "val_mae" in r:
        n, n_front = r.get("val_windows", "-"), r.get("val_front_windows", "-")
        rows = [(f"{what} ({count} windows)", _num(r[key]["idm"]), _num(r[key]["zero"]))
                for what, count, key in (("all", n, "val_mae"), ("all, x", n, "val_mae_x"),
                                         ("front car", n_front, "val_mae_front"),
                                         ("front car, x", n_front, "val_mae_front_x"))]  # fmt: skip
        table = format_table(("VALIDATION MAE (m/s^2)", "IDM", "ZERO"), rows)
        lines += ["", *table.splitlines()]
    if r.get("fit_search"):
        rows = [(c["fit"], _num(c["val_mae"]), _num(c["val_mae_x"]),
                 ",".join(c.get("at_bound") or []) or "-") for c in r["fit_search"]]  # fmt: skip
        table = format_table(("FIT", "VAL MAE", "VAL MAE X", "AT BOUND"), rows)
        lines += ["", *table.splitlines()]
    if isinstance(r.get("calibration"), dict):
        lines += ["", *calibration_lines(r)]
    return lines


def calibration_lines(r: dict[str, Any]) -> list[str]:
    """What ``models show`` says of an IDM calibrated in closed loop (``drivecast simulate
    --calibrate-idm``, simulation/calibrate.py): where from, on what, every start's best point
    and the one chosen on validation."""
    c, base = r["calibration"], r.get("calibrated_from") or {}
    ev = c["events"]
    chosen = c["chosen"]
    lines = [f"closed-loop calibration of {base.get('model', '-')} (its fit "
             f"{base.get('fit') or 'linear/all/first'}, validation MAE "
             f"{_num(base.get('val_mae'))} m/s^2) on dataset {c['dataset_id']}",
             f"objective: {c['objective']}",
             f"optimiser: {c['optimiser']}"]  # fmt: skip
    for split, word in (("train", "training"), ("val", "validation")):
        e = ev[split]
        lines.append(f"{word} events: {len(e['events'])} ({e['seconds']:.1f} s) in "
                     f"{len({x['segment'] for x in e['events']})} of {len(e['segments'])} "
                     f"segments")  # fmt: skip
    rows = [(s["label"], str(s["replays"]), s["stopped"],
             f"{_num(s['checks'][0]['train']['spacing_rmse_m'], 3)} / "
             f"{_num(s['checks'][0]['val']['spacing_rmse_m'], 3)}",
             str(s["best"]["iteration"]), _num(s["best"]["train"]["spacing_rmse_m"], 3),
             _num(s["best"]["val"]["spacing_rmse_m"], 3),
             f"{s['best']['train']['collisions']} / {s['best']['val']['collisions']}")
            for s in c["searches"]]  # fmt: skip
    header = ("START", "REPLAYS", "STOPPED", "AT START TRAIN / VAL", "BEST AT", "TRAIN",
              "VAL", "COLLISIONS TRAIN / VAL")  # fmt: skip
    lines += ["", "spacing RMSE (m) at each start and at its best point on validation:"]
    lines += [*format_table(header, rows).splitlines(), "",
              f"chosen on validation: {chosen['start']}, iteration {chosen['iteration']}: "
              f"spacing RMSE training {_num(chosen['train']['spacing_rmse_m'], 3)} m, "
              f"validation {_num(chosen['val']['spacing_rmse_m'], 3)} m"]  # fmt: skip
    return lines


def describe(entry) -> str:
    """``models show``: one version's provenance, test MAE and what its kind fitted."""
    meta = entry.meta()
    try:
        m = entry.metrics()
    except FileNotFoundError:
        m = {}
    maes = " ".join(f"{a} {_num(m[f'mae_{a}'])}" for a in "xyz" if f"mae_{a}" in m) or "-"
    lines = [f"{entry.ref}: kind {meta.get('kind', '-')}, created {meta.get('created_at', '-')}",
             f"dataset {meta.get('dataset_id', '-')} (recipe {meta.get('recipe', '-')})",
             f"test MAE (m/s^2): {maes}"]  # fmt: skip
    if "target_form" in meta:
        lines.append(f"target form / loss: {meta['target_form']} / {meta.get('loss', '-')}")
    if meta.get("form_search"):
        rows = [(f"{c['target_form']}/{c['loss']}", _num(c["val_mae"]), _num(c["val_mae_x"]))
                for c in meta["form_search"]]  # fmt: skip
        lines += ["", *format_table(("FORM", "VAL MAE", "VAL MAE X"), rows).splitlines()]
    if isinstance(meta.get("idm"), dict) and "params" in meta["idm"]:
        lines += ["", *idm_lines(meta["idm"])]
    return "\n".join(lines)


def format_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """Left-aligned columns two spaces apart, a header line first."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
        for r in [header, *rows]
    ]
    return "\n".join(lines)
