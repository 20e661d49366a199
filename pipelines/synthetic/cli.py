"""``drivecast synth``: write a synthetic Waymo-format world (tars + ground-truth sidecars;
``--format womd``: motion dataset shards of Scenarios; ``--format v2``: perception v2 Parquet
components instead of tars)."""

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
        "--workers",
        type=positive_int,
        default=1,
        help="processes writing tars side by side; the same files either way (default 1)",
    )
    parser.add_argument(
        "--format",
        choices=FORMATS,
        default="v1",
        help="v1: tars of segment tfrecords (default); womd: motion dataset shards of Scenario "
        "records, the same drives and truth, no images; v2: perception v2 Parquet components "
        "under OUT/<split>/<component>/",
    )


# Layouts synth writes: name -> (module, function, keyword arguments), each function with
# write_world's arguments.
FORMATS = {
    "v1": ("pipelines.synthetic.writer", "write_world", {}),
    "womd": ("pipelines.synthetic.writer", "write_world", {"layout": "womd"}),
    "v2": ("pipelines.synthetic.v2_writer", "write_world_v2", {}),
}


def run(args: argparse.Namespace) -> int:
    import importlib

    from pipelines.synthetic.writer import TRUTH_DIR

    fmt = getattr(args, "format", "v1")
    module, function, layout = FORMATS[fmt]
    write_world = getattr(importlib.import_module(module), function)

    if fmt == "v2" and args.workers > 1:
        raise UsageError("--workers applies to --format v1 and womd (v2 is written in one process)")
    workers = {} if fmt == "v2" else {"workers": args.workers}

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
            **layout,
            **workers,
        )
    except OSError as exc:  # an unwritable --out: one line, not a traceback
        where = exc.filename or args.out
        raise UsageError(f"cannot write {where}: {exc.strerror or exc}") from None
    if fmt == "v2":
        n_segments = len({p.stem for p in paths if p.parent.name != TRUTH_DIR})
        print(
            f"wrote {n_segments} segments of {args.frames} frames as v2 components "
            f"({args.cameras} cameras, {args.image_width} px wide) to {args.out}/training and "
            f"{args.out}/validation, truth sidecars in {args.out}/{TRUTH_DIR}"
        )
        return 0
    n_tars = sum(p.parent.name != TRUTH_DIR for p in paths)
    n_segments = len(paths) - n_tars
    if fmt == "womd":
        kind, what = "motion shards", "Scenario records, no images"
    else:
        kind, what = "tars", f"{args.cameras} cameras, {args.image_width} px wide"
    print(
        f"wrote {n_tars} {kind} ({args.tars} training, {args.tars} validation), "
        f"{n_segments} segments of {args.frames} frames ({what}) to {args.out}, truth "
        f"sidecars in {args.out}/{TRUTH_DIR}"
    )
    return 0
