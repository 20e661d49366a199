"""Real-size benchmark records are valid under Waymo's own schema (lidar as RangeImage bytes)."""

from __future__ import annotations

import importlib.util
import random
import sys
from pathlib import Path

from google.protobuf.unknown_fields import UnknownFieldSet

from pipelines.waymo.lidar_schema import LASER_NAMES, laser_field, waymo_frame_class
from pipelines.waymo.reader import parse_frame

ETL_BENCHMARK = Path(__file__).resolve().parents[3] / "benchmarks" / "etl.py"


def load_etl_benchmark():
    spec = importlib.util.spec_from_file_location("drivecast_benchmark_etl", ETL_BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_waymo_frame_class_reads_lasers_and_the_subset_fields(make_frame):
    frame = make_frame()
    data = frame.SerializeToString() + laser_field(2, b"zlib bytes")
    wide = waymo_frame_class().FromString(data)
    assert wide.context.name == frame.context.name and len(wide.laser_labels) == 3
    assert [(laser.name, laser.ri_return1.range_image_compressed) for laser in wide.lasers] == [
        (2, b"zlib bytes")
    ]


def test_padded_benchmark_records_parse_under_waymo_schema(make_frame):
    bench = load_etl_benchmark()
    frame = make_frame(jpeg_bytes={"FRONT": 3000, "SIDE_LEFT": 2000})
    noise = random.Random(0).randbytes(300_000)
    padded = bench.pad_record(frame.SerializeToString(), 20_000, 200_000, noise, labels=50)
    assert 190_000 < len(padded) < 210_000

    wide = waymo_frame_class().FromString(padded)  # Waymo's schema: no "wire format corrupt"
    assert [laser.name for laser in wide.lasers] == list(LASER_NAMES)
    for laser in wide.lasers:
        assert len(laser.ri_return1.range_image_compressed) > 30_000
        assert len(UnknownFieldSet(laser)) == 0 and len(UnknownFieldSet(laser.ri_return1)) == 0
    assert len(wide.laser_labels) == 50 and len(wide.images) == 2

    ours = parse_frame(padded, "padded", 0)  # drivecast's subset reads the same frame
    assert ours.context.name == frame.context.name and len(ours.laser_labels) == 50
    assert [len(i.image) for i in ours.images] == [3000, 2000]
