"""``drivecast inspect PATH...``: one line per frame of a tar, tfrecord, directory or glob.

With ``--json`` each line is one JSON object with exactly the keys of ``frame_summary``.
Bad records are reported on stderr, naming the file and the record index; the other records are
still printed, and the exit status is 1. A path that matches nothing exits with 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame, Label

# Label.Type names without their "TYPE_" prefix: UNKNOWN, VEHICLE, PEDESTRIAN, SIGN, CYCLIST.
LABEL_TYPES: dict[int, str] = {
    v.number: v.name.removeprefix("TYPE_") for v in Label.Type.DESCRIPTOR.values
}


def frame_summary(frame: Frame) -> dict[str, Any]:
    """What one frame holds, as plain JSON-ready values.

    Keys: ``segment`` (context name), ``timestamp_micros`` (int, microseconds since the Unix
    epoch), ``images`` (camera name, e.g. "FRONT", to its JPEG's size in bytes), ``laser_labels``
    (count per label type, all five types present, zeros included), ``pose`` (the 16 numbers of
    ``Frame.pose``: the row-major 4x4 vehicle-to-global transform, metres).
    """
    images: dict[str, int] = {}
    for image in frame.images:
        name = CameraName.Name.Name(image.name)
        # A camera should appear once per frame; summing keeps a duplicate visible, not lost.
        images[name] = images.get(name, 0) + len(image.image)
    counts = dict.fromkeys(LABEL_TYPES.values(), 0)
    for label in frame.laser_labels:
        counts[LABEL_TYPES[label.type]] += 1
    return {
        "segment": frame.context.name,
        "timestamp_micros": int(frame.timestamp_micros),
        "images": images,
        "laser_labels": counts,
        "pose": list(frame.pose.transform),
    }


def format_line(index: int, summary: dict[str, Any]) -> str:
    """A readable, column-aligned line for one frame's summary (``index``: record index)."""
    images = summary["images"]
    jpeg_kb = sum(images.values()) / 1000.0
    labels = " ".join(f"{name[0]}={n:<3d}" for name, n in summary["laser_labels"].items())
    pose = summary["pose"]
    if len(pose) == 16:
        # The translation column of the vehicle-to-global transform: the vehicle's position.
        where = f"xyz=({pose[3]:10.2f},{pose[7]:10.2f},{pose[11]:8.2f})"
    else:
        where = f"pose has {len(pose)} values, not 16"
    return (
        f"{index:5d}  {summary['segment']:<40s}  {summary['timestamp_micros']:>17d}  "
        f"cams={len(images)} jpeg={jpeg_kb:8.1f}KB  {labels}  {where}"
    )


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "path",
        nargs="+",
        metavar="PATH",
        help="a .tar, .tfrecord, directory or glob (local, gs:// or s3://)",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--limit", type=_positive_int, metavar="N", help="stop after N frames")


def run(args: argparse.Namespace) -> int:
    # Beam is imported here, not at module level, so `drivecast --help` stays fast. Without
    # its gcp extra, Beam logs an "apitools not found" warning at import: noise on the stderr
    # that carries this verb's error lines (gs:// paths get their own clear error).
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        from apache_beam.io.filesystems import FileSystems
        from apache_beam.options.pipeline_options import PipelineOptions

        from pipelines.waymo.reader import read_frames
        from pipelines.waymo.sources import MissingFilesystemError, scan_inputs, truncation_reason
    finally:
        root.setLevel(level)

    # Outside a pipeline nobody has given FileSystems options, and the s3:// filesystem
    # refuses to start without them.
    FileSystems.set_options(PipelineOptions([]))
    try:
        listing = scan_inputs(args.path)
    except (FileNotFoundError, MissingFilesystemError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sources = listing.sources

    bad = 0
    for problem in listing.problems:  # a file that is not a tar, a damaged or cut tar
        bad += 1
        print(f"error: {problem.source}: {problem.reason}", file=sys.stderr)
    for source in sources:
        if source.missing_bytes:  # its complete records are still printed below
            bad += 1
            print(f"error: {source.display}: {truncation_reason(source)}", file=sys.stderr)

    def report(error: Exception) -> None:
        nonlocal bad
        bad += 1
        print(f"error: {error}", file=sys.stderr)

    printed = 0
    for source in sources:
        for index, frame in read_frames(source, on_error="skip", report=report):
            summary = frame_summary(frame)
            print(json.dumps(summary) if args.json else format_line(index, summary))
            printed += 1
            if args.limit is not None and printed >= args.limit:
                return 1 if bad else 0
    return 1 if bad else 0
