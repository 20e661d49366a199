"""The training verbs: ``drivecast train | evaluate | report | models``.

The dispatcher (drivecast/cli.py) imports this one module for all four verbs and calls
``configure(parser)`` on the verb's subparser; the verb is the subparser's own name (its
``prog`` ends with it), recorded in the parsed arguments for ``run``.
"""

from __future__ import annotations

import argparse

VERBS = ("train", "evaluate", "report", "models")


def configure(parser: argparse.ArgumentParser) -> None:
    verb = parser.prog.split()[-1]
    if verb not in VERBS:
        raise ValueError(f"training.cli serves {VERBS}, not {verb!r}")
    parser.set_defaults(_verb=verb)
    common = {"store": "data/store", "models_dir": "data/models"}
    if verb in ("train", "evaluate", "report"):
        parser.add_argument("--store", default=common["store"], help="feature store folder")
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
        parser.add_argument("action", choices=["list"], help="list registered models")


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
    from training.registry import Registry

    reg = Registry(args.models_dir)
    for name in reg.names():
        for e in reg.versions(name):
            meta = e.meta()
            m = {}
            try:
                m = e.metrics()
            except FileNotFoundError:
                pass
            mae = f"MAE x {m['mae_x']:.4f} y {m['mae_y']:.4f}" if "mae_x" in m else ""
            print(f"{name}\t{e.version}\t{meta.get('dataset_id', '')}\t{mae}")
    if not reg.names():
        print(f"no models registered under {args.models_dir} (drivecast train --model all)")
    return 0
