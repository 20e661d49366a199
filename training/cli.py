"""The training verbs: ``drivecast train | evaluate | report | models``.

The dispatcher (drivecast/cli.py) imports this one module for all four verbs and calls
``configure(parser)`` on the verb's subparser; the verb is the subparser's own name (its
``prog`` ends with it), recorded in the parsed arguments for ``run``.

``train`` builds a ``TrainingConfig`` (training/config.py) from ``--config FILE`` and the flags
(a flag given wins over the file); the flags' choices come from the registries (recipes,
models, embedding models) and ``--help`` shows each default. A user's mistake (no store, an
empty store, a bad value, a model or dataset that does not exist) is one line on stderr and
exit status 2; a fit that diverges is exit status 1. The retraining verbs (retraining/cli.py)
share this module's ``dispatch``, ``bind_verb``, ``config_errors`` and ``UserError``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Callable, Iterator, Mapping
from typing import Any

VERBS = ("train", "evaluate", "report", "models")
DEFAULT_STORE, DEFAULT_MODELS = "data/store", "data/models"
# The registry's flag on every verb that reads or writes it; --models-dir is its older name.
MODELS_FLAGS = ("--models", "--models-dir")


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


class UserError(Exception):
    """A mistake of the command line or of the data it names: one line, exit 2."""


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

    A ``UserError`` is one line on stderr, ``drivecast VERB: message``, and exit status 2;
    with ``--debug`` it propagates (drivecast/cli.py prints its traceback).
    """
    logger = logging.getLogger("drivecast")
    if logger.level == logging.NOTSET:
        logger.setLevel(logging.INFO)  # the progress lines
    verb = args._verb
    try:
        return verbs[verb](args)
    except UserError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"drivecast {verb}: {exc}", file=sys.stderr)
        return 2


@contextlib.contextmanager
def config_errors(flags: Mapping[str, str] | None = None) -> Iterator[None]:
    """A config that cannot be built inside becomes a ``UserError`` of one line: the file's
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
        raise UserError(
            f"{(flags or {}).get(field, field)}: {msg} (got {err['input']!r})"
        ) from None
    except ConfigError as exc:
        raise UserError(exc) from None


def configure(parser: argparse.ArgumentParser) -> None:
    verb = bind_verb(parser, VERBS, "training.cli")
    {
        "train": _configure_train,
        "evaluate": _configure_evaluate,
        "report": _configure_report,
        "models": _configure_models,
    }[verb](parser)


def _configure_train(parser: argparse.ArgumentParser) -> None:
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
    add(*MODELS_FLAGS, dest="models_dir", metavar="DIR", default=None,
        help=f"model registry (default: {d['models_dir']})")  # fmt: skip
    add("--datasets-dir", default=None, help="dataset folders (default: STORE/datasets)")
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
    add(
        "--epochs",
        type=_positive_int,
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
    add("--threads", type=_positive_int, default=None, help="torch CPU threads")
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
    add("--report-dir", default=None, help="also write the report here")


def _configure_evaluate(parser: argparse.ArgumentParser) -> None:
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
    parser.add_argument("--datasets-dir", default=None, help="default: STORE/datasets")


def _configure_report(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write the MAE table (with 95 % segment-bootstrap intervals and the trivial baselines), "
        "the timing table and the figures for the models of one dataset."
    )
    _models_flag(parser)
    parser.add_argument(
        "--out", default="data/reports", help="report folder (default: %(default)s)"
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
        "old champion or the new one.",
    )
    promote.add_argument("ref", metavar="NAME[:VERSION]", help="e.g. lstm_12 or lstm_12:v0003")
    promote.add_argument("--reason", default="", help="why (kept in the alias record)")
    for p in (ls, promote):
        _models_flag(p)


def _models_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(*MODELS_FLAGS, dest="models_dir", metavar="DIR", default=DEFAULT_MODELS,
                        help="model registry (default: %(default)s)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    return dispatch(
        args, {"train": _train, "evaluate": _evaluate, "report": _report, "models": _models}
    )


def _check_store(store: str, verb: str, frames: bool = True) -> None:
    from feature_store.fsio import store_problem
    from feature_store.schema import FRAMES

    problem = store_problem(store, FRAMES.name if frames else None)
    if problem:
        raise UserError(problem)


def config_from_args(args: argparse.Namespace):
    """The TrainingConfig of ``--config`` and the flags; UserError naming a bad field."""
    from drivecast.config import load_config
    from training.config import TrainingConfig
    from training.specs import MODELS

    overrides: dict[str, Any] = {
        k: getattr(args, k)
        for k in (
            "store",
            "models_dir",
            "datasets_dir",
            "recipe",
            "quick",
            "cell",
            "epochs",
            "train_seed",
            "embedding_model",
            "weights",
            "seed",
            "threads",
            "embedding_cache",
            "cam_dropout",
            "report_dir",
        )
    }
    flags = {  # a value that came from a flag is named as the flag
        k: {"models_dir": "--models"}.get(k, "--" + k.replace("_", "-"))
        for k, v in overrides.items()
        if v is not None
    }
    if args.model is not None:
        words = [m.strip() for m in args.model.split(",") if m.strip()]
        if any(w not in ("all", *MODELS) for w in words):  # champion, or a typo to report
            with config_errors(flags):
                models_dir = load_config(TrainingConfig, args.config, overrides).models_dir
            words = list(dict.fromkeys(w if w == "all" else _model_name(models_dir, w)
                                       for w in words))  # fmt: skip
        overrides["models"] = words
        flags["models"] = "--model"
    with config_errors(flags):
        return load_config(TrainingConfig, args.config, overrides)


def _model_name(models_dir: str, word: str) -> str:
    """A ``--model`` word of ``train`` read by the registry's parser: a name, or ``champion``
    (the champion's model); UserError for a version or an alias that is not set."""
    from training.registry import NotRegistered, Registry

    try:
        return Registry(models_dir).model_name(word)
    except (NotRegistered, ValueError) as exc:
        raise UserError(f"--model: {exc}") from None


def _train(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    _check_store(cfg.store, "train")
    from feature_store.store import StoreBusy
    from pipelines.embedding.ids import WeightsUnavailable
    from training.session import TrainingSession
    from training.train import TrainingDiverged

    try:
        session = TrainingSession(cfg)
        session.train_all()
    except TrainingDiverged as exc:
        print(f"drivecast train: {exc}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, WeightsUnavailable, StoreBusy) as exc:
        raise UserError(exc) from None
    if cfg.report_dir:
        from training.registry import Registry
        from training.report import write_report

        print(write_report(Registry(cfg.models_dir), cfg.report_dir, session.dataset.dataset_id))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    _check_store(args.store, "evaluate")
    from training.registry import NotRegistered, Registry
    from training.session import IncompatibleDataset, evaluate_entry
    from training.specs import CNN_ENCODER
    from training.uncertainty import segment_bootstrap

    reg = Registry(args.models_dir)
    try:
        if args.model == "all":
            entries = [reg.latest(n) for n in reg.names() if n != CNN_ENCODER]
            if not entries:
                raise UserError(f"no models in {args.models_dir}: run drivecast train")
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
        raise UserError(exc) from None
    return 0


def _report(args: argparse.Namespace) -> int:
    if args.store is not None:
        _check_store(args.store, "report", frames=False)
    from training.registry import Registry
    from training.report import NoModels, write_report

    try:
        print(write_report(Registry(args.models_dir), args.out, args.dataset, args.store))
    except (NoModels, ValueError, FileNotFoundError) as exc:
        raise UserError(exc) from None
    return 0


def _models(args: argparse.Namespace) -> int:
    from training.registry import CHAMPION, NotRegistered, Registry

    reg = Registry(args.models_dir)
    if args.action == "promote":
        try:
            entry = reg.promote(args.ref, reason=args.reason)
        except (NotRegistered, ValueError) as exc:
            raise UserError(exc) from None
        print(f"{CHAMPION} -> {entry.ref}")
        return 0
    rows = model_rows(reg)
    if not rows:
        print(f"no models in {args.models_dir}: run drivecast train", file=sys.stderr)
        return 0
    print(format_table(MODEL_COLUMNS, rows))
    return 0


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
            quick = meta.get("options", {}).get("quick") if meta.get("kind") != "trivial" else None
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


def format_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """Left-aligned columns two spaces apart, a header line first."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
        for r in [header, *rows]
    ]
    return "\n".join(lines)
