"""Human drivers as well: ``drivecast etl --followers all`` makes every vehicle track of a
motion scenario that can give a window a segment of its own, ``<scenario id>/<track id>``, with
that vehicle as the ego (pipelines/waymo/scenarios.py).

A hand-made road checks the rule and the ego swap against numbers worked out by hand; the
synthetic world checks the follower segments against the tracks' own states and against each
other's view, and that identity, the ledger and dead letters work per follower segment as for
the SDC's (resume after a kill: test_womd_shards.py).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivecast.cli import main
from feature_store import store as fstore
from feature_store.datasets import build_dataset
from feature_store.features import FeatureParams, segment_features
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from pipelines.waymo.scenarios import follower_tracks, scenario_segment, scenario_to_records
from tests.pipelines.conftest import store_files, store_snapshot
from tests.pipelines.test_womd import WOMD_TYPES, rows, shard_records, write_records

ROOT = Path(__file__).resolve().parents[2]
NUMBERS = dict(cameras="none", previews=False)
# From the task, not from the code under test: a window is 10 observed + 5 predicted frames.
WINDOW = 15
THETA = 0.6  # the hand-made road's heading (rad): nothing lies along a global axis
LANE_M = 3.7


def run(inputs, store, **kw) -> etl.RunSummary:
    cfg = ETLConfig(input=[str(p) for p in inputs], store=str(store), **{**NUMBERS, **kw})
    return etl.run(cfg)


# ---------------------------------------------------------------------- a hand-made road


def _car(track: wpb.Track, s0: float, d: float, valid) -> None:
    """States of a car driving 10 m/s along the road from ``s0`` (m) at lateral offset ``d``."""
    c, s = math.cos(THETA), math.sin(THETA)
    for k, ok in enumerate(valid):
        along = s0 + 1.0 * k
        track.states.add(center_x=along * c - d * s, center_y=along * s + d * c, center_z=0.5,
                         length=4.5, width=2.0, height=1.5, heading=THETA,
                         velocity_x=10 * c, velocity_y=10 * s, valid=ok)  # fmt: skip


def _road() -> wpb.Scenario:
    """20 steps of 0.1 s: a lead car (id 7) 30 m ahead of the SDC (id 3, index 1), a car (9) 20 m
    behind it, a car (11) in the lane to the left, a car seen for 14 steps (12), one seen for 20
    steps with a gap in the middle (13: 9 + 10 valid), and a pedestrian seen throughout (14)."""
    n = 20
    s = wpb.Scenario(scenario_id="road", timestamps_seconds=[k / 10 for k in range(n)],
                     sdc_track_index=1)  # fmt: skip
    every = [True] * n
    for tid, s0, d, valid, kind in (
        (7, 30.0, 0.0, every, "VEHICLE"),
        (3, 0.0, 0.0, every, "VEHICLE"),
        (9, -20.0, 0.0, every, "VEHICLE"),
        (11, 5.0, LANE_M, every, "VEHICLE"),
        (12, 60.0, 0.0, [k < 14 for k in range(n)], "VEHICLE"),
        (13, -60.0, -LANE_M, [k != 9 for k in range(n)], "VEHICLE"),
        (14, 10.0, 2 * LANE_M, every, "PEDESTRIAN"),
    ):
        _car(s.tracks.add(id=tid, object_type=WOMD_TYPES[kind]), s0, d, valid)
    return s


def test_only_vehicles_with_a_windows_run_of_valid_steps_are_followers():
    # 12 has 14 valid steps, 13 has 19 but no 15 in a row, 14 is no vehicle, 3 is the SDC.
    assert follower_tracks(_road()) == [0, 2, 3]  # ids 7, 9, 11
    s = _road()
    s.tracks[4].states[14].valid = True  # 12: now 15 in a row
    assert follower_tracks(s) == [0, 2, 3, 4]
    assert scenario_segment(s) == "road" and scenario_segment(s, 2) == "road/9"


def test_a_follower_is_the_ego_of_its_frames_and_the_sdc_one_of_its_objects():
    s = _road()
    records = scenario_to_records("road/9", 0, s, ego=2)
    inputs = records.inputs
    assert inputs.timestamp_micros.tolist() == [100_000 * k for k in range(20)]
    c, sn = math.cos(THETA), math.sin(THETA)
    along = -20.0 + np.arange(20)
    np.testing.assert_allclose(records.frame_columns["position_x_m"], along * c, atol=1e-9)
    np.testing.assert_allclose(records.frame_columns["position_y_m"], along * sn, atol=1e-9)
    np.testing.assert_allclose(records.frame_columns["yaw_rad"], THETA, atol=1e-6)
    f = segment_features(inputs, FeatureParams())
    np.testing.assert_allclose(f["speed_long_mps"], 10.0, atol=1e-5)
    np.testing.assert_allclose(f["speed_lat_mps"], 0.0, atol=1e-5)
    # The car ahead of car 9 is the SDC, 20 m ahead in car 9's own vehicle frame.
    assert set(f["front_id"]) == {"3"}
    np.testing.assert_allclose(f["front_dx_m"], 20.0, atol=1e-5)
    np.testing.assert_allclose(f["front_dy_m"], 0.0, atol=1e-5)
    objects = records.object_columns
    assert "9" not in set(objects["object_id"])  # the ego is not its own object
    sdc = objects["object_id"] == "3"
    assert objects["frame_index"][sdc].tolist() == list(range(20))
    np.testing.assert_allclose(objects["center_x_m"][sdc], 20.0, atol=1e-5)
    np.testing.assert_allclose(objects["speed_x_mps"][sdc], 10.0, atol=1e-5)
    # No lidar in the layout: NULL points, never 0.
    points = objects["num_lidar_points_in_box"]
    assert len(points) == len(objects["object_id"]) and points.null_count == len(points)


def test_the_leads_front_car_is_the_short_track_and_the_next_lane_has_none():
    def front(ego):
        records = scenario_to_records("x", 0, _road(), ego=ego)
        return segment_features(records.inputs, FeatureParams())["front_id"].tolist()

    # Car 12 (not a segment: 14 steps) is ahead of the lead while it is seen, then nobody.
    assert front(0) == ["12"] * 14 + [""] * 6
    assert front(3) == [""] * 20  # car 11: its lane is empty ahead (the lead is one lane over)
    assert front(None) == ["7"] * 20  # the SDC's own segment, as before


# ------------------------------------------------------------------- the synthetic world


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """Two synthetic scenarios of 40 steps in one training shard."""
    out = tmp_path_factory.mktemp("followers")
    write_world(out, splits=("training",), layout="womd", tars=1, segments_per_tar=2,
                frames=40, seed=11, image_width=64, cameras="FRONT")  # fmt: skip
    return out


@pytest.fixture(scope="module")
def shard(world) -> Path:
    (path,) = world.glob("training.tfrecord-*")
    return path


@pytest.fixture(scope="module")
def scenarios(shard) -> list[wpb.Scenario]:
    return [wpb.Scenario.FromString(r) for r in shard_records(shard)]


@pytest.fixture(scope="module")
def store(shard, tmp_path_factory) -> Path:
    """An uninterrupted ``--followers all`` run over the shard."""
    out = tmp_path_factory.mktemp("followers_store") / "store"
    assert run([shard], out, followers="all").complete
    return out


def _longest_valid_run(track: wpb.Track) -> int:
    best = now = 0
    for state in track.states:
        now = now + 1 if state.valid else 0
        best = max(best, now)
    return best


def _expected_segments(scenarios) -> set[str]:
    """Counted from the states here (steps are 0.1 s, so a run is consecutive valid states)."""
    out = set()
    for s in scenarios:
        out.add(s.scenario_id)
        for k, t in enumerate(s.tracks):
            vehicle = t.object_type == WOMD_TYPES["VEHICLE"]
            if k != s.sdc_track_index and vehicle and _longest_valid_run(t) >= WINDOW:
                out.add(f"{s.scenario_id}/{t.id}")
    return out


def test_every_vehicle_with_a_window_is_a_segment_and_a_rerun_does_nothing(shard, scenarios, store):
    expected = _expected_segments(scenarios)
    got = {seg for (seg,) in rows(store, "SELECT segment FROM ledger")}
    assert got == expected and len(expected) > len(scenarios) + 5
    short = [t for s in scenarios for t in s.tracks if 0 < _longest_valid_run(t) < WINDOW]
    assert short, "the world has no track too short to be a follower"
    assert rows(store, "SELECT DISTINCT status, split, source FROM ledger") == [
        ("ok", "training", str(shard))
    ]
    assert {seg for (seg,) in rows(store, "SELECT DISTINCT segment FROM frames")} == expected
    before = store_files(store)
    again = run([shard], store, followers="all")
    assert again.plan.nothing_to_do and again.plan.skipped == len(expected)
    assert not again.processed and store_files(store) == before
    # An SDC-only run over the same store finds its segments done and leaves the followers.
    sdc = run([shard], store)
    assert sdc.plan.nothing_to_do and sdc.plan.skipped == len(scenarios)
    assert store_files(store) == before


def _states(scenario: wpb.Scenario, track_id: int):
    """(micros, x, y, speed) of a track's valid states."""
    (track,) = [t for t in scenario.tracks if t.id == track_id]
    out = [(round(scenario.timestamps_seconds[k] * 1e6), st.center_x, st.center_y,
            math.hypot(st.velocity_x, st.velocity_y))
           for k, st in enumerate(track.states) if st.valid]  # fmt: skip
    return [np.array(c) for c in zip(*out, strict=True)]


def test_a_followers_frames_are_its_tracks_states_and_the_sdc_is_among_its_objects(
    scenarios, store
):
    checked = 0
    for s in scenarios:
        sdc_id = str(s.tracks[s.sdc_track_index].id)
        for t in s.tracks:
            segment = f"{s.scenario_id}/{t.id}"
            frames = rows(store, "SELECT timestamp_micros, position_x_m, position_y_m, "
                          "sqrt(speed_long_mps ^ 2 + speed_lat_mps ^ 2) FROM frames "
                          f"WHERE segment = '{segment}' ORDER BY 1")  # fmt: skip
            if not frames:
                continue
            checked += 1
            micros, x, y, speed = _states(s, t.id)
            got = np.array(frames, dtype=float).T
            assert got[0].tolist() == micros.tolist(), segment
            np.testing.assert_allclose(got[1], x, atol=1e-9)
            np.testing.assert_allclose(got[2], y, atol=1e-9)
            np.testing.assert_allclose(got[3], speed, rtol=1e-5, atol=1e-5)
            ids = {i for (i,) in rows(store, "SELECT DISTINCT object_id FROM objects "
                                      f"WHERE segment = '{segment}'")}  # fmt: skip
            assert sdc_id in ids and str(t.id) not in ids, segment
    assert checked > 5
    (counts,) = rows(store, "SELECT count(*), count(num_lidar_points_in_box) FROM objects")
    assert counts[0] > 0 and counts[1] == 0  # no lidar: NULL, never 0


def _global_states(scenario: wpb.Scenario, micros: int) -> dict[str, tuple]:
    """track id -> (x, y, heading, type) of every valid state at that step."""
    k = [round(t * 1e6) for t in scenario.timestamps_seconds].index(micros)
    return {str(t.id): (t.states[k].center_x, t.states[k].center_y, t.states[k].heading,
                        t.object_type)
            for t in scenario.tracks if t.states[k].valid}  # fmt: skip


def test_a_followers_front_car_is_a_vehicle_ahead_where_its_track_is(scenarios, store):
    """Checked from the tracks' global states, put into the follower's own frame here: the
    front car is a vehicle track, ahead of the follower, at the offset the row gives. (Whether
    it is in the lane is the corridor detector's call, checked on the hand-made road: the
    synthetic followers' poses are noisy labels, so their path curvature is too.)"""
    by_id = {s.scenario_id: s for s in scenarios}
    found = rows(store, "SELECT segment, timestamp_micros, front_id, front_dx_m, front_dy_m "
                 "FROM frames WHERE contains(segment, '/') AND front_found")  # fmt: skip
    assert len(found) > 50
    for segment, micros, front, dx_row, dy_row in found:
        scenario_id, ego = segment.split("/")
        states = _global_states(by_id[scenario_id], micros)
        x0, y0, h0, _ = states[ego]
        x1, y1, _, kind = states[front]
        c, s = math.cos(h0), math.sin(h0)
        dx, dy = (x1 - x0) * c + (y1 - y0) * s, -(x1 - x0) * s + (y1 - y0) * c
        assert kind == WOMD_TYPES["VEHICLE"] and dx > 0, (segment, micros, front)
        assert (dx_row, dy_row) == pytest.approx((dx, dy), abs=1e-4), (segment, micros)


def test_the_sdc_and_the_car_behind_it_see_each_other(store):
    """The two views of one pair agree: where a follower's front car is the SDC, the SDC's own
    segment has that follower behind it, at the same distance (centre to centre: the same in
    either car's frame)."""
    pairs = rows(store, """
        SELECT f.segment, f.front_dx_m, f.front_dy_m, o.center_x_m, o.center_y_m
        FROM frames f JOIN objects o
          ON o.segment = split_part(f.segment, '/', 1) AND o.timestamp_micros = f.timestamp_micros
         AND o.object_id = split_part(f.segment, '/', 2)
        WHERE contains(f.segment, '/') AND f.front_id = '0'""")  # fmt: skip
    assert len(pairs) > 20
    for segment, front_dx, front_dy, x, y in pairs:
        assert x < 0, segment
        assert math.hypot(x, y) == pytest.approx(math.hypot(front_dx, front_dy), abs=1e-6)


def test_sdc_first_then_all_adds_only_the_followers(shard, scenarios, store, tmp_path):
    mixed = tmp_path / "store"
    run([shard], mixed)
    sdc_files = store_files(mixed)
    summary = run([shard], mixed, followers="all")
    processed = {r["segment"] for r in summary.processed}
    assert processed and all("/" in seg for seg in processed)
    assert processed == _expected_segments(scenarios) - {s.scenario_id for s in scenarios}
    # The shard is one file per table: rewritten with the followers, its scenarios' rows as
    # they were (test_womd_shards.py), and no other file.
    assert set(store_files(mixed)) == set(sdc_files)
    assert store_snapshot(mixed) == store_snapshot(store)


def test_a_followers_dead_letter_is_named_by_its_segment_and_not_redone(scenarios, tmp_path):
    s = wpb.Scenario()
    s.CopyFrom(scenarios[0])
    k = follower_tracks(s)[0]
    s.tracks[k].states[20].velocity_x = float("nan")
    path = write_records(tmp_path / "in" / "training.tfrecord-00000-of-00001",
                         [s.SerializeToString()])  # fmt: skip
    store = tmp_path / "store"
    run([path], store, followers="all")
    segment = f"{s.scenario_id}/{s.tracks[k].id}"
    letters = rows(store, "SELECT segment, source, record_index, reason FROM dead_letters")
    # The NaN is in an object of every segment but the follower's own too: each names its own.
    assert (segment, str(path), 0) in {r[:3] for r in letters}
    (reason,) = [r[3] for r in letters if r[0] == segment]
    assert f"tracks[{k}].states[20].velocity_x = nan" in reason
    assert rows(store, f"SELECT status FROM ledger WHERE segment = '{segment}'") == [("partial",)]
    before = store_files(store)
    assert run([path], store, followers="all").plan.nothing_to_do
    assert store_files(store) == before


def test_sql_and_dataset_build_see_the_followers(store, capsys):
    assert main(["sql", "--store", str(store),
                 "SELECT count(*) AS n FROM ledger WHERE contains(segment, '/')"]) == 0  # fmt: skip
    n = len([s for s in fstore.read_ledger(str(store)) if "/" in s])
    assert str(n) in capsys.readouterr().out
    built = build_dataset(str(store), "corrected", out_dir=str(store.parent / "datasets"))
    segments = {seg for split in ("train", "val", "test") for seg in built.split_segments(split)}
    assert any("/" in seg for seg in segments)


def test_followers_flag_mistakes_are_one_line(shard, tmp_path, capsys):
    base = ["etl", "--input", str(shard), "--store", str(tmp_path / "s"), "--cameras", "none"]
    assert main([*base, "--followers", "all", "--format", "v1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--followers all" in err[0] and "v1" in err[0]
    with pytest.raises(SystemExit) as exc:
        main([*base, "--followers", "every"])
    assert exc.value.code == 2
    assert not (tmp_path / "s").exists()
