"""The Beam ETL end to end on the synthetic world: store contents, reruns, resume, bad input."""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from feature_store import schema
from feature_store import store as fstore
from feature_store.catalog import connect
from feature_store.features import FeatureParams, segment_features
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.embedding.decode import decode_reduced, image_sha256
from pipelines.waymo.calibration import camera_tables
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import camera_images, frames_to_records
from pipelines.waymo.sources import list_sources
from pipelines.waymo.tfrecord import encode_record, iter_records
from pipelines.work_items import source_split
from tests.pipelines.conftest import store_files

EMBED = dict(cameras="FRONT", embedding_model="resnet18", weights="random", batch_size=8)


def config(inputs, store, **kw) -> ETLConfig:
    return ETLConfig(input=[str(p) for p in inputs], store=str(store), **{**EMBED, **kw})


def table_rows(store, table: str, order: str) -> list[tuple]:
    cols = ", ".join(c for c in schema_of(table).names)
    return connect(str(store)).execute(f"SELECT {cols} FROM {table} ORDER BY {order}").fetchall()


TABLES = (schema.FRAMES, schema.OBJECTS, schema.IMAGES, schema.EMBEDDINGS, schema.CALIBRATIONS,
          schema.CAMERA_BOXES)  # fmt: skip
# Rows that two stores of the same input hold alike (embeddings: compared with a tolerance).
SAME_ROWS = (("frames", "segment, timestamp_micros"), ("objects", "1, 2, 5"),
             ("calibrations", "1, 2"), ("camera_boxes", "1, 2, 5, 6"))  # fmt: skip


def schema_of(name: str) -> schema.Table:
    return {t.name: t for t in TABLES}[name]


@pytest.fixture(scope="module")
def etl_store(small_world, tmp_path_factory):
    """The small world with FRONT embedded, and how often each image's bytes were decoded."""
    store = tmp_path_factory.mktemp("store")
    decodes: Counter[str] = Counter()

    def counted(data, *args, **kwargs):
        decodes[image_sha256(data)] += 1
        return decode_reduced(data, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:  # the in-process runner decodes in this process
        mp.setattr("pipelines.previews.decode_reduced", counted)
        mp.setattr("pipelines.embedding.decode.decode_reduced", counted)
        summary = etl.run(config([small_world / "*.tar"], store))
    summary.decodes = decodes
    return store, summary


@pytest.mark.slow
def test_run_fills_every_table(etl_store, small_world):
    store, summary = etl_store
    con = connect(str(store))
    n_sources = len(list_sources(str(small_world / "*.tar")))
    assert n_sources == 4
    ledger = con.execute("SELECT status, n_frames FROM ledger").fetchall()
    assert ledger == [("ok", 24)] * 4
    assert con.execute("SELECT count(*) FROM frames").fetchall()[0][0] == 4 * 24
    splits = dict(con.execute("SELECT split, count(*) FROM frames GROUP BY 1").fetchall())
    assert splits == {"training": 48, "validation": 48}
    cams = dict(con.execute("SELECT camera, count(*) FROM images GROUP BY 1").fetchall())
    assert cams == {c: 96 for c in etl.CAMERA_CHOICES["all"]}
    emb = con.execute(
        "SELECT camera, count(*), min(len(embedding)), max(len(embedding)) FROM embeddings "
        "GROUP BY 1"
    ).fetchall()
    assert emb == [("FRONT", 96, 512, 512)]
    assert summary.embedded == 96
    assert summary.frames == 96 and summary.complete
    # every FRONT image's embedding row points at its own image by content hash
    joined = con.execute(
        "SELECT count(*) FROM images i JOIN embeddings e USING (segment, timestamp_micros, camera)"
        " WHERE i.image_sha256 = e.image_sha256"
    ).fetchall()[0][0]
    assert joined == 96
    assert con.execute("SELECT count(*) FROM dead_letters").fetchall()[0][0] == 0
    model_ids = {r[0] for r in con.execute("SELECT DISTINCT model_id FROM embeddings").fetchall()}
    assert model_ids == {summary.plan.model_id} and "random" in summary.plan.model_id
    cals = con.execute("SELECT camera, count(*) FROM calibrations GROUP BY 1").fetchall()
    assert sorted(cals) == [(c, 4) for c in sorted(etl.CAMERA_CHOICES["all"])]
    boxes = con.execute("SELECT count(DISTINCT segment), count(*) FROM camera_boxes").fetchall()
    assert boxes[0][0] == 4 and boxes[0][1] > 100


@pytest.mark.slow
def test_each_image_is_decoded_once(etl_store, small_world):
    """An embedded image was decoded twice: for its preview, then for its embedding."""
    _, summary = etl_store
    jpegs = [
        jpeg
        for source in list_sources(str(small_world / "*.tar"))
        for _, frame in read_frames(source)
        for _, jpeg in camera_images(frame)
    ]
    assert len(jpegs) == 4 * 24 * 5
    assert summary.decodes == Counter(image_sha256(j) for j in jpegs)


@pytest.mark.slow
def test_rerun_does_nothing_and_rewrites_nothing(etl_store, small_world):
    store, _ = etl_store
    before = store_files(store)
    for table in ("calibrations", "camera_boxes", "images/split=training/camera=FRONT"):
        assert sum(f.startswith(table + "/") for f in before) == 4 - 2 * ("FRONT" in table)
    rows = table_rows(store, "frames", "segment, timestamp_micros")
    summary = etl.run(config([small_world / "*.tar"], store))
    assert summary.plan.nothing_to_do
    assert summary.processed == []
    assert store_files(store) == before
    assert table_rows(store, "frames", "segment, timestamp_micros") == rows


@pytest.mark.slow
def test_pipeline_features_equal_the_pure_functions(etl_store, small_world):
    store, _ = etl_store
    source = list_sources(str(small_world / "training_0000.tar"))[0]
    records = frames_to_records("x", list(read_frames(source)))
    expected = segment_features(records.inputs, FeatureParams(tolerance_m=1.0))
    segment = next(read_frames(source))[1].context.name
    table = pq.read_table(
        fstore.segment_file(str(store), schema.FRAMES, segment, {"split": "training"})
    )
    assert table.num_rows == records.inputs.n_frames
    for name, values in expected.items():
        got = table.column(name).to_numpy(zero_copy_only=False)
        if values.dtype.kind in "fc":
            np.testing.assert_array_equal(got, values, err_msg=name)
        else:
            assert list(got) == list(values), name


@pytest.mark.slow
def test_pipeline_camera_tables_equal_the_function(etl_store, small_world):
    store, _ = etl_store
    for source in list_sources(str(small_world / "*.tar")):
        indexed = list(read_frames(source))
        segment = indexed[0][1].context.name
        expected = camera_tables(frames_to_records(segment, indexed), [f for _, f in indexed], 224)
        assert expected.problems == []
        split = {"split": source_split(source, None)}
        for table, cols in ((schema.CALIBRATIONS, expected.calibrations),
                            (schema.CAMERA_BOXES, expected.camera_boxes)):  # fmt: skip
            got = pq.read_table(fstore.segment_file(str(store), table, segment, split)).to_pydict()
            assert sorted(got) == sorted(cols), table.name
            for name, values in cols.items():
                assert got[name] == np.asarray(values).tolist(), f"{table.name}.{name}"


@pytest.mark.slow
def test_new_tar_processes_only_its_segments(world_copy, tmp_path):
    store = tmp_path / "store"
    first = [world_copy / "training_0000.tar"]
    etl.run(config(first, store, cameras="none"))
    before = store_files(store)
    summary = etl.run(config([world_copy / "*.tar"], store, cameras="none"))
    assert len(summary.plan.to_process) == 2 and summary.plan.skipped == 2
    after = store_files(store)
    assert {k: v for k, v in after.items() if k in before} == before


@pytest.mark.slow
def test_a_moved_tar_is_not_reprocessed_and_a_segment_twice_is_read_once(world_copy, tmp_path):
    store = tmp_path / "store"
    etl.run(config([world_copy / "training_0000.tar"], store, cameras="none"))
    before = store_files(store)
    moved = tmp_path / "mounted-elsewhere"
    moved.mkdir()
    shutil.move(world_copy / "training_0000.tar", moved / "training_0000.tar")
    summary = etl.run(config([moved / "training_0000.tar"], store, cameras="none"))
    assert summary.plan.nothing_to_do and summary.plan.skipped == 2
    assert store_files(store) == before

    both = tmp_path / "both"
    cfg = config([moved / "training_0000.tar", world_copy / "*.tar"], both, cameras="none")
    (world_copy / "training_0000.tar").symlink_to(moved / "training_0000.tar")
    summary = etl.run(cfg)
    assert len(summary.plan.to_process) == 4 and len(summary.plan.same_sources) == 2
    assert connect(str(both)).execute("SELECT count(*) FROM frames").fetchall()[0][0] == 4 * 24
    out = io.StringIO()
    etl.print_summary(summary, cfg, out=out)
    assert out.getvalue().count("not read, the same bytes as a source read") == 2


def _member_bytes(tar_path: Path) -> list[tuple[str, bytes]]:
    with tarfile.open(tar_path) as tar:
        return [(m.name, tar.extractfile(m).read()) for m in tar.getmembers()]


@pytest.mark.slow
def test_corrupt_and_truncated_inputs_land_in_dead_letters(world_copy, tmp_path):
    (name, data), (name2, data2) = _member_bytes(world_copy / "training_0000.tar")
    records = list(iter_records(io.BytesIO(data), name))
    # a flipped byte inside record 3's data: that record is rejected, the rest goes on
    damaged = bytearray(b"".join(encode_record(r) for r in records))
    offset = sum(len(encode_record(r)) for r in records[:3]) + 12 + 40
    damaged[offset] ^= 0xFF
    bad = tmp_path / "bad" / "training_0099.tar"
    bad.parent.mkdir()
    with tarfile.open(bad, "w") as tar:
        for member, payload in ((name, bytes(damaged)), (name2, data2[: len(data2) // 2])):
            info = tarfile.TarInfo(member)
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))
    store = tmp_path / "store"
    cfg = config([bad, world_copy / "validation_0000.tar"], store, cameras="none")
    summary = etl.run(cfg)
    con = connect(str(store))
    letters = con.execute("SELECT source, record_index, stage, reason FROM dead_letters").fetchall()
    flipped = [r for r in letters if r[0].endswith(name)]
    assert [(r[1], r[2]) for r in flipped] == [(3, "read")] and "CRC" in flipped[0][3]
    truncated = [r for r in letters if r[0].endswith(name2)]
    assert len(truncated) == 1 and "truncated" in truncated[0][3]
    assert all(str(bad) in r[0] for r in letters)
    frames = dict(con.execute("SELECT segment, count(*) FROM frames GROUP BY 1").fetchall())
    assert len(frames) == 4  # both damaged segments kept their good frames; validation whole
    assert frames[_ctx(records[0])] == 23 and min(frames.values()) < 23
    assert etl.run_dead_letters(summary, cfg) == 2
    assert etl.dead_letter_count(str(store)) == 2


def _ctx(record: bytes) -> str:
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame

    return Frame.FromString(record).context.name


@pytest.mark.slow
def test_strict_exits_non_zero_on_dead_letters(tmp_path, world_copy):
    from drivecast.cli import main

    (name, data), _ = _member_bytes(world_copy / "training_0000.tar")
    bad = tmp_path / "segment-broken_with_camera_labels.tfrecord"
    bad.write_bytes(data[: len(data) - 10])
    store = tmp_path / "store"
    args = ["etl", "--input", str(bad), "--store", str(store), "--cameras", "none"]
    assert main(args) == 0
    assert main([*args, "--strict", "--force"]) == 1


def _etl_until_embedding(world: Path, store: Path, **popen) -> subprocess.Popen:
    """``drivecast etl`` of ``world`` (FRONT embedded) in a process of its own, returned once
    its first embeddings file is written (or it ended, or 240 s passed), to be stopped then."""
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", str(world / "*.tar"),
           "--store", str(store), "--cameras", "FRONT", "--embedding-model", "resnet18",
           "--weights", "random", "--batch-size", "8"]  # fmt: skip
    proc = subprocess.Popen(cmd, **popen)
    embeddings = store / "embeddings"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if embeddings.is_dir() and any(embeddings.rglob("*.parquet")):
            break
        time.sleep(0.02)
    return proc


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_store(small_world, tmp_path, etl_store):
    """Killed while embedding: segments whose embedded previews are not all written are
    pending (their ledger rows exist), and the rerun makes the store an uninterrupted run's."""
    reference, _ = etl_store
    store = tmp_path / "store"
    proc = _etl_until_embedding(small_world, store, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)  # fmt: skip
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cfg = config([small_world / "*.tar"], store)
    done_before = len(etl.plan(cfg).done)
    assert done_before < 4, "the run finished before it could be killed"
    assert len(fstore.read_ledger(str(store))) > done_before  # rows whose previews are missing
    summary = etl.run(cfg)
    assert summary.complete and len(summary.plan.to_process) == 4 - done_before
    for table, order in (*SAME_ROWS, ("images", "segment, timestamp_micros, camera")):
        assert table_rows(store, table, order) == table_rows(reference, table, order), table
    order = "segment, timestamp_micros, camera"
    got, want = table_rows(store, "embeddings", order), table_rows(reference, "embeddings", order)
    assert [r[:5] for r in got] == [r[:5] for r in want]
    np.testing.assert_allclose([r[5] for r in got], [r[5] for r in want], atol=1e-5)
    assert not [p for p in store_files(store) if ".tmp-" in p]


@pytest.mark.slow
def test_multi_process_runner_equals_in_process(small_world, tmp_path, etl_store):
    store = tmp_path / "mp"
    beam_args = ["--runner=DirectRunner", "--direct_running_mode=multi_processing",
                 "--direct_num_workers=2"]  # fmt: skip
    etl.run(config([small_world / "*.tar"], store, cameras="none", beam_args=beam_args))
    reference, _ = etl_store
    for table, order in SAME_ROWS:
        assert table_rows(store, table, order) == table_rows(reference, table, order), table


def test_a_second_run_on_a_busy_store_stops_at_once(small_training, tmp_path):
    store = tmp_path / "store"
    with etl.store_lock(str(store)), pytest.raises(etl.StoreBusy, match="another drivecast etl"):
        etl.run(config([small_training / "*.tar"], store, cameras="none"))
    assert not (store / "ledger").exists()


@pytest.mark.slow
def test_a_changed_split_moves_the_segment_without_duplicates(world_copy, tmp_path):
    (name, data), _ = _member_bytes(world_copy / "training_0000.tar")
    seg_file = tmp_path / name
    seg_file.write_bytes(data)
    store = tmp_path / "store"
    etl.run(config([seg_file], store, cameras="none", split="training"))
    summary = etl.run(config([seg_file], store, cameras="none", split="validation"))
    assert len(summary.plan.to_process) == 1
    con = connect(str(store))
    assert con.execute("SELECT DISTINCT split FROM frames").fetchall() == [("validation",)]
    assert con.execute("SELECT count(*) FROM frames").fetchall()[0][0] == 24
    assert con.execute("SELECT DISTINCT split FROM objects").fetchall() == [("validation",)]


@pytest.mark.slow
def test_a_bad_record_is_one_dead_letter_even_when_images_are_embedded(
    world_copy, tmp_path, inputs
):
    (name, data), _ = _member_bytes(world_copy / "training_0000.tar")
    frames = inputs.frames(data)
    front = next(im for im in frames[3].images if im.name == 1)
    front.image = front.image[:-500]  # an embedded camera's JPEG that does not decode
    bad = inputs.segment_file(tmp_path, frames[0].context.name, frames)
    bad.write_bytes(bad.read_bytes()[:-10])  # and the last record is truncated
    store = tmp_path / "store"
    cfg = config([bad], store)
    summary = etl.run(cfg)  # FRONT embedded with resnet18
    assert etl.run_dead_letters(summary, cfg) == 2
    assert etl.dead_letter_count(str(store)) == 2
    letters = (
        connect(str(store))
        .execute("SELECT record_index, stage FROM dead_letters ORDER BY 1")
        .fetchall()
    )
    assert letters == [(3, "images"), (23, "read")]
    assert summary.embedded == 22 and summary.complete
    # a rerun after the same run finds nothing to do: the broken record is not re-queued
    assert etl.run(config([bad], store)).plan.nothing_to_do


def test_a_bad_setting_is_a_clear_error_naming_it(small_training, tmp_path, capsys):
    from drivecast.cli import main

    args = ["etl", "--input", str(small_training / "training_0000.tar"), "--store", str(tmp_path)]
    assert main([*args, "--split", "val"]) == 2
    assert "split" in capsys.readouterr().err


@pytest.mark.slow
def test_no_previews_touches_only_the_embedded_cameras_images(small_world, tmp_path, etl_store):
    reference, _ = etl_store
    numbers = tmp_path / "numbers"
    etl.run(config([small_world / "*.tar"], numbers, cameras="none", previews=False))
    front = tmp_path / "front"
    etl.run(config([small_world / "*.tar"], front, previews=False))
    images = "SELECT camera, count(*) FROM images GROUP BY 1"
    assert connect(str(numbers)).execute(images).fetchall() == []
    assert connect(str(front)).execute(images).fetchall() == [("FRONT", 96)]
    for table, order in SAME_ROWS:  # boxes in preview pixels also without previews
        assert table_rows(numbers, table, order) == table_rows(reference, table, order), table
    front_rows = "SELECT * FROM images WHERE camera = 'FRONT' ORDER BY segment, frame_index"
    assert (
        connect(str(front)).execute(front_rows).fetchall()
        == connect(str(reference)).execute(front_rows).fetchall()
    )
    # a later run that wants every camera's previews reprocesses (previews decide `images`)
    summary = etl.run(config([small_world / "*.tar"], numbers, cameras="none"))
    assert len(summary.plan.to_process) == 4
    assert len(connect(str(numbers)).execute(images).fetchall()) == 5
    # the segment stage's previews of a camera it does not embed are the embedding stage's
    # of the same camera embedded, byte for byte
    assert (
        connect(str(numbers)).execute(front_rows).fetchall()
        == connect(str(reference)).execute(front_rows).fetchall()
    )


def test_cli_flags_reach_the_config():
    from drivecast.cli import build_parser
    from pipelines.etl_cli import config_from_args

    args = build_parser("etl").parse_args(
        ["etl", "--input", "x.tar", "--no-previews", "--cameras", "none", "--preview-width", "96"]
    )
    cfg = config_from_args(args)
    assert (cfg.previews, cfg.cameras, cfg.preview_width) == (False, "none", 96)
    assert config_from_args(build_parser("etl").parse_args(["etl", "--input", "x"])).previews
    both = build_parser("etl").parse_args(["etl", "--input", "a", "b", "--input", "c"])
    assert config_from_args(both).input == ["a", "b", "c"]  # a repeated flag adds, never replaces


@pytest.mark.slow
def test_an_embedded_cameras_previews_are_part_of_the_segment(tiny_world, tmp_path, snapshot):
    """The embedding stage writes them; deleting one makes its segment pending, and the rerun
    makes the previews again without embedding anything again (the cache)."""
    store = tmp_path / "store"
    cfg = config([tiny_world / "*.tar"], store)
    assert etl.run(cfg).complete
    before = snapshot(store, ("frames", "images", "camera_boxes"))
    n_embeddings = connect(str(store)).execute("SELECT count(*) FROM embeddings").fetchall()
    segment = sorted(fstore.read_ledger(str(store)))[0]
    (front,) = fstore.segment_files(str(store), schema.IMAGES, segment)
    os.remove(front)
    summary = etl.run(cfg)
    assert [w.segment for w in summary.plan.work] == [segment]
    assert summary.complete and summary.embedded == 0
    assert snapshot(store, ("frames", "images", "camera_boxes")) == before
    assert connect(str(store)).execute("SELECT count(*) FROM embeddings").fetchall() == n_embeddings


@pytest.mark.slow
def test_an_image_that_cannot_be_embedded_is_a_letter_not_a_failure_of_every_run(
    tiny_world, tmp_path, monkeypatch, capsys
):
    """Its preview decoded, its embedding did not: the unit was missing and every run exited 1."""
    from drivecast.cli import main
    from pipelines.embedding.decode import ImageDecodeError, decode_image

    store = tmp_path / "store"
    args = ["etl", "--input", str(tiny_world / "training_0000.tar"), "--store", str(store)]
    assert main([*args, "--cameras", "none"]) == 0  # FRONT previewed, not embedded
    source = list_sources(str(tiny_world / "training_0000.tar"))[0]
    bad = image_sha256(camera_images(list(read_frames(source))[4][1], ["FRONT"])[0][1])

    def refuse(data, size, name="<bytes>"):
        if image_sha256(data) == bad:
            raise ImageDecodeError(name, "the decoder refuses it (test)")
        return decode_image(data, size, name)

    monkeypatch.setattr("pipelines.embedding.batch.decode_image", refuse)
    embed = [*args, "--cameras", "FRONT", "--embedding-model", "resnet18", "--weights", "random"]
    assert main(embed) == 0
    assert "missing" not in capsys.readouterr().out
    letters = (
        connect(str(store))
        .execute("SELECT source, record_index, stage FROM dead_letters")
        .fetchall()
    )
    assert letters == [(source.display, 4, "embed")]
    assert main(embed) == 0 and main([*embed, "--strict"]) == 0  # nothing to do: not judged
    assert "embedding units still missing" not in capsys.readouterr().out


@pytest.mark.slow
def test_ctrl_c_while_embedding_is_one_line_and_130_and_the_rerun_resumes(
    small_world, tmp_path, etl_store
):
    """Issue 20, item 10: a SIGINT during embedding printed Beam's log lines, a traceback and
    ``error: RuntimeError: KeyboardInterrupt``, exit 1. Now one line, exit 130; the same
    command then finishes the store as an uninterrupted run would have."""
    reference, _ = etl_store
    store = tmp_path / "store"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = _etl_until_embedding(small_world, store, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    cfg = config([small_world / "*.tar"], store)
    assert len(etl.plan(cfg).done) < 4, "the run finished before it could be interrupted"
    lines = [ln for ln in err.splitlines() if not ln.startswith("[drivecast etl]")]
    assert proc.returncode == 130, err
    assert lines == ["drivecast etl: interrupted"], err
    summary = etl.run(cfg)
    assert summary.complete
    for table, order in SAME_ROWS:
        assert table_rows(store, table, order) == table_rows(reference, table, order), table


def test_weights_that_cannot_load_leave_no_store_folder(small_training, tmp_path, capsys):
    """Issue 20, item 14: a run stopped by its weights left a store folder holding only
    ``.etl.lock``; nothing is created before the run can start."""
    from drivecast.cli import main

    bad = tmp_path / "weights.pt"
    bad.write_text("not a state dict")
    store = tmp_path / "store"
    args = ["etl", "--input", str(small_training / "*.tar"), "--store", str(store),
            "--cameras", "FRONT", "--weights", str(bad)]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"drivecast etl: --weights {bad}: not a state dict"), err
    assert not store.exists()
