"""The training verbs: ``drivecast train | evaluate | report | models``.

The dispatcher (drivecast/cli.py) imports this one module for all four verbs and calls
``configure(parser)`` on the verb's subparser; the verb is the subparser's own name (its
``prog`` ends with it), recorded in the parsed arguments for ``run``.
"""

from __future__ import annotations

import argparse
import sys

VERBS = ("train", "evaluate", "report", "models")


def configure(parser: argparse.ArgumentParser) -> None:
    verb = parser.prog.split()[-1]
    if verb not in VERBS:
        raise ValueError(f"training.cli serves {VERBS}, not {verb!r}")
    parser.set_defaults(_verb=verb)
    common = {"store": "data/store", "models_dir": "data/models"}
    if verb in ("train", "evaluate", "report"):
        parser.add_argument("--store", default=common["store"], help="feature store folder")
    if verb != "models":
        parser.add_argument("--models-dir", default=common["models_dir"], help="model registry")
    if verb == "train":
        from training.jobs import MODELS

        parser.add_argument("--recipe", default="corrected", choices=["corrected", "paper"])
        parser.add_argument("--model", default="all", help=f"all or one of {', '.join(MODELS)}")
        parser.add_argument("--quick", action="store_true", help="few epochs, small models")
        parser.add_argument("--cell", default="lstm", choices=["lstm", "gru"])
        parser.add_argument("--epochs", type=int, default=None, help="maximum epochs")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
        parser.add_argument("--datasets-dir", default=None, help="default <store>/datasets")
        parser.add_argument(
            "--no-embedding-cache", action="store_true",
            help="recompute embeddings from the images per batch (benchmarks only)",
        )  # fmt: skip
        parser.add_argument(
            "--resnet", default="resnet18", choices=["resnet18", "resnet50", "resnet152"],
            help="the ResNet the trainer runs on previews when the store lacks ETL vectors",
        )  # fmt: skip
        parser.add_argument("--resnet-weights", default="random", help="imagenet|random|PATH")
        parser.add_argument(
            "--cam-dropout", type=float, default=None,
            help="dropout on the camera models' embeddings (default 0.6, chosen on validation)",
        )  # fmt: skip
        parser.add_argument("--report-dir", default=None, help="also write the report here")
    if verb == "evaluate":
        parser.add_argument("--model", default="all", help="all or a registered model name")
    if verb == "report":
        parser.add_argument("--out", default="data/reports", help="report folder")
    if verb == "models":
        sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
        ls = sub.add_parser(
            "list", help="every registered version: created, dataset, quick, test MAE, alias",
            description="List every registered model version, oldest first per model: "
            "creation time, dataset id, whether it was a --quick smoke run, its test MAE, and "
            "the word champion beside the version the champion alias names.",
        )  # fmt: skip
        promote = sub.add_parser(
            "promote", help="point the champion alias at NAME[:VERSION] (atomically)",
            description="Point the champion alias at a registered version (NAME alone: its "
            "newest). The alias file is replaced atomically, so a server following it sees the "
            "old champion or the new one.",
        )  # fmt: skip
        promote.add_argument("ref", metavar="NAME[:VERSION]", help="e.g. lstm_12 or lstm_12:v0003")
        promote.add_argument("--reason", default="", help="why (kept in the alias record)")
        for p in (ls, promote):
            p.add_argument("--models-dir", default=common["models_dir"],
                           help="model registry (default: %(default)s)")  # fmt: skip
        return


def run(args: argparse.Namespace) -> int:
    return {"train": _train, "evaluate": _evaluate, "report": _report, "models": _models}[
        args._verb
    ](args)


def _train(args: argparse.Namespace) -> int:
    from training.jobs import MODELS, Options, Session

    names = MODELS if args.model == "all" else (args.model,)
    unknown = [n for n in names if n not in MODELS]
    if unknown:
        raise SystemExit(f"unknown model {unknown[0]!r}; one of all, {', '.join(MODELS)}")
    opts = Options(
        store=args.store, recipe=args.recipe, models_dir=args.models_dir,
        datasets_dir=args.datasets_dir, quick=args.quick, cell=args.cell, seed=args.seed,
        epochs=args.epochs, embedding_cache=not args.no_embedding_cache, resnet=args.resnet,
        resnet_weights=args.resnet_weights, threads=args.threads,
        **({} if args.cam_dropout is None else {"cam_dropout": args.cam_dropout}),
    )  # fmt: skip
    session = Session(opts)
    for name in names:
        session.train(name)
    if args.report_dir:
        from training.registry import Registry
        from training.report import write_report

        print(write_report(Registry(args.models_dir), args.report_dir))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from training.jobs import evaluate_entry
    from training.registry import Registry

    reg = Registry(args.models_dir)
    names = [n for n in reg.names() if n != "cnn_encoder"] if args.model == "all" else [args.model]
    for name in names:
        entry = reg.latest(name)
        if entry is None:
            raise SystemExit(f"no registered model {name!r} under {args.models_dir}")
        m = evaluate_entry(entry, args.store)
        print(
            f"{name} {entry.version}: MAE x {m['mae_x']:.4f} y {m['mae_y']:.4f} "
            f"RMSE x {m['rmse_x']:.4f} y {m['rmse_y']:.4f} ({m['n_windows']} windows)"
        )
    return 0


def _report(args: argparse.Namespace) -> int:
    from training.registry import Registry
    from training.report import write_report

    print(write_report(Registry(args.models_dir), args.out))
    return 0


def _models(args: argparse.Namespace) -> int:
    from training.registry import CHAMPION, NotRegistered, Registry

    reg = Registry(args.models_dir)
    if args.action == "promote":
        try:
            entry = reg.promote(args.ref, reason=args.reason)
        except (NotRegistered, ValueError) as exc:
            print(f"drivecast models promote: {exc}", file=sys.stderr)
            return 2
        print(f"{CHAMPION} -> {entry.ref}")
        return 0
    rows = model_rows(reg)
    if not rows:
        print(f"no models in {args.models_dir}: run drivecast train", file=sys.stderr)
        return 0
    print(format_table(MODEL_COLUMNS, rows))
    return 0


MODEL_COLUMNS = ("MODEL", "VERSION", "CREATED", "DATASET", "QUICK", "TEST MAE X", "TEST MAE Y",
                 "ALIAS")  # fmt: skip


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
            maes = [f"{m[k]:.4f}" if isinstance(m.get(k), float) else "-"
                    for k in ("mae_x", "mae_y")]  # fmt: skip
            quick = meta.get("options", {}).get("quick")
            rows.append((name, e.version, meta.get("created_at", "-"), meta.get("dataset_id", "-"),
                         {True: "yes", False: "no"}.get(quick, "-"), *maes,
                         ",".join(aliases.get((name, e.version), [])) or "-"))  # fmt: skip
    return rows


def format_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """Left-aligned columns two spaces apart, a header line first."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in [header, *rows]]  # fmt: skip
    return "\n".join(lines)
