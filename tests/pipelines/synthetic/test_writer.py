"""Tests of the Frame builder (labels.py) and the tar + sidecar writer (writer.py)."""

from __future__ import annotations

import math
import re
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.synthetic.cameras import camera_rig
from pipelines.synthetic.labels import LABEL_RANGE_M, LabelNoise, segment_frames
from pipelines.synthetic.scene import TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE, SceneFrame
from pipelines.synthetic.world import simulate_segment
from pipelines.synthetic.writer import TRUTH_SCHEMA, read_truth, truth_table, write_world
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from pipelines.waymo.tfrecord import iter_records

MEMBER = re.compile(r"^segment-\d{19}_\d+_\d{3}_\d+_\d{3}_with_camera_labels\.tfrecord$")


def flat_render(frame: SceneFrame, road, rig, time_of_day: str, weather: str) -> dict[str, bytes]:
    """A stand-in renderer: a grey JPEG of each camera's size."""
    out = {}
    for c in rig:
        ok, buf = cv2.imencode(".jpg", np.full((c.height, c.width, 3), 90, np.uint8))
        assert ok
        out[c.name] = buf.tobytes()
    return out


def _frames_of(tar_path: Path) -> dict[str, list[wpb.Frame]]:
    out = {}
    with tarfile.open(tar_path) as tar:
        for m in tar.getmembers():
            records = iter_records(tar.extractfile(m), m.name)
            out[m.name] = [wpb.Frame.FromString(r) for r in records]
    return out


@pytest.fixture(scope="module")
def exact_frames():
    seg = simulate_segment(3, 6)
    rig = camera_rig(64)
    rng = np.random.default_rng(0)
    frames = list(segment_frames(seg, rig, flat_render, rng, LabelNoise.none()))
    return seg, rig, frames


def test_frame_pose_time_and_context(exact_frames) -> None:
    seg, rig, frames = exact_frames
    assert len(frames) == len(seg.frames)
    for msg, scene in zip(frames, seg.frames, strict=True):
        assert msg.timestamp_micros == scene.timestamp_micros
        np.testing.assert_array_equal(np.reshape(msg.pose.transform, (4, 4)), scene.ego_pose)
        ctx = msg.context
        assert ctx.name == seg.context_name
        assert ctx.stats.time_of_day == seg.time_of_day
        assert ctx.stats.weather == seg.weather and ctx.stats.location == seg.location
        assert [c.name for c in ctx.camera_calibrations] == [1, 2, 3, 4, 5]
        for cal, spec in zip(ctx.camera_calibrations, rig, strict=True):
            assert (cal.width, cal.height) == (spec.width, spec.height)
            assert list(cal.intrinsic) == spec.intrinsic
            np.testing.assert_array_equal(
                np.reshape(cal.extrinsic.transform, (4, 4)), spec.extrinsic
            )
        counts = {c.type: c.count for c in ctx.stats.laser_object_counts}
        for t in set(counts) | {lab.type for lab in msg.laser_labels}:
            assert counts.get(t, 0) == sum(lab.type == t for lab in msg.laser_labels)


def test_camera_images_carry_global_velocity_and_pose(exact_frames) -> None:
    seg, rig, frames = exact_frames
    for msg, scene in zip(frames, seg.frames, strict=True):
        assert [im.name for im in msg.images] == [c.camera_id for c in rig]
        for im, spec in zip(msg.images, rig, strict=True):
            img = cv2.imdecode(np.frombuffer(im.image, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape[:2] == (spec.height, spec.width)
            v = im.velocity
            np.testing.assert_allclose([v.v_x, v.v_y, v.v_z], scene.ego_velocity, atol=1e-5)
            assert v.w_z == pytest.approx(scene.ego_yaw_rate)
            assert im.pose_timestamp == pytest.approx(scene.timestamp_micros / 1e6)
            np.testing.assert_array_equal(np.reshape(im.pose.transform, (4, 4)), scene.ego_pose)
        # Speed is along the car's heading: the velocity is in the global frame, not the
        # vehicle frame (where it would be ~(v, 0)).
        heading = math.atan2(scene.ego_pose[1, 0], scene.ego_pose[0, 0])
        v = msg.images[0].velocity
        if math.hypot(v.v_x, v.v_y) > 1.0:
            assert math.atan2(v.v_y, v.v_x) == pytest.approx(heading, abs=0.05)


def test_laser_labels_are_the_scene_in_the_vehicle_frame(exact_frames) -> None:
    seg, _, frames = exact_frames
    n_labels = 0
    for msg, scene in zip(frames, seg.frames, strict=True):
        inv = np.linalg.inv(scene.ego_pose)
        rot = scene.ego_pose[:3, :3]
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        by_id = {a.id: a for a in scene.actors}
        for lab in msg.laser_labels:
            a = by_id[lab.id]
            n_labels += 1
            local = inv @ np.append(a.center, 1.0)
            b = lab.box
            np.testing.assert_allclose([b.center_x, b.center_y, b.center_z], local[:3], atol=1e-9)
            assert (b.length, b.width, b.height) == pytest.approx(
                (a.length_m, a.width_m, a.height_m)
            )
            rel = (a.heading_rad - yaw + math.pi) % (2 * math.pi) - math.pi
            assert b.heading == pytest.approx(rel, abs=1e-9) and -math.pi <= b.heading < math.pi
            m = lab.metadata
            np.testing.assert_allclose(
                [m.speed_x, m.speed_y, m.speed_z], rot.T @ a.velocity, atol=1e-9
            )
            np.testing.assert_allclose(
                [m.accel_x, m.accel_y, m.accel_z], rot.T @ a.accel, atol=1e-9
            )
            assert lab.type == a.type and len(lab.id) == 22
        # Without noise every object within range is labelled, and nothing beyond it.
        in_range = {
            a.id
            for a in scene.actors
            if np.hypot(*(inv @ np.append(a.center, 1.0))[:2]) <= LABEL_RANGE_M
        }
        assert {lab.id for lab in msg.laser_labels} == in_range
    assert n_labels > 0


def test_label_noise_is_small_and_some_labels_go_missing() -> None:
    seg = simulate_segment(0, 60)
    rig = camera_rig(64, "FRONT")
    frames = list(segment_frames(seg, rig, flat_render, np.random.default_rng(1)))
    errors, expected, got = [], 0, 0
    types = set()
    for msg, scene in zip(frames, seg.frames, strict=True):
        inv = np.linalg.inv(scene.ego_pose)
        local = {a.id: (inv @ np.append(a.center, 1.0))[:3] for a in scene.actors}
        expected += sum(np.hypot(*p[:2]) <= LABEL_RANGE_M for p in local.values())
        got += len(msg.laser_labels)
        for lab in msg.laser_labels:
            b = lab.box
            errors.append(np.hypot(b.center_x - local[lab.id][0], b.center_y - local[lab.id][1]))
            types.add(lab.type)
    assert 0.0 < np.median(errors) < 0.3
    assert 0.005 < 1 - got / expected < 0.1
    assert {TYPE_VEHICLE, TYPE_SIGN} <= types or {TYPE_VEHICLE, TYPE_PEDESTRIAN} <= types


@pytest.mark.slow
def test_write_world_layout_sidecar_and_byte_identical(tmp_path: Path) -> None:
    kwargs = dict(tars=2, segments_per_tar=2, frames=3, seed=5, image_width=64, render=flat_render)
    paths = write_world(tmp_path / "a", **kwargs)
    again = write_world(tmp_path / "b", **kwargs)
    names = [p.relative_to(tmp_path / "a").as_posix() for p in paths]
    assert names[:4] == [
        "training_0000.tar",
        "training_0001.tar",
        "validation_0000.tar",
        "validation_0001.tar",
    ]
    assert all(n.startswith("truth/") and n.endswith(".parquet") for n in names[4:])
    assert len(names) == 4 + 8
    for p, q in zip(paths, again, strict=True):
        assert p.read_bytes() == q.read_bytes(), p.name
    assert sorted(x.name for x in (tmp_path / "a").iterdir()) == sorted(
        [
            "truth",
            "training_0000.tar",
            "training_0001.tar",
            "validation_0000.tar",
            "validation_0001.tar",
        ]
    )

    truth = read_truth(tmp_path / "a")
    assert truth.schema.remove_metadata() == TRUTH_SCHEMA.remove_metadata()
    rows = truth.to_pylist()
    seen_contexts = set()
    for tar_path in paths[:4]:
        with tarfile.open(tar_path) as tar:
            members = tar.getmembers()
            assert len(members) == 2
            for m in members:
                assert MEMBER.match(m.name) and m.isfile()
                assert (m.mtime, m.uid, m.gid, m.uname, m.gname) == (0, 0, 0, "", "")
        split = tar_path.name.split("_")[0]
        for name, frames in _frames_of(tar_path).items():
            ctx = name[len("segment-") : -len("_with_camera_labels.tfrecord")]
            seen_contexts.add(ctx)
            assert len(frames) == 3 and {f.context.name for f in frames} == {ctx}
            mine = [r for r in rows if r["segment"] == ctx]
            assert [r["frame_index"] for r in mine] == [0, 1, 2]
            assert [r["timestamp_micros"] for r in mine] == [f.timestamp_micros for f in frames]
            assert {r["split"] for r in mine} == {split}
            for r, f in zip(mine, frames, strict=True):
                if r["lead_id"]:
                    assert r["lead_gap_m"] > 0
                v = f.images[0].velocity
                assert math.hypot(v.v_x, v.v_y) == pytest.approx(r["speed_mps"], abs=1e-4)
    assert len(seen_contexts) == 8
    one = read_truth(tmp_path / "a" / "truth" / f"{sorted(seen_contexts)[0]}.parquet")
    assert one.num_rows == 3


def test_other_seed_other_world_and_front_only(tmp_path: Path) -> None:
    a = write_world(
        tmp_path / "a",
        segments_per_tar=1,
        frames=2,
        seed=0,
        image_width=64,
        cameras="FRONT",
        render=flat_render,
    )
    b = write_world(
        tmp_path / "b",
        segments_per_tar=1,
        frames=2,
        seed=1,
        image_width=64,
        cameras="FRONT",
        render=flat_render,
    )
    assert a[0].read_bytes() != b[0].read_bytes()
    (frames,) = _frames_of(a[0]).values()
    for f in frames:
        assert [im.name for im in f.images] == [wpb.CameraName.FRONT]
        assert [c.name for c in f.context.camera_calibrations] == [wpb.CameraName.FRONT]


def test_default_renderer_is_wired_in(tmp_path: Path) -> None:
    paths = write_world(tmp_path, segments_per_tar=1, frames=1, image_width=96)
    (frames,) = _frames_of(paths[0]).values()
    sizes = {
        im.name: cv2.imdecode(np.frombuffer(im.image, np.uint8), cv2.IMREAD_COLOR).shape
        for im in frames[0].images
    }
    assert sizes[wpb.CameraName.FRONT] == (64, 96, 3)
    assert sizes[wpb.CameraName.SIDE_LEFT] == (44, 96, 3)
    # Not a flat image: the scene was drawn.
    front = next(im for im in frames[0].images if im.name == wpb.CameraName.FRONT)
    assert cv2.imdecode(np.frombuffer(front.image, np.uint8), cv2.IMREAD_COLOR).std() > 5


def test_write_world_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="frames"):
        write_world(tmp_path, frames=0, render=flat_render)
    with pytest.raises(ValueError, match="cameras"):
        write_world(tmp_path, cameras="REAR", render=flat_render)


def test_sidecar_carries_the_cue_flags_and_what_the_policy_reacts_to() -> None:
    seg = simulate_segment(6, 120, scenario="light_change")
    table = truth_table(seg, "training").to_pydict()
    t = seg.truth
    for name in ("cue_light", "cue_far_queue", "cue_indicator", "cue_brake_light"):
        assert table[name] == getattr(t, name).tolist()
    assert table["policy_reacting_to"] == t.policy_reacting_to
    assert any(table["cue_light"]) and "light" in table["policy_reacting_to"]


def test_one_split_only_writes_the_same_bytes_as_the_whole_world(tmp_path: Path) -> None:
    kwargs = dict(tars=1, segments_per_tar=2, frames=2, seed=3, image_width=32, render=flat_render)
    whole = write_world(tmp_path / "all", **kwargs)
    train = write_world(tmp_path / "train", splits=("training",), **kwargs)
    assert [p.name for p in train if p.suffix == ".tar"] == ["training_0000.tar"]
    assert len(train) == 3  # the tar and its two segments' sidecars
    assert (tmp_path / "train/training_0000.tar").read_bytes() == (
        tmp_path / "all/training_0000.tar"
    ).read_bytes()
    assert len(whole) == 6
    with pytest.raises(ValueError, match="splits"):
        write_world(tmp_path / "x", splits=("testing",), **kwargs)


def test_worker_processes_write_the_same_world(tmp_path: Path) -> None:
    """--workers 2 writes the same files, byte for byte, in the same order as one process, and
    still reports one progress line per segment."""
    kwargs = dict(tars=2, segments_per_tar=2, frames=3, seed=5, image_width=64, cameras="FRONT",
                  render=flat_render)  # fmt: skip
    lines: list[str] = []
    one = write_world(tmp_path / "a", **kwargs)
    two = write_world(tmp_path / "b", workers=2, progress=lines.append, **kwargs)
    assert [p.relative_to(tmp_path / "b") for p in two] == [
        p.relative_to(tmp_path / "a") for p in one
    ]
    for p, q in zip(one, two, strict=True):
        assert p.read_bytes() == q.read_bytes(), p.name
    assert [line.split(":")[0] for line in lines] == [f"segment {i}/8" for i in range(1, 9)]
