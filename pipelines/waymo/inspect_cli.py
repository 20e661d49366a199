"""``drivecast inspect PATH...``: one line per frame of a tar, tfrecord, directory or glob.

With ``--json`` each line is one JSON object with exactly the keys of ``frame_summary``
(strict JSON: a NaN or infinite number is ``null``). Bad records are reported on stderr, naming
the file and the record index; the other records are still printed, and the exit status is 1.
A path that matches nothing exits with 2.

Only the fields a summary shows are parsed (context, timestamp, pose, labels); the images'
sizes are read off the wire format, so neither JPEGs nor lidar are ever copied out of a record.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from typing import Any

from drivecast.errors import UsageError, line, positive_int
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame, Label
from pipelines.waymo.reader import image_sizes

# Label.Type names without their "TYPE_" prefix: UNKNOWN, VEHICLE, PEDESTRIAN, SIGN, CYCLIST.
LABEL_TYPES: dict[int, str] = {
    v.number: v.name.removeprefix("TYPE_") for v in Label.Type.DESCRIPTOR.values
}

# The fields a summary reads; images are summarised from the record's bytes (image_sizes).
SUMMARY_FIELDS = ("context", "timestamp_micros", "pose", "laser_labels")


def frame_summary(frame: Frame, images: Iterable[tuple[str, int]] | None = None) -> dict[str, Any]:
    """What one frame holds, as plain JSON-ready values.

    Keys: ``segment`` (context name), ``timestamp_micros`` (int, microseconds since the Unix
    epoch), ``images`` (camera name, e.g. "FRONT", to its JPEG's size in bytes), ``laser_labels``
    (count per label type, all five types present, zeros included), ``pose`` (the 16 numbers of
    ``Frame.pose``: the row-major 4x4 vehicle-to-global transform, metres). ``images``: the
    ``image_sizes`` of the frame's record when the frame was parsed without its images.
    """
    if images is None:
        images = [(CameraName.Name.Name(i.name), len(i.image)) for i in frame.images]
    sizes: dict[str, int] = {}
    for name, size in images:
        # A camera should appear once per frame; summing keeps a duplicate visible, not lost.
        sizes[name] = sizes.get(name, 0) + size
    counts = dict.fromkeys(LABEL_TYPES.values(), 0)
    for label in frame.laser_labels:
        counts[LABEL_TYPES[label.type]] += 1
    return {
        "segment": frame.context.name,
        "timestamp_micros": int(frame.timestamp_micros),
        "images": sizes,
        "laser_labels": counts,
        "pose": list(frame.pose.transform),
    }


def to_json(summary: dict[str, Any]) -> str:
    """A summary as one line of strict JSON: NaN and infinities (a corrupt pose) as null."""
    pose = [v if math.isfinite(v) else None for v in summary["pose"]]
    return json.dumps({**summary, "pose": pose}, allow_nan=False)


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


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "path",
        nargs="+",
        metavar="PATH",
        help="a .tar, .tfrecord, directory or glob (local, gs:// or s3://)",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--limit", type=positive_int, metavar="N", help="stop after N frames")


def run(args: argparse.Namespace) -> int:
    from google.protobuf.message import DecodeError

    from pipelines.waymo.reader import read_frames
    from pipelines.waymo.sources import (
        MissingFilesystemError,
        SegmentSource,
        scan_inputs,
        truncation_reason,
    )
    from pipelines.waymo.tfrecord import RecordError

    try:
        listing = scan_inputs(args.path)
    except (FileNotFoundError, MissingFilesystemError, ValueError) as e:
        raise UsageError(e) from None
    sources = listing.sources
    v2 = next((s for s in sources if not isinstance(s, SegmentSource)), None)
    if v2 is not None:  # a perception v2 folder (pipelines/waymo/v2.py)
        raise UsageError(
            f"{v2.path}: perception v2 Parquet components; inspect reads v1 tars and "
            "tfrecords (drivecast etl reads v2, then drivecast sql)"
        )

    bad = 0
    for problem in listing.problems:  # a file that is not a tar, a damaged or cut tar
        bad += 1
        print(line("inspect", f"{problem.source}: {problem.reason}"), file=sys.stderr)
    for source in sources:
        if source.missing_bytes:  # its complete records are still printed below
            bad += 1
            message = f"{source.display}: {truncation_reason(source)}"
            print(line("inspect", message), file=sys.stderr)

    def report(error: Exception) -> None:
        nonlocal bad
        bad += 1
        print(line("inspect", error), file=sys.stderr)

    printed = 0
    for source in sources:
        frames = read_frames(
            source, on_error="skip", report=report, fields=SUMMARY_FIELDS, with_data=True
        )
        for index, frame, record in frames:
            try:
                sizes = image_sizes(record)
            except DecodeError as e:  # the images were not parsed: their bytes are checked here
                report(RecordError(source.display, index, f"undecodable images ({e})", fatal=False))
                continue
            summary = frame_summary(frame, sizes)
            print(to_json(summary) if args.json else format_line(index, summary))
            printed += 1
            if args.limit is not None and printed >= args.limit:
                return 1 if bad else 0
    return 1 if bad else 0
