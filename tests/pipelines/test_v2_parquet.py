"""Waymo perception v2 (Parquet components) through the ETL: the join, the quirks of real
files, missing components, identity and reruns, and the same world through v1 and v2."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from feature_store import kinematics, schema
from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.v2_writer import write_world_v2
from pipelines.waymo import v2
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import frame_values
from pipelines.waymo.sources import list_sources, scan_inputs
from tests.pipelines.conftest import TINY_WORLD

# The equality of v1 and v2 stores: float columns within float32's precision (a v2 file may
# store a declared double as float32), everything else exactly.
RTOL, ATOL = 1e-6, 1e-6
COMPARED = (schema.FRAMES, schema.OBJECTS, schema.CAMERA_BOXES, schema.CALIBRATIONS)


@pytest.fixture(scope="module")
def v2_training(tmp_path_factory) -> Path:
    """TINY_WORLD's training split (the ``tiny_training`` tar's segments) as v2 components."""
    out = tmp_path_factory.mktemp("v2_world")
    write_world_v2(out, splits=("training",), **TINY_WORLD)
    return out / "training"


@pytest.fixture
def v2_copy(v2_training, tmp_path) -> Path:
    """A private copy of the v2 folder, for tests that remove or change components."""
    out = tmp_path / "training"
    shutil.copytree(v2_training, out)
    return out


def run(inputs, store, **kw):
    kw = {"cameras": "none", **kw}
    cfg = ETLConfig(input=[str(p) for p in inputs], store=str(store), **kw)
    return etl.run(cfg)


def rows(store, table: schema.Table) -> list[tuple]:
    cols = [c for c in table.names if c != schema.SOURCE.name]  # the file's name differs
    q = f"SELECT {', '.join(f'{chr(34)}{c}{chr(34)}' for c in cols)} FROM {table.name}"
    with connect(str(store)) as con:
        return sorted(con.execute(q).fetchall(), key=lambda r: repr(r[:3]))


def assert_same_rows(a: list[tuple], b: list[tuple], table: str) -> None:
    assert len(a) == len(b), table
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(ra, rb, strict=True):
            if isinstance(x, float) or isinstance(y, float):
                assert x == pytest.approx(y, rel=RTOL, abs=ATOL, nan_ok=True), (table, ra, rb)
            elif isinstance(x, (list, tuple)):
                np.testing.assert_allclose(np.array(x, float), np.array(y, float), RTOL, ATOL)
            else:
                assert x == y, (table, ra, rb)


def letters(store) -> list[dict]:
    with connect(str(store)) as con:
        cur = con.execute("SELECT source, record_index, stage, reason FROM dead_letters")
        keys = ("source", "record_index", "stage", "reason")
        return [dict(zip(keys, r, strict=True)) for r in cur.fetchall()]


def rewrite(path: Path, fn) -> None:
    pq.write_table(fn(pq.read_table(path)), path)


# --------------------------------------------------------------------------- the layout


def test_v2_folder_is_recognised_by_content_one_source_per_segment(v2_training, tmp_path):
    sources = list_sources([str(v2_training)])
    assert len(sources) == 2 and all(isinstance(s, v2.ComponentSource) for s in sources)
    assert {c for c, _, _ in sources[0].components} == set(v2.COMPONENTS)
    # the same folder names holding files without the key columns: not v2
    fake = tmp_path / "fake"
    (fake / "vehicle_pose").mkdir(parents=True)
    pq.write_table(pa.table({"x": [1]}), fake / "vehicle_pose" / "a.parquet")
    assert not v2.is_component_root(str(fake))
    with pytest.raises(FileNotFoundError):
        scan_inputs([str(fake)])


def test_the_join_gives_the_v1_frames_plain_values(tiny_training, v2_training):
    """Every v2 frame (pose, labels with speed and acceleration, camera velocity, number of
    images, context) and the calibrations are what the v1 reader makes of the same frames."""
    (tar,) = tiny_training.glob("*.tar")
    by_segment = {}
    for source in list_sources([str(tar)]):
        indexed = list(read_frames(source))
        by_segment[indexed[0][1].context.name] = indexed
    for source in list_sources([str(v2_training)]):
        read = v2.read_segment(source)
        assert read.problems == []
        v1_frames = by_segment[read.segment]
        assert len(read.frames) == len(v1_frames)
        for (_, got), (_, frame) in zip(read.frames, v1_frames, strict=True):
            want = frame_values(frame)
            assert got.timestamp_micros == want.timestamp_micros
            assert got.pose == want.pose
            np.testing.assert_array_equal(got.velocity, want.velocity)
            assert got.label_ids == want.label_ids and got.labels == want.labels
            assert got.num_images == want.num_images and got.context == want.context
        cals = v1_frames[0][1].context.camera_calibrations
        assert [c.name for c in read.calibrations] == [c.name for c in cals]
        assert read.calibrations[0].intrinsic == tuple(cals[0].intrinsic)


EMBED = dict(cameras="FRONT", embedding_model="resnet18", weights="random", batch_size=8)


def test_the_same_world_through_v1_and_v2_gives_the_same_rows(tiny_training, v2_training, tmp_path):
    """frames, objects, camera_boxes (and calibrations, images) as v1's, within RTOL/ATOL."""
    s1 = run([tiny_training / "*.tar"], tmp_path / "v1")
    s2 = run([v2_training], tmp_path / "v2")
    assert len(s1.processed) == len(s2.processed) == 2
    for table in (*COMPARED, schema.IMAGES):
        a, b = rows(tmp_path / "v1", table), rows(tmp_path / "v2", table)
        assert a, table.name
        assert_same_rows(a, b, table.name)
    assert letters(tmp_path / "v2") == []


@pytest.mark.slow
def test_the_same_world_embedded_through_v1_and_v2(tiny_training, v2_training, tmp_path):
    """FRONT embedded: the v2 images go through the embedding stage (its previews and vectors)
    as the v1 ones do."""
    s1 = run([tiny_training / "*.tar"], tmp_path / "v1", **EMBED)
    s2 = run([v2_training], tmp_path / "v2", **EMBED)
    assert len(s1.processed) == len(s2.processed) == 2
    assert_same_rows(rows(tmp_path / "v1", schema.IMAGES), rows(tmp_path / "v2", schema.IMAGES),
                     "images")  # fmt: skip
    q = "SELECT image_sha256, embedding FROM embeddings ORDER BY image_sha256"
    with connect(str(tmp_path / "v1")) as c1, connect(str(tmp_path / "v2")) as c2:
        e1, e2 = c1.execute(q).fetchall(), c2.execute(q).fetchall()
    assert [r[0] for r in e1] == [r[0] for r in e2] and len(e1) == 2 * TINY_WORLD["frames"]
    np.testing.assert_allclose([r[1] for r in e1], [r[1] for r in e2], rtol=1e-5, atol=1e-5)
    assert letters(tmp_path / "v2") == []


def _real_file_quirks(folder: Path) -> None:
    """The v2 files as published ones: the pose transform stored as float32 and
    ``key.camera_name`` as the camera's name."""
    col = v2.column_name(v2.VEHICLE_POSE, v2.POSE_FIELD)
    for path in (folder / v2.VEHICLE_POSE).glob("*.parquet"):
        rewrite(
            path,
            lambda t: t.set_column(
                t.schema.get_field_index(col), col, t.column(col).cast(pa.list_(pa.float32()))
            ),
        )
    names = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}

    def as_names(t):
        i = t.schema.get_field_index(v2.CAMERA_KEY)
        return t.set_column(
            i, v2.CAMERA_KEY, pa.array([names[c] for c in t.column(i).to_pylist()], pa.string())
        )

    for component in (v2.CAMERA_IMAGE, v2.CAMERA_CALIBRATION):
        for path in (folder / component).glob("*.parquet"):
            rewrite(path, as_names)


def test_float32_transforms_and_camera_names_as_strings_are_read(tiny_training, v2_copy, tmp_path):
    _real_file_quirks(v2_copy)
    pose = pq.read_schema(next((v2_copy / v2.VEHICLE_POSE).glob("*.parquet")))
    assert pose.field(v2.column_name(v2.VEHICLE_POSE, v2.POSE_FIELD)).type.value_type == "float"
    source = list_sources([str(v2_copy)])[0]
    read = v2.read_segment(source)
    assert read.problems == []
    assert [c.name for c in read.calibrations] == [1]  # FRONT, from the string
    assert all(f.num_images == 1 and np.isfinite(f.velocity).all() for _, f in read.frames)
    assert {cam for _, _, cam, _ in v2.camera_images(source)} == {"FRONT"}
    run([tiny_training / "*.tar"], tmp_path / "v1")
    run([v2_copy], tmp_path / "v2")
    assert letters(tmp_path / "v2") == []
    for table in (*COMPARED, schema.IMAGES):
        # positions are hundreds of metres: float32 keeps them to ~1e-5 m, well inside
        # these checks; anything derived (front car, boxes) is the same
        a, b = rows(tmp_path / "v1", table), rows(tmp_path / "v2", table)
        assert len(a) == len(b) > 0
        assert_float32_close(a, b, table.name)


def assert_float32_close(a, b, table):
    for ra, rb in zip(a, b, strict=True):
        for x, y in zip(ra, rb, strict=True):
            if isinstance(x, float):
                assert x == pytest.approx(y, rel=1e-4, abs=1e-3, nan_ok=True), (table, ra, rb)
            elif isinstance(x, (list, tuple)):
                np.testing.assert_allclose(np.array(x, float), np.array(y, float), 1e-4, 1e-3)
            else:
                assert x == y, (table, ra, rb)


# ------------------------------------------------------------------- missing components


def test_a_segment_without_vehicle_pose_is_a_dead_letter_naming_it(v2_copy, tmp_path):
    first, second = list_sources([str(v2_copy)])
    os.remove(first.file(v2.VEHICLE_POSE))
    summary = run([v2_copy], tmp_path / "store")
    status = {r["segment"]: r["status"] for r in summary.processed}
    assert status == {first.context: "failed", second.context: "ok"}
    (letter,) = [d for d in letters(tmp_path / "store") if first.context in d["source"]]
    assert "vehicle_pose" in letter["reason"] and letter["record_index"] == -1
    assert letter["source"] == first.display
    assert run([v2_copy], tmp_path / "store").plan.nothing_to_do  # failed: not retried


def test_without_camera_image_the_velocity_comes_from_the_poses(v2_copy, tmp_path):
    source = list_sources([str(v2_copy)])[0]
    read = v2.read_segment(source)
    camera = {f.timestamp_micros: f.velocity for _, f in read.frames}
    os.remove(source.file(v2.CAMERA_IMAGE))
    run([v2_copy], tmp_path / "store")
    q = ("SELECT timestamp_micros, pose, vx, vy, vz, num_images FROM frames WHERE segment = ? "
         "ORDER BY timestamp_micros")  # fmt: skip
    with connect(str(tmp_path / "store")) as con:
        t = con.execute(q, [source.context]).fetchall()
        n_images = con.execute(
            "SELECT count(*) FROM images WHERE segment = ?", [source.context]
        ).fetchone()[0]
    ts = np.array([r[0] for r in t])
    pose = np.array([r[1] for r in t], dtype=float).reshape(-1, 4, 4)
    v = np.array([r[2:5] for r in t])
    np.testing.assert_allclose(v, kinematics.velocity_from_pose(ts, pose), rtol=1e-12)
    # position differences over the real steps (backward: dt = 0.1 s; the synthetic cars
    # accelerate at a few m/s^2) are the cameras' velocity to within a few tenths of a m/s
    step = (ts[1:] - ts[:-1]) * 1e-6
    np.testing.assert_allclose(v[1:, :2], (pose[1:, :2, 3] - pose[:-1, :2, 3]) / step[:, None])
    assert np.abs(v - np.array([camera[x] for x in ts])).max() < 0.5
    assert all(r[5] == 0 for r in t) and n_images == 0
    assert letters(tmp_path / "store") == []


def test_without_lidar_box_no_objects_and_no_front_car(v2_copy, tmp_path):
    source = list_sources([str(v2_copy)])[0]
    os.remove(source.file(v2.LIDAR_BOX))
    run([v2_copy], tmp_path / "store")
    with connect(str(tmp_path / "store")) as con:
        n_objects = con.execute(
            "SELECT count(*) FROM objects WHERE segment = ?", [source.context]
        ).fetchone()[0]
        fronts = con.execute(
            "SELECT count(*) FROM frames WHERE segment = ? AND front_id <> ''", [source.context]
        ).fetchone()[0]
        n_frames = con.execute(
            "SELECT count(*) FROM frames WHERE segment = ?", [source.context]
        ).fetchone()[0]
    assert n_objects == 0 and fronts == 0 and n_frames == TINY_WORLD["frames"]


def test_rows_of_another_segment_in_a_component_cost_only_themselves(v2_copy, tmp_path):
    source = list_sources([str(v2_copy)])[0]

    def renamed(t):
        names = t.column(v2.SEGMENT_KEY).to_pylist()
        names[0] = "someone_else"
        return t.set_column(0, v2.SEGMENT_KEY, pa.array(names, pa.string()))

    rewrite(Path(source.file(v2.LIDAR_BOX)), renamed)
    read = v2.read_segment(source)
    (problem,) = read.problems
    assert "lidar_box" in problem[2] and "someone_else" in problem[2]
    assert len(read.frames) == TINY_WORLD["frames"]


# ------------------------------------------------------------------ identity and reruns


def test_rerun_does_no_work_and_a_changed_component_is_pending_again(v2_copy, tmp_path):
    store = tmp_path / "store"
    first = run([v2_copy], store)
    assert len(first.processed) == 2
    before = {p: os.stat(p).st_mtime_ns for p in store.rglob("*.parquet")}
    again = run([v2_copy], store)
    assert again.plan.nothing_to_do and again.processed == []
    assert {p: os.stat(p).st_mtime_ns for p in store.rglob("*.parquet")} == before
    # a moved folder is the same sources (identity: component names, sizes, mtimes)
    moved = tmp_path / "moved" / "training"
    shutil.copytree(v2_copy, moved, copy_function=shutil.copy2)
    assert run([moved], store).plan.nothing_to_do
    # a component file that changed makes its segment (only) pending again
    source = list_sources([str(v2_copy)])[0]
    path = Path(source.file(v2.STATS))
    rewrite(
        path,
        lambda t: t.set_column(
            t.schema.get_field_index(v2.column_name(v2.STATS, "weather")),
            v2.column_name(v2.STATS, "weather"),
            pc.utf8_upper(t.column(v2.column_name(v2.STATS, "weather"))),
        ),
    )
    changed = run([v2_copy], store)
    assert [r["segment"] for r in changed.processed] == [source.context]


def test_a_component_file_that_is_not_parquet_costs_only_itself(v2_copy, tmp_path):
    source = list_sources([str(v2_copy)])[0]
    Path(source.file(v2.LIDAR_BOX)).write_bytes(b"not parquet at all")
    summary = run([v2_copy], tmp_path / "store")
    assert sorted(r["status"] for r in summary.processed) == ["ok", "ok"]
    (letter,) = letters(tmp_path / "store")
    assert letter["source"] == source.file(v2.LIDAR_BOX) and "lidar_box" in letter["reason"]
    with connect(str(tmp_path / "store")) as con:
        n = con.execute("SELECT count(*) FROM objects WHERE segment = ?", [source.context])
        assert n.fetchone()[0] == 0


def test_synth_format_v2_then_etl_over_its_split_folders(tmp_path, capsys):
    from drivecast.cli import main

    out = tmp_path / "world"
    argv = ["synth", "--out", str(out), "--format", "v2", "--segments-per-tar", "1",
            "--frames", "3", "--image-width", "32", "--cameras", "FRONT"]  # fmt: skip
    assert main(argv) == 0
    assert "2 segments" in capsys.readouterr().out
    assert {p.name for p in (out / "training").iterdir()} == set(v2.COMPONENTS)
    store = tmp_path / "store"
    argv = ["etl", "--input", str(out), "--store", str(store), "--cameras", "none"]
    assert main(argv) == 0
    with connect(str(store)) as con:
        splits = con.execute("SELECT split, count(*) FROM frames GROUP BY 1 ORDER BY 1")
        assert splits.fetchall() == [("training", 3), ("validation", 3)]


def test_inspect_refuses_a_v2_folder_in_one_line(v2_training, capsys):
    from drivecast.cli import main

    assert main(["inspect", str(v2_training)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "perception v2" in err[0]


def test_one_run_reads_v1_womd_and_v2_and_format_restricts_it(v2_training, tmp_path):
    from pipelines.synthetic.writer import TRUTH_DIR, write_world

    # Other seeds: other segment names (one world in two layouts is one segment's two sources).
    v1_world = write_world(tmp_path / "v1", **dict(TINY_WORLD, seed=21))
    v1_tar = [p for p in v1_world if p.parent.name != TRUTH_DIR][0]
    womd = write_world(tmp_path / "womd", layout="womd", **dict(TINY_WORLD, seed=31))
    shard = [p for p in womd if p.parent.name != TRUTH_DIR][0]
    n_v2 = len(list_sources([str(v2_training)]))
    # auto: each input by its content, all three layouts into one store.
    summary = run([v2_training, v1_tar, shard], tmp_path / "auto")
    statuses = [r["status"] for r in summary.processed]
    assert statuses == ["ok"] * (n_v2 + 2 + 2) and not letters(tmp_path / "auto")
    # v2: only the v2 segments; each TFRecord input is a letter naming the format.
    summary = run([v2_training, v1_tar, shard], tmp_path / "v2", format="v2")
    assert [r["status"] for r in summary.processed] == ["ok"] * n_v2
    reasons = {d["source"]: d["reason"] for d in letters(tmp_path / "v2")}
    assert len(reasons) == 1 + 2 and all("--format v2" in r for r in reasons.values())
    # v1: a v2 segment is not read, a letter each naming the format.
    summary = run([v2_training], tmp_path / "v1", format="v1")
    assert not [r for r in summary.processed if r["status"] == "ok"]
    got = letters(tmp_path / "v1")
    assert len(got) == n_v2 and all("--format v1" in d["reason"] for d in got)
