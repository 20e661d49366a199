"""Waymo Motion dataset (WOMD) Scenario shards through the ETL into the same store tables.

Recognition by content (never by name), the SDC's frames, the other tracks as objects, bad
records as dead letters naming file and index, reruns, and the same synthetic world through
both layouts giving the same ``frames`` features.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest

from drivecast.cli import main
from feature_store.catalog import connect
from feature_store.features import FeatureParams, segment_features
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world
from pipelines.waymo.layouts import TF_EXAMPLE, UNKNOWN, V1, WOMD, file_layout
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from pipelines.waymo.scenarios import scenario_to_records
from pipelines.waymo.sources import list_sources
from pipelines.waymo.tfrecord import TFRecordWriter, encode_record, iter_records
from tests.pipelines.conftest import store_files

WORLD = dict(tars=1, segments_per_tar=2, frames=12, seed=11, image_width=64, cameras="FRONT")
NUMBERS_ONLY = dict(cameras="none", previews=False)
# From the format (docs/waymo-format.md), typed out rather than taken from the code under test.
WOMD_TYPES = {"UNSET": 0, "VEHICLE": 1, "PEDESTRIAN": 2, "CYCLIST": 3, "OTHER": 4}
STORE_TYPES = {"UNKNOWN": 0, "VEHICLE": 1, "PEDESTRIAN": 2, "SIGN": 3, "CYCLIST": 4}

# The equality of the two layouts. WOMD stores the heading, sizes and velocities as float32
# (positions as double): a float32 heading moves a box 30 m away by ~1e-6 m, a float32 speed
# of ~20 m/s is off by ~1e-6 m/s and its difference over 0.1 s by ~2e-5 m/s^2. The tolerance
# is |v1 - womd| <= ATOL + RTOL * |v1| per value.
ATOL, RTOL = 1e-4, 1e-5
# Columns the layouts cannot share: context stats and images (WOMD has none), the source file,
# and the front car's own acceleration (v1: Label.Metadata accel; WOMD has no such field, so it
# is the difference of the track's velocities).
# The signal ahead: only WOMD has a map (NULL through v1; checked apart, below).
NOT_COMPARED = {
    "source", "time_of_day", "weather", "location", "num_images",
    "front_accel_long_mps2", "front_accel_lat_mps2", "front_rel_accel_long_mps2",
    "signal_ahead_state", "signal_ahead_dist_m",
}  # fmt: skip
IDS = ("front_id", "paper_front_id")


def run(inputs, store, **kw):
    return etl.run(
        ETLConfig(input=[str(p) for p in inputs], store=str(store), **{**NUMBERS_ONLY, **kw})
    )


def rows(store, sql: str) -> list[tuple]:
    with connect(str(store)) as con:
        return con.execute(sql).fetchall()


def shard_records(path: Path) -> list[bytes]:
    return [bytes(r) for r in iter_records(io.BytesIO(path.read_bytes()), str(path))]


def write_records(path: Path, payloads) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        writer = TFRecordWriter(f)
        for p in payloads:
            writer.write(p)
    return path


@pytest.fixture(scope="module")
def womd_world(tmp_path_factory) -> Path:
    """The tiny world's training split as one motion shard (two scenarios of 12 steps)."""
    out = tmp_path_factory.mktemp("womd")
    write_world(out, splits=("training",), layout="womd", **WORLD)
    return out


@pytest.fixture(scope="module")
def shard(womd_world) -> Path:
    (path,) = womd_world.glob("training.tfrecord-*")
    return path


@pytest.fixture(scope="module")
def scenarios(shard) -> list[wpb.Scenario]:
    return [wpb.Scenario.FromString(r) for r in shard_records(shard)]


def example_record() -> bytes:
    example = wpb.Example()
    for key in ("state/past/x", "state/current/x", "state/future/x", "roadgraph_samples/xyz"):
        example.features.feature[key].SetInParent()
    return example.SerializeToString()


def frame_record(name: str = "seg") -> bytes:
    return wpb.Frame(context=wpb.Context(name=name), timestamp_micros=1).SerializeToString()


# ------------------------------------------------------------------------------ recognition


def test_a_shard_is_one_segment_per_scenario_and_a_rerun_does_nothing(shard, scenarios, tmp_path):
    store = tmp_path / "store"
    summary = run([shard.parent / "training.tfrecord-*"], store)
    ids = sorted(s.scenario_id for s in scenarios)
    assert sorted(r["segment"] for r in summary.processed) == ids
    ledger = rows(store, "SELECT segment, split, source, status FROM ledger ORDER BY 1")
    assert ledger == [(i, "training", str(shard), "ok") for i in ids]
    assert rows(store, "SELECT count(*) FROM dead_letters") == [(0,)]
    before = store_files(store)
    again = run([shard.parent], store)  # the folder names the same shard
    assert again.plan.nothing_to_do and again.plan.skipped == 2 and not again.processed
    assert store_files(store) == before


def test_a_copy_of_a_shard_is_read_once_and_a_forced_v1_run_does_not_stick(shard, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / shard.name).write_bytes(shard.read_bytes())
    (folder / "training.tfrecord-00000-of-00001.copy").write_bytes(shard.read_bytes())
    store = tmp_path / "store"
    run([folder / "*"], store, format="v1")  # every record a dead letter: not a Frame
    assert rows(store, "SELECT DISTINCT status FROM ledger") == [("failed",)]
    summary = run([folder / "*"], store)
    assert sorted(summary.plan.same_sources)[0].endswith(f"an exact copy of {folder / shard.name}")
    assert len(summary.processed) == 2
    assert rows(store, "SELECT count(DISTINCT segment) FROM frames") == [(2,)]
    assert run([folder / "*"], store).plan.nothing_to_do


def test_layouts_are_recognised_by_content_not_by_name(scenarios, tmp_path):
    # A shard's bytes under a perception segment file's name, and Frames under a shard's name.
    womd = write_records(
        tmp_path / "in" / "segment-x_with_camera_labels.tfrecord",
        [s.SerializeToString() for s in scenarios],
    )
    v1 = write_records(tmp_path / "in" / "training.tfrecord-00000-of-00001", [frame_record("f")])
    run([womd, v1], tmp_path / "store")
    got = rows(tmp_path / "store", "SELECT segment, source FROM ledger ORDER BY 1")
    assert got == sorted([(s.scenario_id, str(womd)) for s in scenarios] + [("f", str(v1))])


def test_a_tf_example_file_is_a_dead_letter_naming_its_layout(scenarios, tmp_path):
    examples = write_records(tmp_path / "in" / "training_tfexample.tfrecord-00000-of-00001",
                             [example_record(), example_record()])  # fmt: skip
    good = write_records(tmp_path / "in" / "training.tfrecord-00000-of-00001",
                         [scenarios[0].SerializeToString()])  # fmt: skip
    summary = run([tmp_path / "in"], tmp_path / "store")
    assert [r["segment"] for r in summary.processed] == [scenarios[0].scenario_id]
    letters = rows(tmp_path / "store", "SELECT source, record_index, reason FROM dead_letters")
    assert len(letters) == 1
    source, index, reason = letters[0]
    assert (source, index) == (str(examples), -1)
    assert "tf.Example" in reason and "state/past/x" in reason
    assert good.exists()


def test_bad_records_of_a_shard_cost_only_themselves(scenarios, tmp_path):
    good = [s.SerializeToString() for s in scenarios]
    crc_bad = bytearray(encode_record(good[1]))
    crc_bad[-1] ^= 0xFF  # the data's CRC
    no_sdc = wpb.Scenario(scenario_id="broken", timestamps_seconds=[0.0], sdc_track_index=3)
    no_sdc = no_sdc.SerializeToString()
    payloads = [encode_record(good[0]), encode_record(b"\x08\x96\x01garbage"),
                encode_record(example_record()), encode_record(frame_record()), bytes(crc_bad),
                encode_record(good[1]), encode_record(no_sdc)]  # fmt: skip
    path = tmp_path / "in" / "validation.tfrecord-00000-of-00001"
    path.parent.mkdir()
    path.write_bytes(b"".join(payloads))
    summary = run([path], tmp_path / "store")
    ok = sorted(r["segment"] for r in summary.processed if r["status"] == "ok")
    assert ok == sorted(s.scenario_id for s in scenarios)
    letters = rows(
        tmp_path / "store", "SELECT source, record_index, reason FROM dead_letters ORDER BY 2"
    )
    assert [(s, i) for s, i, _ in letters] == [(str(path), i) for i in (1, 2, 3, 4, 6)]
    reasons = [r for _, _, r in letters]
    assert "neither a Frame nor a Scenario" in reasons[0]
    assert "tf.Example" in reasons[1]
    assert "Frame" in reasons[2] and "not a Scenario" in reasons[2]
    assert "CRC" in reasons[3]
    assert "a Scenario that cannot be read: sdc_track_index 3" in reasons[4]
    splits = rows(tmp_path / "store", "SELECT DISTINCT split FROM frames")
    assert splits == [("validation",)]
    # The rerun reads none of them again, the bad records included.
    assert run([path], tmp_path / "store").plan.nothing_to_do


def test_a_truncated_shard_keeps_its_complete_scenarios(scenarios, tmp_path):
    data = b"".join(encode_record(s.SerializeToString()) for s in scenarios)
    path = tmp_path / "training.tfrecord-00000-of-00001"
    path.write_bytes(data[:-100])
    summary = run([path], tmp_path / "store")
    assert [r["segment"] for r in summary.processed if r["status"] == "ok"] == [
        scenarios[0].scenario_id
    ]
    ((index, reason),) = rows(tmp_path / "store", "SELECT record_index, reason FROM dead_letters")
    assert index == 1 and "truncated" in reason


def test_format_forces_a_layout(shard, tmp_path, capsys):
    # --format v1: a shard's records are not Frames, each a dead letter of its own.
    store = tmp_path / "v1"
    assert main(["etl", "--input", str(shard), "--store", str(store), "--cameras", "none",
                 "--no-previews", "--format", "v1"]) == 0  # fmt: skip
    assert rows(store, "SELECT record_index FROM dead_letters ORDER BY 1") == [(0,), (1,)]
    # --format womd: a perception file's Frames are named as such.
    v1 = write_records(tmp_path / "segment-f_with_camera_labels.tfrecord", [frame_record("f")])
    store = tmp_path / "womd"
    assert main(["etl", "--input", str(v1), "--store", str(store), "--cameras", "none",
                 "--no-previews", "--format", "womd"]) == 0  # fmt: skip
    ((index, reason),) = rows(store, "SELECT record_index, reason FROM dead_letters")
    assert index == 0 and "perception v1 Frame" in reason
    with pytest.raises(SystemExit) as exc:
        main(["etl", "--input", str(v1), "--store", str(store), "--format", "v3"])
    assert exc.value.code == 2


# ---------------------------------------------------------------------------- the SDC frames


def _state(x, y, heading, vx, vy, valid=True, length=4.0) -> wpb.ObjectState:
    return wpb.ObjectState(center_x=x, center_y=y, center_z=0.5, length=length, width=2.0,
                           height=1.5, heading=heading, velocity_x=vx, velocity_y=vy,
                           valid=valid)  # fmt: skip


def _scenario() -> wpb.Scenario:
    """Six uneven steps; the SDC (track 1) invalid at step 3; a car ahead invalid at step 1."""
    t = [0.0, 0.1, 0.2002, 0.3, 0.4, 0.5011]
    s = wpb.Scenario(scenario_id="hand", timestamps_seconds=t, sdc_track_index=1)
    speeds = [10.0, 10.5, 11.0, 0.0, 12.0, 12.4]
    ahead = s.tracks.add(id=7, object_type=WOMD_TYPES["VEHICLE"])
    ahead.states.extend(
        _state(20.0 + 8 * k, 0.0, 0.0, 8.0 + k, 0.0, valid=k != 1) for k in range(6)
    )
    sdc = s.tracks.add(id=3, object_type=WOMD_TYPES["VEHICLE"])
    sdc.states.extend(
        _state(sum(speeds[:k]) * 0.1, 0.0, 0.0, v, 0.0, valid=k != 3) for k, v in enumerate(speeds)
    )
    for code in WOMD_TYPES.values():
        other = s.tracks.add(id=100 + code, object_type=code)
        other.states.extend(
            _state(-30.0, 5.0 * code, 0.5, 1.0, 0.0, valid=k == 0) for k in range(6)
        )
    return s


def test_the_sdc_track_gives_one_frame_per_valid_state():
    records = scenario_to_records("hand", 0, _scenario())
    inputs = records.inputs
    assert inputs.timestamp_micros.tolist() == [0, 100_000, 200_200, 400_000, 501_100]
    f = segment_features(inputs, FeatureParams())
    np.testing.assert_allclose(f["vx"], [10.0, 10.5, 11.0, 12.0, 12.4], rtol=1e-6)
    # Differences over the real steps, and none across the invalid state (step 3).
    np.testing.assert_allclose(
        f["ax"], [0.0, 0.5 / 0.1, 0.5 / 0.1002, 0.0, 0.4 / 0.1011], rtol=1e-5, atol=1e-6
    )
    assert f["run_start"].tolist() == [True, False, False, True, False]
    assert records.frame_columns["position_z_m"].tolist() == [0.5] * 5
    # The car ahead, found by the corridor detector, in the SDC's vehicle frame.
    assert f["front_found"].tolist() == [True, False, True, True, True]
    assert f["front_id"].tolist() == ["7", "", "7", "7", "7"]
    ego_x = inputs.pose[:, 0, 3]
    ahead_x = np.array([20.0, 36.0, 52.0, 60.0])
    np.testing.assert_allclose(f["front_dx_m"][[0, 2, 3, 4]], ahead_x - ego_x[[0, 2, 3, 4]])
    assert records.context == {"time_of_day": "", "weather": "", "location": ""}
    assert not records.rejected


def test_objects_map_types_and_sit_in_the_vehicle_frame():
    records = scenario_to_records("hand", 0, _scenario())
    objects = records.object_columns
    first = objects["frame_index"] == 0
    got = dict(zip(objects["object_id"][first], objects["type"][first], strict=True))
    assert got == {
        "7": STORE_TYPES["VEHICLE"], "100": STORE_TYPES["UNKNOWN"],
        "101": STORE_TYPES["VEHICLE"], "102": STORE_TYPES["PEDESTRIAN"],
        "103": STORE_TYPES["CYCLIST"], "104": STORE_TYPES["UNKNOWN"],
    }  # fmt: skip
    assert "3" not in set(objects["object_id"])  # the SDC is not its own object
    row = int(np.flatnonzero(first & (objects["object_id"] == "103"))[0])
    assert objects["center_x_m"][row] == pytest.approx(-30.0)
    assert objects["center_y_m"][row] == pytest.approx(15.0)
    assert objects["heading_rad"][row] == pytest.approx(0.5, abs=1e-6)
    np.testing.assert_allclose(
        [objects["speed_x_mps"][row], objects["speed_y_mps"][row]], [1.0, 0.0], atol=1e-6
    )
    assert objects["length_m"][row] == pytest.approx(4.0)
    # No lidar in the layout: the points are NULL, never 0 (0 would say the box held none).
    points = objects["num_lidar_points_in_box"]
    assert points.null_count == len(points) == len(objects["object_id"])
    # Track 7 was invalid at step 1: no object there, and its acceleration is not differenced
    # across the gap.
    seven = objects["object_id"] == "7"
    assert objects["frame_index"][seven].tolist() == [0, 2, 3, 4]
    assert objects["accel_x_mps2"][seven][:2].tolist() == [0.0, 0.0]


def test_a_non_finite_state_is_left_out_and_named():
    s = _scenario()
    s.tracks[1].states[4].velocity_x = float("nan")
    records = scenario_to_records("hand", 5, s)
    assert records.inputs.timestamp_micros.tolist() == [0, 100_000, 200_200, 501_100]
    assert "tracks[1].states[4].velocity_x = nan" in records.rejected[5]


# ----------------------------------------------------------------- one world, two layouts


def test_synth_writes_the_world_as_scenarios(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--format", "womd", "--frames", "5",
                 "--segments-per-tar", "2"]) == 0  # fmt: skip
    shards = sorted(p.name for p in tmp_path.glob("*.tfrecord-*"))
    assert shards == ["training.tfrecord-00000-of-00001", "validation.tfrecord-00000-of-00001"]
    assert len(list((tmp_path / "truth").glob("*.parquet"))) == 4
    scenario = wpb.Scenario.FromString(shard_records(tmp_path / shards[0])[0])
    assert len(scenario.timestamps_seconds) == 5
    assert len(scenario.tracks[scenario.sdc_track_index].states) == 5


def _without_yaw_rate(tar: Path, out: Path) -> Path:
    """The tar's segments with ``Velocity.w_z`` cleared: WOMD has no yaw rate, so the two
    layouts are compared with the same information (the yaw rate then comes from the poses)."""
    import tarfile

    out.mkdir()
    members = {}
    with tarfile.open(tar) as t:
        for m in t.getmembers():
            frames = [wpb.Frame.FromString(r) for r in iter_records(t.extractfile(m), m.name)]
            for f in frames:
                for image in f.images:
                    image.velocity.ClearField("w_z")
            members[m.name] = b"".join(encode_record(f.SerializeToString()) for f in frames)
    path = out / tar.name
    with tarfile.open(path, "w") as t:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return path


def test_one_world_gives_the_same_frames_through_v1_and_womd(tiny_training, shard, tmp_path):
    v1_tar = _without_yaw_rate(tiny_training / "training_0000.tar", tmp_path / "v1")
    run([v1_tar], tmp_path / "store_v1")
    run([shard], tmp_path / "store_womd")
    sql = "SELECT * FROM frames ORDER BY segment, timestamp_micros"
    with connect(str(tmp_path / "store_v1")) as con:
        a = con.execute(sql).fetch_df()
    with connect(str(tmp_path / "store_womd")) as con:
        b = con.execute(sql).fetch_df()
    assert len(a) == len(b) == 24 and list(a.columns) == list(b.columns)
    assert a["front_found"].any()
    id_map: dict[str, str] = {}
    compared = 0
    for col in a.columns:
        if col in NOT_COMPARED:
            continue
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if col in IDS:  # v1 label ids are strings, WOMD track ids integers: one-to-one
            for p, q in zip(x, y, strict=True):
                assert (p == "") == (q == "")
                if p:
                    assert id_map.setdefault(p, q) == q
            continue
        if col == "pose":
            x, y = np.stack(x), np.stack(y)
        if x.dtype.kind == "f" or col == "pose":
            np.testing.assert_allclose(y, x, rtol=RTOL, atol=ATOL, err_msg=col)
        else:
            assert (x == y).all(), col
        compared += 1
    assert len(set(id_map.values())) == len(id_map)
    assert compared == len(a.columns) - len(NOT_COMPARED) - len(IDS)
    # The front car's own acceleration (not compared): differenced, finite.
    assert np.isfinite(b["front_accel_long_mps2"]).all()
    # The signal ahead: NULL without a map, a value for every frame of a scenario.
    assert a["signal_ahead_state"].isna().all() and a["signal_ahead_dist_m"].isna().all()
    assert b["signal_ahead_dist_m"].notna().all()
    assert rows(tmp_path / "store_v1", "SELECT count(*) FROM signals") == [(0,)]


# --------------------------------------------------------------------- lanes and signals

# A world whose drives come up to lights (one segment of seed 5 has a light change ahead).
SIGNAL_WORLD = dict(tars=1, segments_per_tar=4, frames=80, seed=5, image_width=64, cameras="FRONT")


@pytest.fixture(scope="module")
def signal_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("womd_signals")
    write_world(out, splits=("training",), layout="womd", **SIGNAL_WORLD)
    return out


@pytest.fixture(scope="module")
def signal_store(signal_world, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("womd_signals_store") / "store"
    run([signal_world / "training.tfrecord-00000-of-00001"], store)
    return store


def _on_polyline(point, polyline) -> float:
    """Distance (m) from ``point`` to the nearest vertex of ``polyline``."""
    return min(math.hypot(point.x - p.x, point.y - p.y) for p in polyline)


def test_synth_writes_lane_polylines_and_the_lights_states(signal_world):
    (shard,) = signal_world.glob("training.tfrecord-*")
    scenarios = [wpb.Scenario.FromString(r) for r in shard_records(shard)]
    lit = 0
    for s in scenarios:
        lanes = {f.id: f.lane for f in s.map_features if f.WhichOneof("feature_data") == "lane"}
        assert lanes and all(len(lane.polyline) >= 2 for lane in lanes.values())
        assert all(e in lanes for lane in lanes.values() for e in lane.exit_lanes)
        # The car drives on a lane of the map: its first position is on some polyline.
        sdc = s.tracks[s.sdc_track_index].states[0]
        nearest = min(
            _on_polyline(wpb.MapPoint(x=sdc.center_x, y=sdc.center_y), lane.polyline)
            for lane in lanes.values()
        )
        assert nearest < 2.0
        assert len(s.dynamic_map_states) == len(s.timestamps_seconds)
        for step in s.dynamic_map_states:
            for ls in step.lane_states:
                lit += 1
                # A controlled lane crosses a junction; its stop point is where it starts.
                assert ls.lane in lanes
                first = lanes[ls.lane].polyline[0]
                assert math.hypot(ls.stop_point.x - first.x, ls.stop_point.y - first.y) < 1e-6
                assert ls.state in (
                    wpb.TrafficSignalLaneState.LANE_STATE_GO,
                    wpb.TrafficSignalLaneState.LANE_STATE_CAUTION,
                    wpb.TrafficSignalLaneState.LANE_STATE_STOP,
                )
    assert lit > 0


def test_the_signals_table_holds_every_lane_state(signal_world, signal_store):
    (shard,) = signal_world.glob("training.tfrecord-*")
    want = []
    for s in (wpb.Scenario.FromString(r) for r in shard_records(shard)):
        for t, step in zip(s.timestamps_seconds, s.dynamic_map_states, strict=True):
            names = wpb.TrafficSignalLaneState.State
            want += [(s.scenario_id, round(t * 1e6), ls.lane,
                      names.Name(ls.state).removeprefix("LANE_STATE_"),
                      ls.stop_point.x, ls.stop_point.y) for ls in step.lane_states]  # fmt: skip
    got = rows(
        signal_store,
        "SELECT segment, timestamp_micros, lane_id, CAST(state AS VARCHAR), stop_point_x_m, "
        "stop_point_y_m FROM signals ORDER BY ALL",
    )
    assert got == sorted(want) and got
    assert rows(signal_store, "SELECT DISTINCT split FROM signals") == [("training",)]


def test_the_signal_ahead_is_the_worlds_light(signal_world, signal_store):
    """``signal_ahead_*`` against the simulator's truth: the light ahead's state and the
    distance of its stop line from the car's front bumper. The features measure from the
    vehicle frame's origin (under the rear axle), ``EGO_LENGTH_M / 2 + EGO_CENTER_AHEAD_M``
    behind the bumper (stretched by the lane's curvature: well under the tolerance here)."""
    import pyarrow.parquet as pq

    from feature_store.signals import RANGE_M
    from pipelines.synthetic.ego import EGO_CENTER_AHEAD_M, EGO_LENGTH_M

    bumper = EGO_LENGTH_M / 2 + EGO_CENTER_AHEAD_M
    level = {"green": 0, "yellow": 1, "red": 2}
    got = rows(
        signal_store,
        "SELECT segment, frame_index, signal_ahead_state, signal_ahead_dist_m FROM frames",
    )
    truth = {p.stem: pq.read_table(p).to_pylist() for p in (signal_world / "truth").glob("*")}
    compared = stopped = 0
    for segment, index, state, dist in got:
        t = truth[segment][index]
        want = t["light_distance_m"] + bumper
        if math.isnan(t["light_distance_m"]):
            # No light within 150 m of the bumper, so none within 150 m of the origin, but
            # the one the bumper has just passed and the origin not yet.
            assert (state, dist) == (0, RANGE_M) or dist < bumper + 0.5, (segment, index)
            continue
        if want >= RANGE_M - 0.5 or dist < bumper + 0.5:
            continue  # at either end of the range the two measures see different lights
        assert dist == pytest.approx(want, abs=0.5), (segment, index)
        assert state == level[t["light_state_ahead"]], (segment, index)
        compared += 1
        stopped += state == 2
    assert compared >= 50 and stopped > 0


def test_the_womd_recipe_adds_the_signal_to_the_corrected_one(signal_store):
    from feature_store.datasets import build_dataset
    from feature_store.recipes import get_recipe

    womd, corrected = get_recipe("womd"), get_recipe("corrected")
    assert womd.inputs == corrected.inputs + ("signal_ahead_state", "signal_ahead_dist_m")
    built = build_dataset(str(signal_store), "womd", out_dir=str(signal_store.parent / "ds"))
    names = built.feature_names
    assert names[: len(womd.inputs)] == list(womd.inputs)
    x, _ = built.numpy("train")
    assert len(x) and np.isfinite(x).all()
    dist = x[:, :, names.index("signal_ahead_dist_m")]
    assert dist.max() <= 150.0 and dist.min() < 150.0  # some window sees a light


def test_a_files_layout_is_its_first_readable_record(scenarios, tmp_path):
    garbage = b"\x08\x96\x01garbage"
    cases = {
        "a": ([garbage, scenarios[0].SerializeToString()], WOMD),
        "b": ([example_record()], TF_EXAMPLE),
        "c": ([garbage, frame_record()], V1),
        "d": ([garbage] * 5 + [frame_record()], UNKNOWN),  # the v1 reader names each record
    }
    for name, (payloads, layout) in cases.items():
        (source,) = list_sources(str(write_records(tmp_path / f"{name}.tfrecord", payloads)))
        assert file_layout(source) == layout, name
