"""``drivecast etl``: run the Beam ETL from Waymo segment files into the feature store.

Arguments after ``--`` go to Beam's pipeline options,
e.g. ``-- --runner=DirectRunner --direct_running_mode=multi_processing --direct_num_workers=2``
or ``--runner=PortableRunner --job_endpoint=localhost:8099`` for Flink.
"""

from __future__ import annotations

import argparse
import sys

from drivecast.config import ETLConfig, load_config


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", nargs="+", required=True, help="tars, tfrecords, dirs, globs")
    parser.add_argument("--store", default=None, help="feature store directory (data/store)")
    parser.add_argument("--config", default=None, help="YAML file of ETL settings")
    parser.add_argument("--cameras", choices=["FRONT", "all", "none"], default=None)
    parser.add_argument(
        "--embedding-model", choices=["resnet152", "resnet50", "resnet18"], default=None
    )
    parser.add_argument(
        "--weights",
        default=None,
        help="imagenet (torchvision's pretrained), random (seeded, labelled) or a state-dict PATH",
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of --weights random")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--tolerance", type=float, default=None, help="front-car tolerance (m)")
    parser.add_argument("--preview-width", type=int, default=None)
    parser.add_argument(
        "--no-previews",
        dest="previews",
        action="store_false",
        default=None,
        help="previews only of the embedded cameras (with --cameras none: no image work)",
    )
    parser.add_argument("--split", default=None, help="split when the file name does not say")
    parser.add_argument("--strict", action="store_true", default=None, help="dead letters fail")
    parser.add_argument("--force", action="store_true", default=None, help="redo done segments")
    parser.add_argument("beam_args", nargs=argparse.REMAINDER, help="-- then Beam options")


def config_from_args(args: argparse.Namespace) -> ETLConfig:
    beam_args = [a for a in (args.beam_args or []) if a != "--"]
    overrides = {
        "input": args.input,
        "store": args.store,
        "cameras": args.cameras,
        "embedding_model": args.embedding_model,
        "weights": args.weights,
        "seed": args.seed,
        "batch_size": args.batch_size,
        "tolerance_m": args.tolerance,
        "preview_width": args.preview_width,
        "previews": args.previews,
        "split": args.split,
        "strict": args.strict,
        "force": args.force,
        "beam_args": beam_args or None,
    }
    return load_config(ETLConfig, args.config, overrides)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from pipelines import etl
    from pipelines.embedding.ids import WeightsUnavailable
    from pipelines.waymo.sources import MissingFilesystemError

    try:
        cfg = config_from_args(args)
    except ValidationError as exc:
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"])
            print(f"drivecast etl: {field}: {err['msg']} (got {err['input']!r})", file=sys.stderr)
        return 2
    if cfg.weights == "random" and cfg.cameras != "none":
        print(
            f"[drivecast etl] embeddings use RANDOM {cfg.embedding_model} weights (seed "
            f"{cfg.seed}): labelled in the model id, never mixed with pretrained vectors",
            file=sys.stderr,
        )
    errors = (WeightsUnavailable, MissingFilesystemError, etl.StoreBusy, FileNotFoundError)
    try:
        summary = etl.run(cfg)
    except (*errors, ValueError) as exc:
        print(f"drivecast etl: {exc}", file=sys.stderr)
        return 2
    etl.print_summary(summary, cfg)
    # --strict judges this run: letters of segments and images it processed, not older ones.
    dead = summary.counters.get("dead_letters", 0) + summary.counters.get("images_failed", 0)
    return 1 if cfg.strict and dead else 0
