"""Throughput of the ETL without embeddings against a plain read + CRC + parse loop, same run.

Baseline: for every segment (``list_sources`` → ``SegmentSource.open``), ``iter_records`` with
both CRC-32C checks, then ``Frame.FromString`` on each record: the least any reader of these
files must do. ETL: ``etl.run(ETLConfig(cameras="none"))`` into a fresh store, in this process
(FnApiRunner, Beam's in-process default): read, parse, features, image previews, Parquet
writes, ledger. Repetitions alternate the two so that load from other processes hits both
alike; medians are reported.

The input is a synthetic world generated once into a cache directory (``--cache``, default
data/bench): FRONT camera only and small images (``--image-width``, default 160 px), so that
~20,000 frames take minutes to generate and ~150 MB of disk. Small images make the preview
work (decode + resize + JPEG encode per image) a smaller share than on real 1920x1280 frames.

Start-up is reported separately: the wall time of an ETL run on a 1-segment input (one
member of the cached tar, extracted to a .tfrecord), and the fixed cost it implies (that time
less one segment at the steady rate). The ETL has no switch to skip previews, so their share
is estimated by timing ``make_preview`` alone on every image of the same input (held in
memory), as a fourth leg of the same alternation, and subtracting it from the ETL's time.
A third leg runs ``process_segment`` in a plain loop (no Beam) to show Beam's own share.

    .venv/bin/python benchmarks/etl.py                # 104 segments x 199 frames, 3 repeats
    .venv/bin/python benchmarks/etl.py --quick        # 4 segments x 50 frames, 1 repeat
    .venv/bin/python benchmarks/etl.py --tars 1 --segments-per-tar 3 \\
        --world-cameras all --image-width 1920         # full-size images: 5 cameras, 1920 px
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_CACHE = "data/bench"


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


def plain_read(inputs: list[str]) -> tuple[int, int]:
    """(frames, images): read every record with both CRCs checked and parse it as a Frame."""
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame
    from pipelines.waymo.sources import list_sources
    from pipelines.waymo.tfrecord import iter_records

    frames = images = 0
    for src in list_sources(inputs):
        with src.open() as stream:
            for data in iter_records(stream, src.display, verify=True):
                frame = Frame.FromString(data)
                frames += 1
                images += len(frame.images)
    return frames, images


def run_etl(inputs: list[str], scratch: str, **overrides) -> tuple[float, int]:
    """(wall seconds, frames counted) of one ETL run into a fresh store under ``scratch``."""
    from drivecast.config import ETLConfig
    from pipelines import etl

    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    try:
        cfg = ETLConfig(input=inputs, store=store, cameras="none", **overrides)
        t0 = time.perf_counter()
        summary = etl.run(cfg)
        seconds = time.perf_counter() - t0
        return seconds, summary.counters.get("frames", 0)
    finally:
        shutil.rmtree(store, ignore_errors=True)


def run_stage(inputs: list[str], scratch: str) -> float:
    """Wall seconds of ``process_segment`` over every source in a plain loop (no Beam)."""
    from drivecast.config import ETLConfig
    from pipelines import etl
    from pipelines.segment_stage import process_segment

    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    try:
        stage = etl.stage_config(ETLConfig(input=inputs, store=store, cameras="none"))
        t0 = time.perf_counter()
        for src in etl.list_sources(inputs):
            process_segment(src, stage)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(store, ignore_errors=True)


def cold_cli_seconds(inputs: list[str], scratch: str) -> float:
    """Wall seconds of ``drivecast etl --cameras none`` in a fresh interpreter (imports count)."""
    store = tempfile.mkdtemp(prefix="store-", dir=scratch)
    cmd = [
        str(Path(sys.executable).with_name("drivecast")),
        "etl",
        "--input",
        *inputs,
        "--store",
        store,
        "--cameras",
        "none",
    ]
    try:
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(store, ignore_errors=True)


def input_jpegs(inputs: list[str]) -> list[bytes]:
    """Every camera image of the input, as the segment stage sees them (JPEG bytes)."""
    from pipelines.waymo.reader import read_frames
    from pipelines.waymo.records import camera_images
    from pipelines.waymo.sources import list_sources

    return [
        jpeg
        for src in list_sources(inputs)
        for _, frame in read_frames(src, fields=("images",))
        for _, jpeg in camera_images(frame)
    ]


def previews_seconds(jpegs: list[bytes], width: int) -> float:
    """Wall seconds of ``make_preview`` alone (decode + resize + JPEG encode) on ``jpegs``."""
    from pipelines.previews import make_preview

    t0 = time.perf_counter()
    for jpeg in jpegs:
        make_preview(jpeg, width)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE, help="where the synthetic input is kept")
    p.add_argument("--tars", type=int, default=4, help="tars per split")
    p.add_argument("--segments-per-tar", type=int, default=13)
    p.add_argument("--frames", type=int, default=199, help="frames per segment")
    p.add_argument("--image-width", type=int, default=160, help="synthetic FRONT image width")
    p.add_argument(
        "--world-cameras",
        default="FRONT",
        choices=("FRONT", "all"),
        help="cameras rendered in the synthetic input",
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="smoke run: 4 x 50 frames, 1 repeat")
    args = p.parse_args(argv)
    if args.quick:
        args.tars, args.segments_per_tar, args.frames, args.repeats = 1, 2, 50, 1

    from drivecast.config import ETLConfig

    world = world_dir(
        args.cache,
        args.tars,
        args.segments_per_tar,
        args.frames,
        args.image_width,
        args.world_cameras,
    )
    inputs = [str(world / "*.tar")]
    one = [str(one_segment_file(world))]
    preview_width = ETLConfig().preview_width
    scratch = tempfile.mkdtemp(prefix="bench-etl-", dir=args.cache)
    try:
        plain_read(inputs)  # warm the page cache and the imports
        run_etl(one, scratch)  # warm Beam's imports
        jpegs = input_jpegs(inputs)
        previews_seconds(jpegs[:50], preview_width)  # warm-up
        base_s, stage_s, etl_s, prev_s, one_s, cold_s = [], [], [], [], [], []
        n_frames = n_images = etl_frames = 0
        legs = ["base", "stage", "etl", "previews"]
        for rep in range(args.repeats):
            for which in legs if rep % 2 == 0 else legs[::-1]:
                if which == "base":
                    t0 = time.perf_counter()
                    n_frames, n_images = plain_read(inputs)
                    base_s.append(time.perf_counter() - t0)
                elif which == "previews":
                    prev_s.append(previews_seconds(jpegs, preview_width))
                elif which == "stage":
                    stage_s.append(run_stage(inputs, scratch))
                else:
                    s, etl_frames = run_etl(inputs, scratch)
                    etl_s.append(s)
            one_s.append(run_etl(one, scratch)[0])
            cold_s.append(cold_cli_seconds(one, scratch))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    if etl_frames != n_frames:
        print(f"WARNING: the ETL counted {etl_frames} frames, the loop read {n_frames}")
    base, stage_t, etl_t, prev_total, one_t, cold_t = (
        statistics.median(x) for x in (base_s, stage_s, etl_s, prev_s, one_s, cold_s)
    )
    seg_frames = n_frames / (2 * args.tars * args.segments_per_tar)
    base_fps, etl_fps = n_frames / base, n_frames / etl_t
    startup = max(0.0, one_t - seg_frames / etl_fps)
    steady_fps = n_frames / (etl_t - startup)
    noprev_fps = n_frames / (etl_t - prev_total)
    noprev_steady_fps = n_frames / (etl_t - startup - prev_total)
    print(
        f"input: {world} | {n_frames} frames, {n_images} images ({args.world_cameras}) "
        f"{args.image_width} px wide | previews {preview_width} px | median of {args.repeats} | "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(f"  plain read+CRC+parse loop    {base_fps:8.0f} frames/s  ({base:.2f} s)")
    print(
        f"  ETL, cameras=none            {etl_fps:8.0f} frames/s  ({etl_t:.2f} s)"
        f"  ratio {etl_fps / base_fps:.3f}  (target >= 0.7)"
    )
    print(
        f"  process_segment loop, no Beam {n_frames / stage_t:7.0f} frames/s  ({stage_t:.2f} s)"
        f"  ratio {base / stage_t:.3f}; Beam's share of the ETL {1 - stage_t / etl_t:.0%}"
    )
    print(
        f"  start-up: cold CLI run on 1 segment {cold_t:.2f} s (interpreter, imports, plan, "
        f"pipeline); in-process 1-segment run {one_t:.2f} s, fixed cost ~{startup:.2f} s; "
        f"ETL without it {steady_fps:.0f} frames/s, ratio {steady_fps / base_fps:.3f}"
    )
    print(
        f"  previews: make_preview alone on the same {n_images} images {prev_total:.2f} s "
        f"({prev_total / n_images * 1e3:.2f} ms/image), {prev_total / etl_t:.0%} of the ETL's "
        f"{etl_t:.2f} s"
    )
    print(
        f"  ETL less previews (estimate) {noprev_fps:8.0f} frames/s  ratio "
        f"{noprev_fps / base_fps:.3f}; less previews and start-up "
        f"{noprev_steady_fps:.0f} frames/s, ratio {noprev_steady_fps / base_fps:.3f}"
    )
    print(
        "  all runs (s): loop "
        + " ".join(f"{x:.2f}" for x in base_s)
        + " | etl "
        + " ".join(f"{x:.2f}" for x in etl_s)
        + " | stage "
        + " ".join(f"{x:.2f}" for x in stage_s)
        + " | previews "
        + " ".join(f"{x:.2f}" for x in prev_s)
        + " | 1-segment "
        + " ".join(f"{x:.2f}" for x in one_s)
        + " | cold 1-segment "
        + " ".join(f"{x:.2f}" for x in cold_s)
    )
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
