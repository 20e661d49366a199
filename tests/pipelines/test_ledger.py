"""The ledger (pipelines/ledger.py): when a segment is done, and how the segment stage's commit,
its failures and the embedding stage's images files keep that true after any fault."""

from __future__ import annotations

import errno
import os

import pyarrow.parquet as pq

from feature_store import schema
from feature_store import store as fstore
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.ledger import (
    FAILED,
    OK,
    RETRY,
    SEGMENT_TABLES,
    files_present,
    is_done,
    ledger_row,
)
from pipelines.segment_stage import embed_units, process_segment
from pipelines.waymo.sources import SegmentSource, list_sources
from pipelines.work_items import SegmentWork


def stage(store, **kw):
    return etl.stage_config(ETLConfig(input=["x"], store=str(store), cameras="none", **kw))


def test_a_row_is_done_only_for_this_source_config_and_split_with_every_file_present(tmp_path):
    cfg = ETLConfig(input=["x"], store=str(tmp_path), cameras="none")
    source = SegmentSource("/data/training_0000.tar", "segment-1.tfrecord", 512, 1000, 7)
    frames = "frames/split=training/s.parquet"
    (tmp_path / "frames" / "split=training").mkdir(parents=True)
    (tmp_path / frames).write_bytes(b"")
    row = {"source_fingerprint": source.fingerprint, "other_sources": ["copy@0+1000:7"],
           "config_hash": cfg.features_hash(), "split": "training", "files": [frames]}  # fmt: skip
    assert is_done(cfg, row, source, []) and is_done(cfg, row, source, ["copy@0+1000:7"])
    assert not is_done(cfg, None, source, [])
    assert not is_done(cfg, row, source._replace(size=999), [])  # the source changed
    assert not is_done(cfg, row, source, ["other@0+5:1"])  # a source not set aside before
    assert not is_done(cfg, {**row, "config_hash": "another"}, source, [])
    assert not is_done(cfg, {**row, "split": "validation"}, source, [])
    assert not is_done(cfg, {**row, "files": None}, source, [])  # a row from before files
    os.remove(tmp_path / frames)
    assert not files_present(str(tmp_path), row) and not is_done(cfg, row, source, [])
    assert files_present(str(tmp_path), {**row, "files": []})  # a failed segment holds none


def test_a_good_segment_commits_every_table_and_its_ledger_row(tiny_training, tmp_path):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    cfg = stage(tmp_path / "store")
    outcome = process_segment(source, cfg)
    assert outcome.status == OK and outcome.n_frames == 12 and outcome.n_records == 12
    assert outcome.n_images == 12 and outcome.cameras == {"FRONT": 12}
    assert outcome.source_fingerprint == source.fingerprint and outcome.split == "training"
    expect = {
        f"frames/split=training/{outcome.segment}.parquet",
        f"objects/split=training/{outcome.segment}.parquet",
        f"images/split=training/camera=FRONT/{outcome.segment}.parquet",
        f"calibrations/split=training/{outcome.segment}.parquet",
        f"camera_boxes/split=training/{outcome.segment}.parquet",
    }
    assert set(outcome.files) == expect
    assert (
        pq.read_table(
            tmp_path / "store" / f"frames/split=training/{outcome.segment}.parquet"
        ).num_rows
        == 12
    )
    (row,) = fstore.read_ledger(cfg.store).values()
    assert row == {**ledger_row(cfg, outcome)}
    assert not os.path.exists(tmp_path / "store" / "dead_letters")  # a clean segment: no file


def test_no_readable_frame_is_failed_and_removes_the_segments_old_files(
    tiny_training, inputs, tmp_path
):
    (member, data), _ = inputs.members(tiny_training / "training_0000.tar")
    path = tmp_path / member
    path.write_bytes(data)
    cfg = stage(tmp_path / "store")
    good = process_segment(list_sources(str(path))[0], cfg)
    path.write_bytes(b"\0" * 100)  # the file is replaced by garbage
    outcome = process_segment(SegmentWork(list_sources(str(path))[0], good.segment), cfg)
    assert outcome.status == FAILED and outcome.files == [] and "CRC" in outcome.error
    for table in SEGMENT_TABLES:
        assert fstore.segment_files(cfg.store, table, good.segment) == []
    assert fstore.read_ledger(cfg.store)[good.segment]["status"] == FAILED


def test_an_unwritable_store_is_retry_and_never_raises(tiny_training, tmp_path):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    blocker = tmp_path / "file"
    blocker.write_text("a file where the store's folders would go")
    outcome = process_segment(source, stage(blocker / "store"))  # ENOTDIR on every write
    assert outcome.status == RETRY and "NotADirectoryError" in outcome.error


def test_a_vanished_source_is_retry(tiny_training, inputs, tmp_path):
    (member, data), _ = inputs.members(tiny_training / "training_0000.tar")
    path = tmp_path / member
    path.write_bytes(data)
    (source,) = list_sources(str(path))
    os.remove(path)
    outcome = process_segment(source, stage(tmp_path / "store"))
    assert outcome.status == RETRY and "FileNotFoundError" in outcome.error
    assert fstore.read_ledger(str(tmp_path / "store")) == {}


def test_an_io_error_while_reading_is_retry_and_keeps_the_old_row(
    tiny_training, monkeypatch, tmp_path
):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    cfg = stage(tmp_path / "store")
    first = process_segment(source, cfg)
    row = fstore.read_ledger(cfg.store)[first.segment]

    def failing(*args, **kwargs):
        yield from ()
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr("pipelines.segment_stage.read_frames", failing)
    outcome = process_segment(source, cfg)
    assert outcome.status == RETRY and "[EIO]" in outcome.error
    assert fstore.read_ledger(cfg.store)[first.segment] == row  # nothing claimed, nothing lost


def test_a_full_disk_mid_segment_leaves_the_previous_files_untouched(
    tiny_training, inputs, monkeypatch, tmp_path
):
    (member, data), _ = inputs.members(tiny_training / "training_0000.tar")
    path = tmp_path / member
    path.write_bytes(data[: len(data) // 2])
    cfg = stage(tmp_path / "store")
    old = process_segment(list_sources(str(path))[0], cfg)
    before = {f: (tmp_path / "store" / f).read_bytes() for f in old.files}
    path.write_bytes(data)
    real = fstore.stage_table
    calls = []

    def full_disk(*args, **kwargs):
        calls.append(args[1].name)
        if len(calls) == 2:  # the frames file is staged, the objects file hits ENOSPC
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(fstore, "stage_table", full_disk)
    outcome = process_segment(list_sources(str(path))[0], cfg)
    assert outcome.status == RETRY and "ENOSPC" in outcome.error
    assert {f: (tmp_path / "store" / f).read_bytes() for f in old.files} == before
    assert fstore.cleanup_temp(cfg.store) == []  # the staged frames file was discarded
    assert (
        fstore.read_ledger(cfg.store)[old.segment]["source_fingerprint"] == old.source_fingerprint
    )


def test_an_embedded_cameras_images_are_left_to_the_embedding_stage(small_training, tmp_path):
    source = list_sources(str(small_training / "training_0000.tar"))[0]
    store = tmp_path / "store"
    previews = process_segment(source, stage(store))  # every camera previewed here
    front = fstore.segment_file(str(store), schema.IMAGES, previews.segment,
                            {"split": "training", "camera": "FRONT"})  # fmt: skip
    assert os.path.exists(front)
    cfg = etl.stage_config(ETLConfig(input=["x"], store=str(store), cameras="FRONT"))
    outcome = process_segment(source, cfg)
    assert outcome.status == OK and outcome.embedded == ["FRONT"]
    assert outcome.n_images == 120 and outcome.cameras["FRONT"] == 24
    # the old FRONT file is gone (an old file never completes the new row), yet it is listed:
    # the segment is not done until the embedding stage writes it
    assert not os.path.exists(front)
    row = fstore.read_ledger(str(store))[outcome.segment]
    assert os.path.relpath(front, store) in row["files"] and not files_present(str(store), row)
    (unit,) = embed_units(SegmentWork(source), outcome, cfg)
    assert (unit.camera, unit.images.split, unit.images.preview_width) == ("FRONT", "training", 224)
    assert unit.images.records == tuple(range(24))


def test_rows_the_schema_refuses_make_the_segment_failed_with_the_reason(
    tiny_training, monkeypatch, tmp_path
):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    cfg = stage(tmp_path / "store")
    real = fstore.stage_table

    def refuse_objects(store, table, *args, **kwargs):
        if table is schema.OBJECTS:
            raise fstore.SchemaError("column objects.type: expected int32, got string")
        return real(store, table, *args, **kwargs)

    monkeypatch.setattr(fstore, "stage_table", refuse_objects)
    outcome = process_segment(source, cfg)
    assert outcome.status == FAILED and "objects.type" in outcome.error
    assert (outcome.files, outcome.n_frames, outcome.n_dead_letters) == ([], 0, 1)
    (letter,) = pq.read_table(
        fstore.segment_file(cfg.store, schema.DEAD_LETTERS, outcome.segment)
    ).to_pylist()
    assert (letter["stage"], letter["reason"], letter["segment"]) == (
        "segment",
        outcome.error,
        outcome.segment,
    )
    for table in SEGMENT_TABLES:
        assert fstore.segment_files(cfg.store, table, outcome.segment) == []
    row = fstore.read_ledger(cfg.store)[outcome.segment]
    assert row == ledger_row(cfg, outcome) and row["status"] == FAILED
    assert fstore.cleanup_temp(cfg.store) == []  # the staged frames file was discarded


def test_a_failure_after_the_renames_leaves_the_segment_pending_even_if_recording_it_fails(
    tiny_training, monkeypatch, tmp_path
):
    """The files are renamed into place, the schema refuses the row (the data's problem), and
    recording the failed segment then hits a full disk: the earlier row must not stay to claim
    the new files."""
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    cfg = stage(tmp_path / "store")
    first = process_segment(source, cfg)
    assert set(fstore.read_ledger(cfg.store)) == {first.segment}
    real = fstore.stage_table

    def refuse_row(*args, **kwargs):
        raise fstore.SchemaError("column ledger.error: not convertible to string")

    def full_disk_for_letters(store, table, *args, **kwargs):
        if table is schema.DEAD_LETTERS:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(store, table, *args, **kwargs)

    monkeypatch.setattr(fstore, "write_ledger_row", refuse_row)
    monkeypatch.setattr(fstore, "stage_table", full_disk_for_letters)
    outcome = process_segment(source, cfg)
    assert outcome.status == RETRY and "ENOSPC" in outcome.error
    assert fstore.read_ledger(cfg.store) == {}  # pending: the next run processes it again
