"""Throughput of the ETL without embeddings against a plain read + CRC + parse loop, same run.

Baseline: for every segment (``list_sources`` → ``SegmentSource.open``), ``iter_records`` with
both CRC-32C checks, then ``Frame.FromString`` on each record: the least any reader of these
files must do. The ETL legs run ``etl.run`` into a fresh store, in this process (FnApiRunner,
Beam's in-process default) unless said:

- ``etl``: ``cameras="none", previews=False``, the headline: read, parse, time order, every
  feature, Parquet writes, ledger; no image is decoded (this is what "without embeddings"
  leaves once the image work, which scales with JPEG decoding rather than with records, is
  switched off);
- ``etl+previews``: ``cameras="none"`` with the default previews (every image decoded at a
  reduced size, resized and re-encoded);
- ``etl 2 workers``: the headline on the multi-process DirectRunner with 2 workers (the loop
  uses one core);
- ``stage``: ``process_segment`` in a plain loop, no Beam (Beam's own share).

Repetitions alternate the legs so that load from other processes hits all alike; medians are
reported. Start-up is reported separately: a cold ``drivecast etl`` on a 1-segment input in a
subprocess, and the fixed cost of an in-process run (a 1-segment run less one segment at the
steady rate).

Two kinds of input, both synthetic worlds cached under ``--cache`` (default data/bench):

- default: 104 segments x 199 frames (20,696), FRONT only, 160-px images: ~6 KB records, the
  worst case for any per-frame work, since the loop spends ~13 us on a record;
- ``--real-size``: records padded to the size of real ones (a real segment file is ~1 GB for
  ~199 frames, ~5 MB a record): five cameras rendered at 1920 px, each image carrying filler in
  an unused field up to ``--image-kb`` (real JPEGs are 200-400 KB; the ETL parses images, so
  their bytes must be there), and the rest of ``--record-mb`` as five ``lasers`` fields
  (Frame field 5), each a ``Laser`` whose ``ri_return1`` is a ``RangeImage`` holding
  incompressible ``range_image_compressed`` bytes, as zlib-compressed range images are: valid
  records under Waymo's own schema (pipelines/waymo/lidar_schema.py). The loop parses them;
  the ETL, like a reader of real files, cuts them before parsing. Labels are topped up to
  ``--labels`` a frame (real frames have ~50, the synthetic ~16) with copies of the frame's
  own moved 25 m or more to the side, so the per-label work is a real frame's too. Disk bounds
  this one (12 segments, 2,388 frames, ~12 GB).

    .venv/bin/python benchmarks/etl.py                 # 20,696 small frames, 3 repeats
    .venv/bin/python benchmarks/etl.py --real-size     # 2,388 frames of ~5 MB
    .venv/bin/python benchmarks/etl.py --quick         # 4 segments x 50 frames, 1 repeat
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

DEFAULT_CACHE = "data/bench"
MULTI = ["--runner=DirectRunner", "--direct_running_mode=multi_processing",
         "--direct_num_workers=2"]  # fmt: skip


def world_dir(
    cache: str,
    tars: int,
    segments_per_tar: int,
    frames: int,
    width: int,
    cameras: str = "FRONT",
    seed: int = 0,
) -> Path:
    """The cached synthetic world for these arguments, written on first use (``.done`` marks
    a complete one). Segments: 2 splits x ``tars`` x ``segments_per_tar``."""
    from pipelines.synthetic.writer import write_world

    name = f"world-{cameras}-w{width}-t{tars}x{segments_per_tar}-f{frames}-s{seed}"
    out = Path(cache) / name
    done = out / ".done"
    if done.exists():
        return out
    shutil.rmtree(out, ignore_errors=True)
    n = 2 * tars * segments_per_tar
    print(f"generating {out} ({n} segments x {frames} frames, once) ...", file=sys.stderr)
    t0 = time.perf_counter()
    write_world(
        out,
        tars=tars,
        segments_per_tar=segments_per_tar,
        frames=frames,
        seed=seed,
        image_width=width,
        cameras=cameras,
    )
    done.write_text(json.dumps({"seconds": round(time.perf_counter() - t0, 1)}))
    return out


IMAGE_FILLER_FIELD = 1000  # unused by CameraImage: kept by the parser as an unknown field


def pad_record(
    data: bytes, image_bytes: int, record_bytes: int, noise: bytes, labels: int = 0
) -> bytes:
    """``data`` (a serialized Frame) grown to about ``record_bytes``: labels topped up to
    ``labels`` with copies of the frame's own moved 25 m or more to either side (new ids, so
    out of any corridor), each camera image padded to ``image_bytes`` with filler in an unused
    field, the rest as five ``lasers`` fields (field 5: a Laser with its name and a RangeImage
    ``ri_return1`` whose ``range_image_compressed`` bytes are taken from ``noise``)."""
    from pipelines.waymo.lidar_schema import LASER_NAMES, laser_field, length_delimited
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame

    frame = Frame.FromString(data)
    originals = list(frame.laser_labels)
    for k in range(max(0, labels - len(originals)) if originals else 0):
        copy = frame.laser_labels.add()
        copy.CopyFrom(originals[k % len(originals)])
        copy.id = f"{copy.id}-copy{k}"
        copy.box.center_y += (25.0 + 2.0 * (k // len(originals))) * (1 if k % 2 else -1)
    images = []
    for image in frame.images:
        raw = image.SerializeToString()
        fill = max(0, image_bytes - len(raw))
        images.append(length_delimited(4, raw + length_delimited(IMAGE_FILLER_FIELD, noise[:fill])))
    frame.ClearField("images")
    head = frame.SerializeToString() + b"".join(images)
    per_laser = max(0, record_bytes - len(head)) // len(LASER_NAMES)
    lasers = b"".join(
        laser_field(name, noise[k * 7919 : k * 7919 + per_laser])
        for k, name in enumerate(LASER_NAMES)
    )
    return head + lasers


def real_size_world(cache: str, world: Path, image_kb: int, record_mb: float, labels: int) -> Path:
    """``world`` with every record padded by ``pad_record`` (cached; tars rewritten)."""
    from pipelines.waymo.sources import list_sources
    from pipelines.waymo.tfrecord import encode_record, iter_records

    # "-ri": lidar padded as RangeImage messages (earlier caches held raw bytes there).
    out = Path(cache) / f"{world.name}-pad{image_kb}k-{record_mb:g}mb-{labels}labels-ri"
    if (out / ".done").exists():
        return out
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    print(f"padding {world} to real-size records into {out} (once) ...", file=sys.stderr)
    record_bytes = int(record_mb * 1e6)
    noise = os.urandom(record_bytes + 8 * 7919)
    for tar_path in sorted(world.glob("*.tar")):
        tmp = out / (tar_path.name + ".partial")
        with tarfile.open(tmp, "w") as tar:
            for src in list_sources(str(tar_path)):
                member = out / "member.partial"
                with src.open() as stream, open(member, "wb") as sink:
                    for data in iter_records(stream, src.display, verify=True):
                        padded = pad_record(data, image_kb * 1000, record_bytes, noise, labels)
                        sink.write(encode_record(padded))
                tar.add(member, arcname=src.member)
                member.unlink()
        os.replace(tmp, out / tar_path.name)
    (out / ".done").write_text("{}")
    return out


def one_segment_file(world: Path) -> Path:
    """The first segment of ``world`` as a plain .tfrecord file (a 1-segment ETL input)."""
    from pipelines.waymo.sources import list_sources

    out = world / "one-segment"
    src = list_sources(str(world / "training_0000.tar"))[0]
    path = out / os.path.basename(src.member)
    if not path.exists():
        out.mkdir(exist_ok=True)
        with src.open() as f:
            data = f.read()
        tmp = path.with_suffix(".partial")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return path


def plain_read(inputs: list[str]) -> tuple[int, int, int]:
    """(frames, images, bytes): read every record, both CRCs checked, and parse it as a Frame."""
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame
    from pipelines.waymo.sources import list_sources
    from pipelines.waymo.tfrecord import iter_records

    frames = images = size = 0
    for src in list_sources(inputs):
        with src.open() as stream:
            for data in iter_records(stream, src.display, verify=True):
                frame = Frame.FromString(data)
                frames += 1
                images += len(frame.images)
                size += len(data)
    return frames, images, size


def run_etl(inputs: list[str], scratch: str, **overrides) -> tuple[float, int]:
    """(wall seconds, frames counted) of one ETL run into a fresh store under ``scratch``."""
    from pipelines import etl
    from pipelines.config import ETLConfig

    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    try:
        cfg = ETLConfig(input=inputs, store=store, **{"cameras": "none", **overrides})
        t0 = time.perf_counter()
        summary = etl.run(cfg)
        seconds = time.perf_counter() - t0
        return seconds, summary.frames
    finally:
        shutil.rmtree(store, ignore_errors=True)


def run_stage(inputs: list[str], scratch: str) -> float:
    """Wall seconds of ``process_segment`` (numbers only) over every source, no Beam."""
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.segment_stage import process_segment
    from pipelines.waymo.sources import list_sources

    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    try:
        cfg = ETLConfig(input=inputs, store=store, cameras="none", previews=False)
        stage = etl.stage_config(cfg)
        t0 = time.perf_counter()
        for src in list_sources(inputs):
            process_segment(src, stage)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(store, ignore_errors=True)


def cold_cli_seconds(inputs: list[str], scratch: str) -> float:
    """Wall seconds of ``drivecast etl --cameras none --no-previews`` in a fresh interpreter."""
    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    drivecast = str(Path(sys.executable).with_name("drivecast"))
    cmd = [drivecast, "etl", "--input", *inputs, "--store", store, "--cameras", "none",
           "--no-previews"]  # fmt: skip
    try:
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(store, ignore_errors=True)


LEGS = {
    "etl": dict(previews=False),
    "etl+previews": dict(),
    "etl 2 workers": dict(previews=False, beam_args=MULTI),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE, help="where the synthetic input is kept")
    p.add_argument("--tars", type=int, default=None, help="per split: 4; --real-size 1")
    p.add_argument("--segments-per-tar", type=int, default=None, help="per tar: 13; --real-size 6")
    p.add_argument("--frames", type=int, default=199, help="frames per segment")
    p.add_argument("--real-size", action="store_true", help="~5 MB records (see above)")
    p.add_argument("--image-kb", type=int, default=300, help="--real-size: bytes per image")
    p.add_argument("--record-mb", type=float, default=5.0, help="--real-size: bytes per record")
    p.add_argument("--labels", type=int, default=50, help="--real-size: labels a frame, 0: as made")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip", nargs="*", default=[], choices=sorted(LEGS), help="legs to leave out")
    p.add_argument("--quick", action="store_true", help="smoke run: 4 x 50 frames, 1 repeat")
    args = p.parse_args(argv)
    tars, per_tar = (1, 6) if args.real_size else (4, 13)
    tars, per_tar = args.tars or tars, args.segments_per_tar or per_tar
    if args.quick:
        tars, per_tar, args.frames, args.repeats = 1, 2, 50, 1

    if args.real_size:
        base_world = world_dir(args.cache, tars, per_tar, args.frames, 1920, "all")
        world = real_size_world(args.cache, base_world, args.image_kb, args.record_mb, args.labels)
    else:
        world = world_dir(args.cache, tars, per_tar, args.frames, 160, "FRONT")
    inputs = [str(world / "*.tar")]
    one = [str(one_segment_file(world))]
    legs = ["loop", "stage", *(k for k in LEGS if k not in args.skip)]
    times: dict[str, list[float]] = {k: [] for k in legs}
    one_s, cold_s = [], []
    scratch = tempfile.mkdtemp(prefix="bench-etl-", dir=args.cache)
    counted: dict[str, int] = {}
    try:
        plain_read(inputs)  # warm the page cache and the imports
        run_etl(one, scratch, previews=False)  # warm Beam's imports
        n_frames = n_images = n_bytes = 0
        for rep in range(args.repeats):
            for leg in legs if rep % 2 == 0 else legs[::-1]:
                if leg == "loop":
                    t0 = time.perf_counter()
                    n_frames, n_images, n_bytes = plain_read(inputs)
                    times[leg].append(time.perf_counter() - t0)
                elif leg == "stage":
                    times[leg].append(run_stage(inputs, scratch))
                else:
                    seconds, counted[leg] = run_etl(inputs, scratch, **LEGS[leg])
                    times[leg].append(seconds)
            one_s.append(run_etl(one, scratch, previews=False)[0])
            cold_s.append(cold_cli_seconds(one, scratch))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    for leg, n in counted.items():
        if n != n_frames:
            print(f"WARNING: {leg} counted {n} frames, the loop read {n_frames}")
    med = {k: statistics.median(v) for k, v in times.items()}
    base_fps = n_frames / med["loop"]
    n_segments = 2 * tars * per_tar
    one_t, cold_t = statistics.median(one_s), statistics.median(cold_s)
    etl_fps = n_frames / med["etl"] if "etl" in med else 0.0
    startup = max(0.0, one_t - n_frames / n_segments / etl_fps) if etl_fps else 0.0
    kind = "real-size records" if args.real_size else "small records"
    print(
        f"input: {world} | {kind}: {n_frames} frames, {n_images} images, "
        f"{n_bytes / n_frames / 1e3:.0f} KB a record | median of {args.repeats} | "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(f"  {'plain read+CRC+parse loop':28s} {base_fps:8.0f} frames/s  ({med['loop']:.2f} s)")
    for leg in legs[1:]:
        fps = n_frames / med[leg]
        name = "process_segment, no Beam" if leg == "stage" else leg
        target = "  (target >= 0.7)" if leg == "etl" else ""
        print(
            f"  {name:28s} {fps:8.0f} frames/s  ({med[leg]:.2f} s)  ratio "
            f"{fps / base_fps:.3f}{target}"
        )
    if "etl" in med:
        steady = n_frames / (med["etl"] - startup)
        print(
            f"  Beam's share of the etl leg {1 - med['stage'] / med['etl']:.0%}; start-up: cold "
            f"CLI run on 1 segment {cold_t:.2f} s (interpreter, imports, plan, pipeline); "
            f"in-process fixed cost ~{startup:.2f} s; etl without it {steady:.0f} frames/s, "
            f"ratio {steady / base_fps:.3f}"
        )
    print(
        "  all runs (s): "
        + " | ".join(f"{k} " + " ".join(f"{x:.2f}" for x in v) for k, v in times.items())
        + " | 1-segment "
        + " ".join(f"{x:.2f}" for x in one_s)
        + " | cold 1-segment "
        + " ".join(f"{x:.2f}" for x in cold_s)
    )
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
