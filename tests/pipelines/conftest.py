"""Shared fixtures for pipeline tests: a small synthetic world written once per session."""

from __future__ import annotations

import io
import os
import shutil
import tarfile
from pathlib import Path

import pytest

from pipelines.synthetic.writer import write_world
from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame
from pipelines.waymo.tfrecord import encode_record, iter_records

SMALL_WORLD = dict(tars=1, segments_per_tar=2, frames=24, seed=7, image_width=160, cameras="all")


def _training_split(tmp_path_factory, name: str, world: dict) -> Path:
    out = tmp_path_factory.mktemp(name)
    write_world(out, splits=("training",), **world)
    return out


def _whole_world(training: Path, tmp_path_factory, name: str, world: dict) -> Path:
    # Every segment is seeded by its own (seed, split, tar, index), so a split written alone is
    # the same bytes as in the whole world (tests/pipelines/synthetic/test_writer.py): the
    # training split is copied, not simulated and rendered a second time.
    out = tmp_path_factory.mktemp(name)
    shutil.copytree(training, out, dirs_exist_ok=True)
    write_world(out, splits=("validation",), **world)
    return out


@pytest.fixture(scope="session")
def small_training(tmp_path_factory) -> Path:
    """The small world's training split alone: ``training_0000.tar`` (two segments of 24
    frames, five 160-px cameras) and its truth, for tests that read one tar."""
    return _training_split(tmp_path_factory, "world_training", SMALL_WORLD)


@pytest.fixture(scope="session")
def small_world(small_training, tmp_path_factory) -> Path:
    """Two training and two validation segments of 24 frames, five 160-px cameras."""
    return _whole_world(small_training, tmp_path_factory, "world", SMALL_WORLD)


@pytest.fixture
def world_copy(small_world, tmp_path) -> Path:
    """A private copy of the small world's tars, for tests that add or damage files."""
    out = tmp_path / "input"
    out.mkdir()
    for tar in small_world.glob("*.tar"):
        shutil.copy(tar, out / tar.name)
    return out


TINY_WORLD = dict(tars=1, segments_per_tar=2, frames=12, seed=11, image_width=64, cameras="FRONT")


@pytest.fixture(scope="session")
def tiny_training(tmp_path_factory) -> Path:
    """The tiny world's training split alone: ``training_0000.tar`` (two segments of 12
    frames, one 64-px camera) and its truth, for tests that read one tar."""
    return _training_split(tmp_path_factory, "tiny_training", TINY_WORLD)


@pytest.fixture(scope="session")
def tiny_world(tiny_training, tmp_path_factory) -> Path:
    """Two training and two validation segments of 12 frames, one 64-px camera (FRONT)."""
    return _whole_world(tiny_training, tmp_path_factory, "tiny", TINY_WORLD)


class Inputs:
    """Builds damaged and odd ETL inputs from a world's real records (tests' toolbox)."""

    @staticmethod
    def members(tar: Path) -> list[tuple[str, bytes]]:
        """(name, bytes) of each member of ``tar``, in archive order."""
        with tarfile.open(tar) as t:
            return [(m.name, t.extractfile(m).read()) for m in t.getmembers()]

    @staticmethod
    def records(data: bytes) -> list[bytes]:
        return list(iter_records(io.BytesIO(data), "<bytes>"))

    @staticmethod
    def frames(data: bytes) -> list[Frame]:
        return [Frame.FromString(r) for r in Inputs.records(data)]

    @staticmethod
    def encode(payloads) -> bytes:
        return b"".join(encode_record(p) for p in payloads)

    @staticmethod
    def renamed(data: bytes, name: str) -> list[Frame]:
        """The frames of a segment file, each with ``context.name`` set to ``name``."""
        frames = Inputs.frames(data)
        for f in frames:
            f.context.name = name
        return frames

    @staticmethod
    def tar(path: Path, members: dict[str, bytes]) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tarfile.open(path, "w") as t:
            for name, payload in members.items():
                info = tarfile.TarInfo(name)
                info.size = len(payload)
                t.addfile(info, io.BytesIO(payload))
        return path

    @staticmethod
    def segment_file(directory: Path, name: str, frames_or_payloads) -> Path:
        """``directory/segment-<name>_with_camera_labels.tfrecord`` holding the records."""
        payloads = [
            f.SerializeToString() if isinstance(f, Frame) else f for f in frames_or_payloads
        ]
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"segment-{name}_with_camera_labels.tfrecord"
        path.write_bytes(Inputs.encode(payloads))
        return path


@pytest.fixture
def inputs() -> type[Inputs]:
    return Inputs


def store_files(store) -> dict[str, int]:
    """Every committed file of a store and its mtime (ns): a rerun that rewrites nothing leaves
    it equal."""
    out = {}
    for root, _, files in os.walk(store):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, store)] = os.stat(p).st_mtime_ns
    return out


SNAPSHOT_TABLES = ("frames", "objects", "images", "calibrations", "camera_boxes")


def store_snapshot(store, tables=SNAPSHOT_TABLES) -> dict[str, list[tuple]]:
    """Every row of the tables, sorted: two stores with the same data compare equal."""
    from feature_store import schema
    from feature_store.catalog import connect

    by_name = {
        t.name: t
        for t in (schema.FRAMES, schema.OBJECTS, schema.IMAGES, schema.CALIBRATIONS,
                  schema.CAMERA_BOXES)
    }  # fmt: skip
    out = {}
    with connect(str(store)) as con:
        for name in tables:
            cols = ", ".join(f'"{c}"' for c in by_name[name].names)
            out[name] = sorted(con.execute(f"SELECT {cols} FROM {name}").fetchall(), key=repr)
    return out


@pytest.fixture
def snapshot():
    return store_snapshot
