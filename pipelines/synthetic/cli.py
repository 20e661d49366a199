"""``drivecast synth``: write a synthetic Waymo-format world (tars + ground-truth sidecars)."""

from __future__ import annotations

import argparse
import sys

from drivecast.errors import UsageError, positive_int
from feature_store.fsio import local_output_arg


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, type=local_output_arg, help="directory to write into"
    )
    parser.add_argument("--tars", type=positive_int, default=1, help="tars per split (default 1)")
    parser.add_argument(
        "--segments-per-tar", type=positive_int, default=2, help="segments in each tar (default 2)"
    )
    parser.add_argument(
        "--frames", type=positive_int, default=199, help="frames per segment at 10 Hz (default 199)"
    )
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument(
        "--image-width",
        type=positive_int,
        default=480,
        help="rendered width in pixels (default 480)",
    )
    parser.add_argument(
        "--cameras",
        choices=("all", "FRONT"),
        default="all",
        help="render all five cameras or only FRONT (default all)",
    )
    parser.add_argument(
        "--format", choices=("v1", "womd"), default="v1",
        help="v1: perception tars of Frames (default); womd: motion dataset shards of "
        "Scenario records, the same drives and truth, no images",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from pipelines.synthetic.writer import TRUTH_DIR, write_world

    def progress(line: str) -> None:
        print(f"synth: {line}", file=sys.stderr, flush=True)

    try:
        paths = write_world(
            args.out,
            tars=args.tars,
            segments_per_tar=args.segments_per_tar,
            frames=args.frames,
            seed=args.seed,
            image_width=args.image_width,
            cameras=args.cameras,
            progress=progress,
            layout=args.format,
        )
    except OSError as exc:  # an unwritable --out: one line, not a traceback
        where = exc.filename or args.out
        raise UsageError(f"cannot write {where}: {exc.strerror or exc}") from None
    n_tars = sum(p.parent.name != TRUTH_DIR for p in paths)
    n_segments = len(paths) - n_tars
    if args.format == "womd":
        kind, what = "motion shards", "Scenario records, no images"
    else:
        kind, what = "tars", f"{args.cameras} cameras, {args.image_width} px wide"
    print(
        f"wrote {n_tars} {kind} ({args.tars} training, {args.tars} validation), "
        f"{n_segments} segments of {args.frames} frames ({what}) to {args.out}, truth "
        f"sidecars in {args.out}/{TRUTH_DIR}"
    )
    return 0
