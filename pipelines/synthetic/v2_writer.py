"""Write the synthetic world in Waymo's perception v2 layout (Parquet components).

``OUT/<split>/<component>/<context name>.parquet`` for the components drivecast reads
(``vehicle_pose``, ``lidar_box``, ``camera_image``, ``camera_calibration``, ``stats``; their
columns as pipelines/waymo/v2.py names them), and ``OUT/truth/<context name>.parquet`` as for
the tars. Each segment is the same world as ``write_world``'s with the same arguments (the
same seeds, the same ``Frame`` messages), written as component rows instead of records, so the
two layouts must give the same store (tests/pipelines/test_v2_parquet.py). Values keep the
declared types (doubles; the camera velocity float32, as in v1's ``Velocity``), so the v2 files
hold v1's numbers exactly.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.synthetic.cameras import camera_rig
from pipelines.synthetic.labels import RenderFn, segment_frames
from pipelines.synthetic.world import simulate_segment
from pipelines.synthetic.writer import SPLITS, TRUTH_DIR, segment_seed, truth_table
from pipelines.waymo import v2
from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame

_F64 = pa.float64()
_F32 = pa.float32()
_MATRIX = pa.list_(pa.float64())


def _keys(with_time: bool = True) -> list[tuple[str, pa.DataType]]:
    keys = [(v2.SEGMENT_KEY, pa.string())]
    return keys + [(v2.TIMESTAMP_KEY, pa.int64())] if with_time else keys


def component_schemas() -> dict[str, pa.Schema]:
    """The Arrow schema of each component file the writer makes (the declared types)."""
    col = v2.column_name
    box = [(col(v2.LIDAR_BOX, f), _F64) for f in v2.BOX_FIELDS]
    cam = [(v2.CAMERA_KEY, pa.int8())]
    fields = {
        v2.VEHICLE_POSE: [*_keys(), (col(v2.VEHICLE_POSE, v2.POSE_FIELD), _MATRIX)],
        v2.LIDAR_BOX: [
            *_keys(),
            (v2.OBJECT_KEY, pa.string()),
            *box,
            (col(v2.LIDAR_BOX, "type"), pa.int8()),
            (col(v2.LIDAR_BOX, "num_lidar_points_in_box"), pa.int64()),
        ],  # fmt: skip
        v2.CAMERA_IMAGE: [
            *_keys(),
            *cam,
            (col(v2.CAMERA_IMAGE, "image"), pa.binary()),
            (col(v2.CAMERA_IMAGE, "pose.transform"), _MATRIX),
            *[(col(v2.CAMERA_IMAGE, f), _F32) for f in v2.VELOCITY_FIELDS],
            *[(col(v2.CAMERA_IMAGE, f"velocity.angular_velocity.{a}"), _F64) for a in "xyz"],
            (col(v2.CAMERA_IMAGE, "pose_timestamp"), _F64),
        ],  # fmt: skip
        v2.CAMERA_CALIBRATION: [
            *_keys(with_time=False),
            *cam,
            *[(col(v2.CAMERA_CALIBRATION, f), _F64) for f in v2.INTRINSIC_FIELDS],
            (col(v2.CAMERA_CALIBRATION, "extrinsic.transform"), _MATRIX),
            (col(v2.CAMERA_CALIBRATION, "width"), pa.int32()),
            (col(v2.CAMERA_CALIBRATION, "height"), pa.int32()),
        ],  # fmt: skip
        v2.STATS: [
            *_keys(),
            *[(col(v2.STATS, f), pa.string()) for f in v2.STATS_FIELDS],
        ],  # fmt: skip
    }
    return {c: pa.schema(f) for c, f in fields.items()}


def frames_to_components(frames: Iterable[Frame]) -> dict[str, pa.Table]:
    """One segment's v1 ``Frame`` messages as v2 component tables (rows in frame order)."""
    schemas = component_schemas()
    rows: dict[str, list[list]] = {c: [] for c in schemas}
    calibrated = False
    for f in frames:
        key = [f.context.name, f.timestamp_micros]
        rows[v2.VEHICLE_POSE].append([*key, list(f.pose.transform)])
        for lab in f.laser_labels:
            b, m = lab.box, lab.metadata
            rows[v2.LIDAR_BOX].append([
                *key, lab.id, b.center_x, b.center_y, b.center_z, b.length, b.width, b.height,
                b.heading, m.speed_x, m.speed_y, m.speed_z, m.accel_x, m.accel_y, m.accel_z,
                lab.type, lab.num_lidar_points_in_box,
            ])  # fmt: skip
        for im in f.images:
            v = im.velocity
            rows[v2.CAMERA_IMAGE].append([
                *key, im.name, bytes(im.image), list(im.pose.transform),
                v.v_x, v.v_y, v.v_z, v.w_x, v.w_y, v.w_z, im.pose_timestamp,
            ])  # fmt: skip
        if not calibrated and f.context.camera_calibrations:
            calibrated = True
            for c in f.context.camera_calibrations:
                rows[v2.CAMERA_CALIBRATION].append([
                    f.context.name, c.name, *c.intrinsic, list(c.extrinsic.transform),
                    c.width, c.height,
                ])  # fmt: skip
        if not rows[v2.STATS]:
            s = f.context.stats
            rows[v2.STATS].append([*key, s.time_of_day, s.weather, s.location])
    out = {}
    for component, schema in schemas.items():
        columns = list(zip(*rows[component], strict=True)) or [[] for _ in schema.names]
        out[component] = pa.table(
            {n: list(c) for n, c in zip(schema.names, columns, strict=True)}, schema=schema
        )
    return out


def write_components(folder: Path, context: str, tables: dict[str, pa.Table]) -> list[Path]:
    """``folder/<component>/<context>.parquet`` of each table (temporary name, then renamed)."""
    paths = []
    for component, table in tables.items():
        path = folder / component / f"{context}{v2.SUFFIX}"
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        pq.write_table(table, partial)
        os.replace(partial, path)
        paths.append(path)
    return paths


def write_world_v2(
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
) -> list[Path]:
    """``write_world``'s segments (same arguments, same seeds: ``tars`` × ``segments_per_tar``
    per split) as v2 components under ``OUT/<split>/``; returns the component files, then the
    truth sidecars."""
    if unknown := set(splits) - set(SPLITS):
        raise ValueError(f"splits must be among {SPLITS}, got {sorted(unknown)}")
    rig = camera_rig(image_width, cameras)
    out = Path(out_dir)
    (out / TRUTH_DIR).mkdir(parents=True, exist_ok=True)
    written, truths = [], []
    total, done = len(splits) * tars * segments_per_tar, 0
    for split in (s for s in SPLITS if s in splits):
        for t in range(tars):
            for i in range(segments_per_tar):
                sim_seed, label_seed = segment_seed(seed, split, t, i).spawn(2)
                segment = simulate_segment(sim_seed, frames)
                rng = np.random.default_rng(label_seed)
                tables = frames_to_components(segment_frames(segment, rig, render, rng))
                written += write_components(out / split, segment.context_name, tables)
                truth = out / TRUTH_DIR / f"{segment.context_name}.parquet"
                pq.write_table(truth_table(segment, split), truth)
                truths.append(truth)
                done += 1
                if progress is not None:
                    progress(f"segment {done}/{total}: {split}/ {segment.context_name} (v2)")
    return written + truths
