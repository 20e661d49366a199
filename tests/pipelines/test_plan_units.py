"""The plan's count of embedding units, the denominator of the ETL's progress lines."""

from __future__ import annotations

from pipelines.config import ETLConfig
from pipelines.plan import CAMERA_CHOICES, plan
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame
from pipelines.waymo.tfrecord import encode_record


def _segment_file(path, segment: str, cameras: list[str], frames: int = 2):
    records = []
    for i in range(frames):
        frame = Frame()
        frame.context.name = segment
        frame.timestamp_micros = 1_550_083_467_346_370 + 100_000 * i
        for camera in cameras:
            image = frame.images.add()
            image.name = CameraName.Name.Value(camera)
            image.image = b"\xff\xd8" + bytes(50)
        records.append(encode_record(frame.SerializeToString()))
    path.write_bytes(b"".join(records))


def test_units_are_counted_for_the_cameras_each_segment_has(tmp_path):
    """`[k/40 on this worker]` for 8 one-camera segments and --cameras all: the denominator
    took every segment to have all five cameras; only 8 units came."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    for k in range(3):
        _segment_file(inputs / f"segment-a{k}.tfrecord", f"seg-a{k}", ["FRONT"])
    _segment_file(inputs / "segment-b.tfrecord", "seg-b", ["FRONT", "SIDE_LEFT"])
    cfg = ETLConfig(input=[str(inputs)], store=str(tmp_path / "store"), cameras="all")
    work = plan(cfg)
    assert len(work.work) == 4
    assert work.embedding_units(CAMERA_CHOICES["all"]) == 3 * 1 + 2
    assert work.embedding_units(CAMERA_CHOICES["FRONT"]) == 4
    assert work.embedding_units(("SIDE_RIGHT",)) == 0
