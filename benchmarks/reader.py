"""Reading real-size Waymo records: drivecast's readers against a bare loop, same run.

Input: one segment file of ``--frames`` schema-valid real-size records (default 60 x ~4.9 MB:
five 300 KB JPEG-sized images with velocities, lidar as five ``Laser`` -> ``RangeImage``
``range_image_compressed`` fields, 50 labels), written once under ``--cache`` as a plain
``.tfrecord`` and as the member of a ``.tar``, and removed at the end (``--keep`` keeps them).

Legs, frames/s, each a full pass over the file, the same fields touched after parsing
(context name, timestamp, pose, each image's camera and velocity, each label's type and box):

- ``bare loop``: ``open``, ``struct``, ``crc32c`` of both CRCs, ``ParseFromString`` with
  Waymo's schema (lidar included: pipelines/waymo/lidar_schema.py), the baseline;
- ``etl read``: ``read_frames(fields=SEGMENT_FIELDS)``, the ETL's read path;
- ``etl read, tar member``: the same from the tar (target: within 5 % of the file);
- ``inspect --json``: the whole ``drivecast inspect --json FILE > /dev/null`` in a fresh
  interpreter, start-up included; its start-up alone is ``inspect`` on a 1-frame file (and on
  a tar of one 1-frame member), beside ``python -c pass`` (the interpreter's own start, which
  no CLI can beat);
- ``tf.data``: Waymo's tutorial path (``TFRecordDataset`` + ``ParseFromString``) when
  TensorFlow is importable, else reported as skipped.

Repetitions alternate the legs' order. Rates are medians over repetitions; a ratio is the
median of the per-repetition ratios (two legs of one repetition run seconds apart, so load that
comes and goes on a shared machine hits both alike).

    .venv/bin/python benchmarks/reader.py               # 60 frames, 7 repetitions
    .venv/bin/python benchmarks/reader.py --quick       # 8 frames, 3 repetitions
    .venv/bin/python benchmarks/reader.py --startup-only --repeats 15  # start-up legs alone
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import statistics
import struct
import subprocess
import sys
import tarfile
import time
from collections.abc import Iterator
from pathlib import Path

import crc32c

DEFAULT_CACHE = "data/bench"
IMAGE_BYTES = 300_000
RECORD_BYTES = 4_900_000
LABELS = 50
CAMERAS = (1, 2, 3, 4, 5)
SEGMENT = "12345678901234567890_1000_000_1020_000"
STARTUP_LEGS = ("inspect start-up", "inspect start-up, tar", "python -c pass")


def build_record(
    i: int, pool: bytes, image_bytes: int = IMAGE_BYTES, record_bytes: int = RECORD_BYTES
) -> bytes:
    """One Frame (valid under Waymo's schema) of about ``record_bytes``, its images of
    ``image_bytes``, its bulk bytes sliced from ``pool``."""
    from pipelines.waymo.lidar_schema import LASER_NAMES, laser_field
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame

    rng = random.Random(i)
    frame = Frame()
    frame.context.name = SEGMENT
    frame.context.stats.time_of_day = "Day"
    frame.timestamp_micros = 1_550_083_467_346_370 + 100_000 * i
    frame.pose.transform.extend([1, 0, 0, 10.0 + i, 0, 1, 0, 2.0, 0, 0, 1, 0.5, 0, 0, 0, 1])
    for k, camera in enumerate(CAMERAS):
        image = frame.images.add()
        image.name = camera
        start = (i * 7919 + k * 104729) % (len(pool) - image_bytes)
        image.image = b"\xff\xd8" + pool[start : start + image_bytes - 2]
        image.velocity.v_x, image.velocity.v_y, image.velocity.w_z = 10.0, 0.1, 0.01
        image.pose_timestamp = frame.timestamp_micros / 1e6
    for k in range(LABELS):
        label = frame.laser_labels.add()
        label.id = f"object-{k}"
        label.type = 1 + k % 4
        label.box.center_x, label.box.center_y = rng.uniform(-50, 50), rng.uniform(-50, 50)
        label.box.length, label.box.width, label.box.height = 4.5, 1.9, 1.6
        label.metadata.speed_x = rng.uniform(0, 20)
        label.num_lidar_points_in_box = rng.randrange(1000)
    head = frame.SerializeToString()
    per_laser = max(0, record_bytes - len(head)) // len(LASER_NAMES)
    lasers = []
    for k, name in enumerate(LASER_NAMES):
        start = (i * 15485863 + k * 32452843) % (len(pool) - per_laser)
        lasers.append(laser_field(name, pool[start : start + per_laser]))
    return head + b"".join(lasers)


def _write_tar(tar_path: Path, member: str, path: Path) -> None:
    """A tar holding ``path`` as ``member``, written with large writes."""
    info = tarfile.TarInfo(member)
    info.size = path.stat().st_size
    with open(tar_path, "wb") as out, open(path, "rb") as f:
        out.write(info.tobuf(format=tarfile.GNU_FORMAT))
        shutil.copyfileobj(f, out, 64 << 20)
        out.write(b"\0" * ((-info.size) % tarfile.BLOCKSIZE + 2 * tarfile.BLOCKSIZE))


def write_tiny(folder: Path, pool: bytes) -> tuple[Path, Path]:
    """(a 1-frame file, a tar holding it) under ``folder``: the start-up legs' inputs."""
    from pipelines.waymo.tfrecord import encode_record

    folder.mkdir(parents=True, exist_ok=True)
    tiny, tiny_tar = folder / "tiny.tfrecord", folder / "tiny.tar"
    tiny.write_bytes(encode_record(build_record(0, pool, image_bytes=1000, record_bytes=0)))
    _write_tar(tiny_tar, f"segment-{SEGMENT}_with_camera_labels.tfrecord", tiny)
    return tiny, tiny_tar


def write_inputs(folder: Path, frames: int) -> tuple[Path, Path, Path, Path]:
    """(segment file, tar holding it, a 1-frame file, a tar of that) under ``folder``."""
    from pipelines.waymo.tfrecord import encode_record

    folder.mkdir(parents=True, exist_ok=True)
    member = f"segment-{SEGMENT}_with_camera_labels.tfrecord"
    path, tar_path = folder / member, folder / "training_0000.tar"
    pool = random.Random(0).randbytes(8_000_000)
    with open(path, "wb") as f:
        for i in range(frames):
            f.write(encode_record(build_record(i, pool)))
    # The tar is written with large writes, as the segment file is: the page cache keeps a
    # file written in 16 KB pieces (tarfile's copy buffer) in small folios, which read back
    # ~20-40 % slower whoever reads them, and that would be measured instead of the reader.
    _write_tar(tar_path, member, path)
    return (path, tar_path, *write_tiny(folder, pool))


def touch(frame) -> int:
    """Read the fields the ETL reads after parsing; returns a count so nothing is optimised out."""
    n = len(frame.context.name) + (frame.timestamp_micros & 1) + len(frame.pose.transform)
    for image in frame.images:
        n += image.name + int(image.velocity.v_x)
    for label in frame.laser_labels:
        n += label.type + int(label.box.center_x)
    return n


def _masked(crc: int) -> int:
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def bare_records(path: Path) -> Iterator[bytes]:
    """The records of a TFRecord file, read the bare way every reader benchmark's baseline
    reads them (womd_read.py too): open, struct, crc32c of both CRCs."""
    with open(path, "rb") as f:
        while header := f.read(12):
            (length,) = struct.unpack("<Q", header[:8])
            if _masked(crc32c.crc32c(header[:8])) != struct.unpack("<I", header[8:])[0]:
                raise ValueError("length CRC")
            data = f.read(length)
            (data_crc,) = struct.unpack("<I", f.read(4))
            if _masked(crc32c.crc32c(data)) != data_crc:
                raise ValueError("data CRC")
            yield data


def bare_loop(path: Path) -> int:
    """bare_records, ParseFromString with Waymo's schema, touch."""
    from pipelines.waymo.lidar_schema import waymo_frame_class

    frame_class = waymo_frame_class()
    frames = 0
    for data in bare_records(path):
        frame = frame_class()
        frame.ParseFromString(data)
        touch(frame)
        frames += 1
    return frames


def etl_read(source) -> int:
    from pipelines.segment_columns import SEGMENT_FIELDS
    from pipelines.waymo.reader import read_frames

    frames = 0
    for _, frame in read_frames(source, fields=SEGMENT_FIELDS):
        touch(frame)
        frames += 1
    return frames


def tf_data(path: Path) -> int:
    import tensorflow as tf

    from pipelines.waymo.lidar_schema import waymo_frame_class

    frame_class = waymo_frame_class()
    frames = 0
    for record in tf.data.TFRecordDataset(str(path), compression_type=""):
        frame = frame_class()
        frame.ParseFromString(bytearray(record.numpy()))
        touch(frame)
        frames += 1
    return frames


def inspect_cli(path: Path) -> float:
    """Wall seconds of ``drivecast inspect --json PATH`` in a fresh interpreter."""
    cmd = [sys.executable, "-m", "drivecast", "inspect", "--json", str(path)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def interpreter_start() -> float:
    """Wall seconds of ``python -c pass``: the floor under any CLI's start-up on this machine."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return time.perf_counter() - t0


def _timed(fn, *args) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = fn(*args)
    return time.perf_counter() - t0, n


def _alternate(legs: dict, repeats: int, frames: int) -> dict[str, list[float]]:
    """Each leg once to warm the page cache and the imports, then ``repeats`` repetitions in
    alternating order; seconds per leg per repetition. A leg returns (seconds, frames read)."""
    for fn in legs.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in legs}
    names = list(legs)
    for rep in range(repeats):
        for name in names if rep % 2 == 0 else names[::-1]:
            seconds, n = legs[name]()
            want = 1 if name in STARTUP_LEGS else frames
            if n != want:
                raise SystemExit(f"{name} read {n} frames, not {want}")
            times[name].append(seconds)
    return times


def _startup_legs(tiny: Path, tiny_tar: Path) -> dict:
    return {
        "inspect start-up": lambda: (inspect_cli(tiny), 1),
        "inspect start-up, tar": lambda: (inspect_cli(tiny_tar), 1),
        "python -c pass": lambda: (interpreter_start(), 1),
    }


def _print_startup(med: dict[str, float], steady: str) -> None:
    print(
        f"  inspect start-up (1 small frame, whole CLI) {med['inspect start-up']:.3f} s, from a "
        f"tar {med['inspect start-up, tar']:.3f} s (target < 0.3; python -c pass "
        f"{med['python -c pass']:.3f} s){steady}"
    )


def _print_runs(times: dict[str, list[float]]) -> None:
    print(
        "  all runs (s): "
        + " | ".join(f"{k} " + " ".join(f"{x:.3f}" for x in v) for k, v in times.items())
    )
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE, help="where the input is written")
    p.add_argument("--frames", type=int, default=60, help="records in the segment file")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--keep", action="store_true", help="keep the input files")
    p.add_argument("--quick", action="store_true", help="smoke run: 8 frames, 3 repetitions")
    p.add_argument(
        "--startup-only",
        action="store_true",
        help="only the start-up legs (inspect on 1-frame inputs, python -c pass): no big file",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats = 8, 3

    folder = Path(args.cache) / "reader"
    if args.startup_only:
        try:
            legs = _startup_legs(*write_tiny(folder, random.Random(0).randbytes(100_000)))
            times = _alternate(legs, args.repeats, 1)
        finally:
            if not args.keep:
                shutil.rmtree(folder, ignore_errors=True)
        print(
            f"start-up only | median of {args.repeats} alternating runs | load average "
            f"{os.getloadavg()[0]:.2f}"
        )
        _print_startup({k: statistics.median(v) for k, v in times.items()}, "")
        _print_runs(times)
        return 0

    from pipelines.waymo.sources import list_sources

    try:
        import tensorflow  # noqa: F401

        have_tf = True
    except ImportError:
        have_tf = False

    print(
        f"writing {args.frames} records of ~{RECORD_BYTES / 1e6:.1f} MB to {folder} ...",
        file=sys.stderr,
    )
    path, tar_path, tiny, tiny_tar = write_inputs(folder, args.frames)
    try:
        file_source = list_sources(str(path))[0]
        (tar_source,) = list_sources(str(tar_path))
        legs = {
            "bare loop": lambda: _timed(bare_loop, path),
            "etl read": lambda: _timed(etl_read, file_source),
            "etl read, tar member": lambda: _timed(etl_read, tar_source),
            "inspect --json (CLI)": lambda: (inspect_cli(path), args.frames),
            **_startup_legs(tiny, tiny_tar),
        }
        if have_tf:
            legs["tf.data"] = lambda: _timed(tf_data, path)
        times = _alternate(legs, args.repeats, args.frames)
        size = os.path.getsize(path)
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)

    med = {k: statistics.median(v) for k, v in times.items()}
    fps = {k: args.frames / v for k, v in med.items() if k not in STARTUP_LEGS}
    print(
        f"{args.frames} records of {size / args.frames / 1e6:.2f} MB | median of {args.repeats} "
        f"alternating runs | load average {os.getloadavg()[0]:.2f}"
    )

    def ratio(leg: str, base: str) -> float:
        """Median over repetitions of base's time / leg's time (leg's speed relative to base)."""
        return statistics.median(b / x for x, b in zip(times[leg], times[base], strict=True))

    for name, rate in fps.items():
        vs_tf = f"  {ratio(name, 'tf.data'):5.2f}x tf.data" if "tf.data" in times else ""
        print(f"  {name:24s} {rate:8.1f} frames/s  {ratio(name, 'bare loop'):5.2f}x bare{vs_tf}")
    if not have_tf:
        print("  tf.data                  skipped: TensorFlow is not importable here")
    work = med["inspect --json (CLI)"] - med["inspect start-up"]
    steady = (
        f"inspect without it {args.frames / work:.1f} frames/s, "
        f"{args.frames / work / fps['bare loop']:.2f}x bare"
        if work > 0
        else "the file is too small to tell inspect's reading from its start-up"
    )
    _print_startup(med, f"; {steady}")
    print(
        f"  tar member / plain file: {ratio('etl read, tar member', 'etl read'):.3f} "
        "(target within 5 %)"
    )
    _print_runs(times)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
