"""The synthetic world through the reader: every field the writer put in comes back out.

A small world is written to disk (writer.py) and read back as a user's data would be
(sources.py lists the tars' members by seeking, reader.py parses each Frame, ``drivecast
inspect`` summarises them). The same segments are regenerated in memory from the same seeds, and
the two are compared field by field: doubles exactly, ``float`` fields after float32 rounding.
"""

from __future__ import annotations

import json
import re
import tarfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivecast.cli import main
from pipelines.synthetic.cameras import camera_rig, camera_spec
from pipelines.synthetic.labels import segment_frames
from pipelines.synthetic.scene import Segment
from pipelines.synthetic.world import simulate_segment
from pipelines.synthetic.writer import SPLITS, TRUTH_DIR, read_truth, segment_seed, write_world
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from pipelines.waymo.reader import read_frames
from pipelines.waymo.sources import SegmentSource, list_sources

WORLD = dict(tars=1, segments_per_tar=1, frames=6, seed=11, image_width=160, cameras="all")
# From the format: CameraName and Label.Type enum values, typed out here rather than taken
# from the code under test.
CAMERAS = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
LABEL_TYPES = {0: "UNKNOWN", 1: "VEHICLE", 2: "PEDESTRIAN", 3: "SIGN", 4: "CYCLIST"}
# Real full-resolution sizes (width, height); rendered images keep their aspect ratio.
FULL_SIZE = {
    "FRONT": (1920, 1280),
    "FRONT_LEFT": (1920, 1280),
    "FRONT_RIGHT": (1920, 1280),
    "SIDE_LEFT": (1920, 886),
    "SIDE_RIGHT": (1920, 886),
}
MEMBER = re.compile(r"^segment-(\d{19}_\d+_\d{3}_\d+_\d{3})_with_camera_labels\.tfrecord$")
BOX_FIELDS = ("center_x", "center_y", "center_z", "width", "length", "height", "heading")
METADATA_FIELDS = ("speed_x", "speed_y", "speed_z", "accel_x", "accel_y", "accel_z")
FLOAT_VELOCITY = ("v_x", "v_y", "v_z")  # proto `float`: 32 bits on the wire
DOUBLE_VELOCITY = ("w_x", "w_y", "w_z")


@dataclass
class Expected:
    """One segment as the generator makes it, regenerated in memory."""

    split: str
    tar_name: str
    segment: Segment
    frames: list[wpb.Frame]


def _expected_world() -> list[Expected]:
    """Every segment of WORLD, built as write_world builds it: the same seeds, split by
    split, tar by tar, segment by segment, with the same rig and the default renderer."""
    rig = camera_rig(WORLD["image_width"], WORLD["cameras"])
    out = []
    for split in SPLITS:
        for t in range(WORLD["tars"]):
            for i in range(WORLD["segments_per_tar"]):
                sim_seed, label_seed = segment_seed(WORLD["seed"], split, t, i).spawn(2)
                segment = simulate_segment(sim_seed, WORLD["frames"])
                rng = np.random.default_rng(label_seed)
                frames = list(segment_frames(segment, rig, None, rng))
                out.append(Expected(split, f"{split}_{t:04d}.tar", segment, frames))
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("roundtrip")
    write_world(out, **WORLD)
    return out


@pytest.fixture(scope="module")
def expected() -> list[Expected]:
    return _expected_world()


@pytest.fixture(scope="module")
def sources(world) -> list[SegmentSource]:
    return list_sources(str(world))


@pytest.fixture(scope="module")
def read(sources) -> list[list[wpb.Frame]]:
    """The frames of every source, as the reader returns them."""
    out = []
    for source in sources:
        indexed = list(read_frames(source))
        assert [i for i, _ in indexed] == list(range(len(indexed)))
        out.append([f for _, f in indexed])
    return out


def f32(x: float) -> float:
    return float(np.float32(x))


def test_the_proto_field_types_these_comparisons_assume() -> None:
    velocity = wpb.Velocity.DESCRIPTOR.fields_by_name
    double, single = velocity["w_x"].TYPE_DOUBLE, velocity["v_x"].TYPE_FLOAT
    assert all(velocity[n].type == single for n in FLOAT_VELOCITY)
    assert all(velocity[n].type == double for n in DOUBLE_VELOCITY)
    for message, names in (
        (wpb.Label.Box, BOX_FIELDS),
        (wpb.Label.Metadata, METADATA_FIELDS),
        (wpb.CameraImage, ("pose_timestamp",)),
        (wpb.Transform, ("transform",)),
        (wpb.CameraCalibration, ("intrinsic",)),
    ):
        fields = message.DESCRIPTOR.fields_by_name
        assert all(fields[n].type == double for n in names), message


def test_tars_and_members_are_named_as_the_release(world, sources, expected) -> None:
    assert sorted(p.name for p in world.glob("*.tar")) == [
        "training_0000.tar",
        "validation_0000.tar",
    ]
    assert [Path(s.path).name for s in sources] == [e.tar_name for e in expected]
    for source, exp in zip(sources, expected, strict=True):
        match = MEMBER.match(source.member)
        assert match, source.member
        assert match.group(1) == exp.segment.context_name
        assert source.display == f"{source.path}/{source.member}"


def test_sources_locate_each_member_by_its_tar_header(world, sources) -> None:
    by_path = {}
    for source in sources:
        by_path.setdefault(source.path, []).append(source)
    for path, listed in by_path.items():
        with tarfile.open(path) as tar:
            members = tar.getmembers()
            # Every member of the tar is a segment file: nothing else (the sidecars) is in it.
            assert all(m.isreg() and MEMBER.match(m.name) for m in members)
            assert [(m.name, m.offset_data, m.size) for m in members] == [
                (s.member, s.offset, s.size) for s in listed
            ]
            for m, s in zip(members, listed, strict=True):
                with s.open() as stream:
                    assert stream.read() == tar.extractfile(m).read()


def test_sidecars_sit_beside_the_tars_and_match_the_frames(world, sources, read) -> None:
    truth_files = sorted((world / TRUTH_DIR).glob("*"))
    names = [MEMBER.match(s.member).group(1) for s in sources]
    assert sorted(p.name for p in truth_files) == sorted(f"{n}.parquet" for n in names)
    assert sorted(p.name for p in world.iterdir()) == sorted(
        ["training_0000.tar", "validation_0000.tar", TRUTH_DIR]
    )
    for source, frames, name in zip(sources, read, names, strict=True):
        table = read_truth(world / TRUTH_DIR / f"{name}.parquet").to_pydict()
        assert len(frames) == WORLD["frames"]
        assert table["timestamp_micros"] == [f.timestamp_micros for f in frames]
        assert table["frame_index"] == list(range(len(frames)))
        assert set(table["segment"]) == {name}
        assert set(table["split"]) == {Path(source.path).name.split("_")[0]}


def _compare_image(got: wpb.CameraImage, exp: wpb.CameraImage, scene) -> None:
    assert got.name == exp.name
    assert got.image == exp.image
    assert list(got.pose.transform) == list(exp.pose.transform) == scene.ego_pose.ravel().tolist()
    assert got.pose_timestamp == exp.pose_timestamp == scene.timestamp_micros / 1e6
    for name, value in zip(FLOAT_VELOCITY, scene.ego_velocity, strict=True):
        assert getattr(got.velocity, name) == f32(getattr(exp.velocity, name)) == f32(value)
    for name in DOUBLE_VELOCITY:
        assert getattr(got.velocity, name) == getattr(exp.velocity, name)
    assert got.velocity.w_z == scene.ego_yaw_rate
    for name in ("shutter", "camera_trigger_time", "camera_readout_done_time"):
        assert getattr(got, name) == getattr(exp, name)


def _compare_context(got: wpb.Context, exp: wpb.Context, segment: Segment) -> None:
    assert got.name == exp.name == segment.context_name
    assert len(got.camera_calibrations) == len(exp.camera_calibrations) == len(CAMERAS)
    for g, e in zip(got.camera_calibrations, exp.camera_calibrations, strict=True):
        assert g.name == e.name
        assert list(g.intrinsic) == list(e.intrinsic)
        assert len(g.intrinsic) == 9
        assert list(g.extrinsic.transform) == list(e.extrinsic.transform)
        assert len(g.extrinsic.transform) == 16
        assert (g.width, g.height) == (e.width, e.height)
        assert g.rolling_shutter_direction == e.rolling_shutter_direction
    gs, es = got.stats, exp.stats
    assert (gs.time_of_day, gs.location, gs.weather) == (es.time_of_day, es.location, es.weather)
    assert (gs.time_of_day, gs.location, gs.weather) == (
        segment.time_of_day,
        segment.location,
        segment.weather,
    )
    assert [(c.type, c.count) for c in gs.laser_object_counts] == [
        (c.type, c.count) for c in es.laser_object_counts
    ]
    assert [(c.type, c.count) for c in gs.camera_object_counts] == [
        (c.type, c.count) for c in es.camera_object_counts
    ]


def _compare_label(got: wpb.Label, exp: wpb.Label) -> None:
    assert got.id == exp.id
    assert got.type == exp.type
    for name in BOX_FIELDS:
        assert getattr(got.box, name) == getattr(exp.box, name), name
    for name in METADATA_FIELDS:
        assert getattr(got.metadata, name) == getattr(exp.metadata, name), name
    for name in (
        "detection_difficulty_level",
        "tracking_difficulty_level",
        "num_lidar_points_in_box",
        "num_top_lidar_points_in_box",
        "most_visible_camera_name",
    ):
        assert getattr(got, name) == getattr(exp, name), name


def test_every_frame_reads_back_field_by_field(read, expected) -> None:
    assert len(read) == len(expected) == len(SPLITS) * WORLD["tars"] * WORLD["segments_per_tar"]
    for frames, exp in zip(read, expected, strict=True):
        assert len(frames) == len(exp.frames) == len(exp.segment.frames) == WORLD["frames"]
        for got, want, scene in zip(frames, exp.frames, exp.segment.frames, strict=True):
            _compare_context(got.context, want.context, exp.segment)
            assert got.timestamp_micros == want.timestamp_micros == scene.timestamp_micros
            assert len(got.pose.transform) == 16
            assert list(got.pose.transform) == list(want.pose.transform)
            assert list(got.pose.transform) == scene.ego_pose.ravel().tolist()
            assert [CAMERAS[i.name] for i in got.images] == list(CAMERAS.values())
            for g, w in zip(got.images, want.images, strict=True):
                _compare_image(g, w, scene)
            assert len(got.laser_labels) == len(want.laser_labels)
            for g, w in zip(got.laser_labels, want.laser_labels, strict=True):
                _compare_label(g, w)
            counts = Counter(label.type for label in got.laser_labels)
            assert {c.type: c.count for c in got.context.stats.laser_object_counts} == counts
            # Nothing was written that the comparisons above did not look at.
            assert [f.name for f, _ in got.ListFields()] == [
                "context",
                "timestamp_micros",
                "pose",
                "images",
                "laser_labels",
            ]
            assert got == want


def test_labels_are_not_all_empty(read) -> None:
    # Guards the label comparisons against a world that happens to have nothing to label.
    assert sum(len(f.laser_labels) for frames in read for f in frames) > 0


def test_images_decode_at_the_calibrated_sizes(read) -> None:
    width = WORLD["image_width"]
    for frames in read:
        for frame in frames:
            calibration = {c.name: c for c in frame.context.camera_calibrations}
            for image in frame.images:
                name = CAMERAS[image.name]
                pixels = cv2.imdecode(np.frombuffer(image.image, np.uint8), cv2.IMREAD_COLOR)
                assert pixels is not None, name
                full_w, full_h = FULL_SIZE[name]
                height = round(full_h * width / full_w)
                assert pixels.shape == (height, width, 3), name
                spec = camera_spec(name, width)
                assert (spec.width, spec.height) == (width, height)
                cal = calibration[image.name]
                assert (cal.width, cal.height) == (width, height)
    # 160 px wide: 3:2 front cameras, 1920x886 side cameras.
    assert round(1280 * 160 / 1920) == 107 and round(886 * 160 / 1920) == 74


def test_inspect_json_summarises_each_frame(world, read, capsys) -> None:
    tar = world / "training_0000.tar"
    assert main(["inspect", "--json", str(tar)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    rows = [json.loads(line) for line in out.splitlines()]
    frames = read[0]  # the training tar's only segment
    assert len(rows) == len(frames) == WORLD["frames"]
    for row, frame in zip(rows, frames, strict=True):
        assert set(row) == {"segment", "timestamp_micros", "images", "laser_labels", "pose"}
        assert row["segment"] == frame.context.name
        assert row["timestamp_micros"] == frame.timestamp_micros
        assert row["images"] == {CAMERAS[i.name]: len(i.image) for i in frame.images}
        assert set(row["images"]) == set(CAMERAS.values())
        by_type = Counter(LABEL_TYPES[label.type] for label in frame.laser_labels)
        assert row["laser_labels"] == {name: by_type[name] for name in LABEL_TYPES.values()}
        assert len(row["pose"]) == 16
        assert all(isinstance(v, int | float) for v in row["pose"])
        assert row["pose"] == list(frame.pose.transform)
