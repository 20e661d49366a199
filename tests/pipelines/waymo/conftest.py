"""Hand-built Waymo-format fixtures: Frames, TFRecord files and tars of them."""

from __future__ import annotations

import io
import tarfile
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame, Label
from pipelines.waymo.tfrecord import encode_record

SEGMENT = "1024360143612057520_3580_000_3600_000"
T0_MICROS = 1_550_083_467_346_370


def build_frame(
    segment: str = SEGMENT,
    timestamp_micros: int = T0_MICROS,
    jpeg_bytes: dict[str, int] | None = None,
    label_types: Sequence[int] = (Label.TYPE_VEHICLE, Label.TYPE_VEHICLE, Label.TYPE_PEDESTRIAN),
    x_m: float = 10.0,
) -> Frame:
    """A small Frame: a pose translated to (x_m, 2, 0.5), fake JPEGs of the given sizes."""
    if jpeg_bytes is None:
        jpeg_bytes = {"FRONT": 300, "SIDE_LEFT": 120}
    frame = Frame()
    frame.context.name = segment
    frame.timestamp_micros = timestamp_micros
    frame.pose.transform.extend([1, 0, 0, x_m, 0, 1, 0, 2.0, 0, 0, 1, 0.5, 0, 0, 0, 1])
    for camera, n in jpeg_bytes.items():
        image = frame.images.add()
        image.name = CameraName.Name.Value(camera)
        image.image = b"\xff\xd8" + bytes(n - 2)
    for i, label_type in enumerate(label_types):
        label = frame.laser_labels.add()
        label.type = label_type
        label.id = f"obj{i}"
        label.box.center_x = 5.0 * i
    return frame


def build_frames(n: int, segment: str = SEGMENT) -> list[Frame]:
    """``n`` frames of one segment at 10 Hz."""
    return [build_frame(segment, T0_MICROS + 100_000 * i, x_m=10.0 + i) for i in range(n)]


def write_records(path: Path, payloads: Sequence[bytes]) -> Path:
    """A TFRecord file holding ``payloads``."""
    path.write_bytes(b"".join(encode_record(p) for p in payloads))
    return path


def write_tar(path: Path, members: dict[str, bytes]) -> Path:
    """An uncompressed tar whose members are ``members`` (name -> bytes), in that order."""
    with tarfile.open(path, "w") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return path


def segment_bytes(frames: Sequence[Frame]) -> bytes:
    """The bytes of a TFRecord file of ``frames``."""
    return b"".join(encode_record(f.SerializeToString()) for f in frames)


@pytest.fixture
def make_frame() -> Callable[..., Frame]:
    return build_frame


@pytest.fixture
def make_frames() -> Callable[..., list[Frame]]:
    return build_frames


@pytest.fixture
def make_records() -> Callable[[Path, Sequence[bytes]], Path]:
    return write_records


@pytest.fixture
def make_tar() -> Callable[[Path, dict[str, bytes]], Path]:
    return write_tar


@pytest.fixture
def make_segment_bytes() -> Callable[[Sequence[Frame]], bytes]:
    return segment_bytes
