"""Write a synthetic world in Waymo's layout: tars of segment tfrecords, plus truth sidecars.

``OUT/training_0000.tar`` ... and ``OUT/validation_0000.tar`` ... each hold
``segment-<context name>_with_camera_labels.tfrecord`` members, as the perception v1 release;
``OUT/truth/<context name>.parquet`` holds each segment's ground truth (beside the tars,
never inside them; only tests and benchmarks read it). Files are byte-identical for the same
arguments: every segment's generators are seeded from (seed, split, tar, index), tar headers
carry fixed times and owners, and nothing depends on the clock or on dict order.
"""

from __future__ import annotations

import contextlib
import json
import os
import tarfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.synthetic.cameras import camera_rig
from pipelines.synthetic.labels import RenderFn, segment_frames
from pipelines.synthetic.scene import Segment
from pipelines.synthetic.womd import add_map, no_images, scenario_from_frames, shard_name
from pipelines.synthetic.world import simulate_segment
from pipelines.waymo.tfrecord import TFRecordWriter

SPLITS = ("training", "validation")
LAYOUTS = ("v1", "womd")  # perception tars; motion dataset Scenario shards
TRUTH_DIR = "truth"

# The sidecar's columns: (name, Arrow type, meaning). The Parquet schema derives from this.
TRUTH_COLUMNS: tuple[tuple[str, pa.DataType, str], ...] = (
    ("segment", pa.string(), "context name"),
    ("split", pa.string(), "training | validation"),
    ("frame_index", pa.int32(), "0-based index of the frame in its segment"),
    ("timestamp_micros", pa.int64(), "Frame.timestamp_micros"),
    ("lead_id", pa.string(), "label id of the car the policy follows; '' if none"),
    ("lead_gap_m", pa.float64(), "bumper-to-bumper gap to the lead along the lane; NaN if none"),
    ("lead_speed_mps", pa.float64(), "the lead's speed; NaN if none"),
    ("lead_lane_offset_m", pa.float64(), "lead's lateral offset from the ego lane centre"),
    ("lead_brake_light", pa.bool_(), "the lead's brake lights are lit (seen only in images)"),
    ("accel_long_mps2", pa.float64(), "ego acceleration along its heading, vehicle frame"),
    ("accel_lat_mps2", pa.float64(), "ego acceleration to its left, vehicle frame"),
    ("speed_mps", pa.float64(), "ego speed"),
    ("yaw_rate_radps", pa.float64(), "ego yaw rate, left positive"),
    ("brake_light", pa.bool_(), "the ego's own brake lights"),
    ("light_state_ahead", pa.string(), "none | red | yellow | green, within 150 m"),
    ("light_distance_m", pa.float64(), "ego front bumper to that light's stop line; NaN if none"),
    ("curvature_per_m", pa.float64(), "road curvature at the ego, left positive"),
    ("on_curve", pa.bool_(), "|curvature| > 1/1000 per m"),
    ("scenario", pa.string(), "the lead car's scripted behaviour in this segment"),
    ("cue_light", pa.bool_(), "a red/yellow light ahead the policy stops for (images only)"),
    ("cue_far_queue", pa.bool_(), "a stopped queue / slow vehicle beyond label range it eases for"),
    ("cue_indicator", pa.bool_(), "a lit indicator of a car about to cut in, whose gap it opens"),
    ("cue_brake_light", pa.bool_(), "the lit brake lights of the lead it brakes early for"),
    ("policy_reacting_to", pa.string(), "the cue the policy's command follows; '' if none"),
    ("time_of_day", pa.string(), "Day | Dawn/Dusk | Night"),
    ("weather", pa.string(), "sunny | rain"),
)
TRUTH_SCHEMA = pa.schema([pa.field(n, t, metadata={"description": d}) for n, t, d in TRUTH_COLUMNS])
_TAR_MTIME = 0  # fixed, so that the same world is the same bytes


def segment_seed(seed: int, split: str, tar_index: int, index: int) -> np.random.SeedSequence:
    """The seed of one segment; independent streams for every (seed, split, tar, index)."""
    return np.random.SeedSequence([seed, SPLITS.index(split), tar_index, index])


def member_name(context_name: str) -> str:
    """A segment's name inside its tar, as in the Waymo release."""
    return f"segment-{context_name}_with_camera_labels.tfrecord"


def truth_table(segment: Segment, split: str) -> pa.Table:
    """The ground-truth sidecar rows of ``segment``, one per frame (schema TRUTH_SCHEMA)."""
    t = segment.truth
    n = len(segment.frames)
    cols = {
        "segment": [segment.context_name] * n,
        "split": [split] * n,
        "frame_index": np.arange(n, dtype=np.int32),
        "timestamp_micros": np.array([f.timestamp_micros for f in segment.frames], np.int64),
        "lead_id": t.lead_id,
        "lead_gap_m": t.lead_gap_m,
        "lead_speed_mps": t.lead_speed_mps,
        "lead_lane_offset_m": t.lead_lane_offset_m,
        "lead_brake_light": t.lead_brake_light,
        "accel_long_mps2": t.accel_long_mps2,
        "accel_lat_mps2": t.accel_lat_mps2,
        "speed_mps": t.speed_mps,
        "yaw_rate_radps": t.yaw_rate_radps,
        "brake_light": t.brake_light,
        "light_state_ahead": t.light_state_ahead,
        "light_distance_m": t.light_distance_m,
        "curvature_per_m": t.curvature_per_m,
        "on_curve": t.on_curve,
        "scenario": [t.scenario] * n,
        "cue_light": t.cue_light,
        "cue_far_queue": t.cue_far_queue,
        "cue_indicator": t.cue_indicator,
        "cue_brake_light": t.cue_brake_light,
        "policy_reacting_to": t.policy_reacting_to,
        "time_of_day": [segment.time_of_day] * n,
        "weather": [segment.weather] * n,
    }
    return pa.table(cols, schema=TRUTH_SCHEMA)


def read_truth(path: str | os.PathLike) -> pa.Table:
    """The ground truth of one sidecar file, or of every sidecar under a world directory
    (``DIR/truth/*.parquet``, in file-name order)."""
    path = Path(path)
    if path.is_file():
        return pq.read_table(path)
    folder = path / TRUTH_DIR if (path / TRUTH_DIR).is_dir() else path
    files = sorted(folder.glob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no truth sidecars under {path}")
    return pa.concat_tables([pq.read_table(f) for f in files])


def _tar_info(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = _TAR_MTIME
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


def write_world(
    out_dir: str | os.PathLike,
    tars: int = 1,
    segments_per_tar: int = 2,
    frames: int = 199,
    seed: int = 0,
    image_width: int = 480,
    cameras: str = "all",
    render: RenderFn | None = None,
    progress: Callable[[str], None] | None = None,
    splits: tuple[str, ...] = SPLITS,
    layout: str = "v1",
    workers: int = 1,
) -> list[Path]:
    """Write ``tars`` tars per split of ``segments_per_tar`` segments of ``frames`` frames.

    Returns the written paths: the tars (training first), then the truth sidecars. Each tar is
    written under a temporary name and renamed when complete. ``render`` defaults to
    ``pipelines.synthetic.render.render_frame``; ``progress`` receives one line per segment.
    ``splits`` (a subset of ``SPLITS``) skips the others; a split's files are the same bytes
    either way, since every segment is seeded by its own (seed, split, tar, index).
    ``layout="womd"`` writes each tar's segments as one motion dataset shard of Scenario
    records instead (``training.tfrecord-00000-of-00001``; pipelines/synthetic/womd.py), with
    the same drives and truth sidecars; no image is rendered. ``workers`` > 1 writes tars in
    that many processes (spawned; ``render`` must then pickle), with the same bytes and paths.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if unknown := set(splits) - set(SPLITS):
        raise ValueError(f"splits must be among {SPLITS}, got {sorted(unknown)}")
    for name, value in (
        ("tars", tars),
        ("segments_per_tar", segments_per_tar),
        ("frames", frames),
        ("image_width", image_width),
    ):
        if value < 1:
            raise ValueError(f"{name} must be positive, got {value}")
    rig = camera_rig(image_width, cameras)
    out = Path(out_dir)
    (out / TRUTH_DIR).mkdir(parents=True, exist_ok=True)
    config = json.dumps(
        dict(
            tars=tars,
            segments_per_tar=segments_per_tar,
            frames=frames,
            seed=seed,
            image_width=image_width,
            cameras=cameras,
        ),
        sort_keys=True,
    )
    jobs = [
        _TarJob(out, split, t, tars, segments_per_tar, frames, seed, rig, render, layout, config)
        for split in (s for s in SPLITS if s in splits)
        for t in range(tars)
    ]
    total, done = len(jobs) * segments_per_tar, 0
    tar_paths, truth_paths = [], []
    seen: set[str] = set()

    def emit(line: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(f"segment {done}/{total}: {line}")

    def finished(tar_path: Path, truths: list[Path], lines: list[str]) -> None:
        for path in truths:
            if path.stem in seen:
                raise RuntimeError(f"context name drawn twice: {path.stem}")
            seen.add(path.stem)
        tar_paths.append(tar_path)
        truth_paths.extend(truths)
        for line in lines:
            emit(line)

    if workers <= 1 or len(jobs) == 1:
        for job in jobs:  # each segment's progress line as it is written
            finished(*_write_tar(job, emit))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")  # no forked copy of a parent's threads
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx) as pool:
            for result in pool.map(_write_tar, jobs):  # in order: the same list as one process
                finished(*result)
    return tar_paths + truth_paths


@dataclass(frozen=True)
class _TarJob:
    """One tar (or motion shard) of the world: what a worker process needs to write it."""

    out: Path
    split: str
    index: int
    tars: int
    segments_per_tar: int
    frames: int
    seed: int
    rig: Any
    render: RenderFn | None
    layout: str
    config: str


def _write_tar(job: _TarJob, live: Callable[[str], None] | None = None):
    """Write ``job``'s tar under a temporary name, renamed when complete, and its segments'
    truth sidecars; returns ``(tar path, truth paths, one progress line per segment)``, the
    lines also given to ``live`` as each segment is written (then not returned)."""
    womd = job.layout == "womd"
    tar_path = job.out / (
        shard_name(job.split, job.index, job.tars) if womd else f"{job.split}_{job.index:04d}.tar"
    )
    partial = tar_path.with_name(tar_path.name + ".partial")
    truths, lines = [], []
    with contextlib.ExitStack() as stack:
        if womd:
            shard = TFRecordWriter(stack.enter_context(open(partial, "wb")))
        else:
            tar = stack.enter_context(tarfile.open(partial, "w", format=tarfile.USTAR_FORMAT))
        for i in range(job.segments_per_tar):
            sim_seed, label_seed = segment_seed(job.seed, job.split, job.index, i).spawn(2)
            segment = simulate_segment(sim_seed, job.frames)
            rng = np.random.default_rng(label_seed)
            if womd:
                drive = segment_frames(segment, job.rig, no_images, rng)
                scenario = scenario_from_frames(drive)
                add_map(scenario, segment)
                shard.write(scenario.SerializeToString())
            else:
                _add_segment(tar, job.out, segment, job.rig, job.render, rng)
            truth_path = job.out / TRUTH_DIR / f"{segment.context_name}.parquet"
            table = truth_table(segment, job.split).replace_schema_metadata(
                {"drivecast.synth.config": job.config}
            )
            pq.write_table(table, truth_path)
            truths.append(truth_path)
            line = (f"{tar_path.name} {segment.context_name} ({job.frames} frames, "
                    f"{segment.truth.scenario}, {segment.time_of_day})")  # fmt: skip
            if live is not None:
                live(line)
            else:
                lines.append(line)
    os.replace(partial, tar_path)
    return tar_path, truths, lines


def _add_segment(
    tar: tarfile.TarFile,
    out: Path,
    segment: Segment,
    rig,
    render: RenderFn | None,
    rng: np.random.Generator,
) -> None:
    """Serialise ``segment`` to a tfrecord file beside the tar, then copy it in as a member
    (the member's size must be known before its bytes; a file keeps memory flat)."""
    scratch = out / f".{segment.context_name}.tfrecord.partial"
    try:
        with open(scratch, "wb") as f:
            writer = TFRecordWriter(f)
            for msg in segment_frames(segment, rig, render, rng):
                writer.write(msg.SerializeToString())
        with open(scratch, "rb") as f:
            tar.addfile(_tar_info(member_name(segment.context_name), scratch.stat().st_size), f)
    finally:
        scratch.unlink(missing_ok=True)
