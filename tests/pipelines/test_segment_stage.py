"""process_segment on its own (no Beam): its outcome, files, ledger row and letters."""

from __future__ import annotations

import errno
import os

import pyarrow.parquet as pq

from feature_store import schema
from feature_store import store as fstore
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.plan import files_present
from pipelines.segment_stage import (
    FAILED,
    OK,
    PARTIAL,
    RETRY,
    SEGMENT_TABLES,
    embed_units,
    ledger_row,
    process_segment,
)
from pipelines.waymo.sources import list_sources
from pipelines.work_items import SegmentWork


def stage(store, **kw):
    return etl.stage_config(ETLConfig(input=["x"], store=str(store), cameras="none", **kw))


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


def test_frames_of_another_segment_are_letters_and_the_segment_partial(
    tiny_training, inputs, tmp_path
):
    (_, a), (_, b) = inputs.members(tiny_training / "training_0000.tar")
    mixed = inputs.segment_file(tmp_path, "mixed", [*inputs.records(a)[:6], *inputs.records(b)[:2]])
    (source,) = list_sources(str(mixed))
    segment = inputs.frames(a)[0].context.name
    outcome = process_segment(SegmentWork(source, segment), stage(tmp_path / "store"))
    assert (outcome.status, outcome.segment, outcome.n_frames) == (PARTIAL, segment, 6)
    letters = pq.read_table(
        fstore.segment_file(str(tmp_path / "store"), schema.DEAD_LETTERS, segment)
    ).to_pylist()
    assert [(d["record_index"], d["stage"]) for d in letters] == [(6, "parse"), (7, "parse")]
    assert all("inside segment" in d["reason"] and d["segment"] == segment for d in letters)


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


def test_a_bad_calibration_is_a_letter_naming_the_record_and_costs_only_its_boxes(
    small_training, inputs, tmp_path
):
    (_, data), _ = inputs.members(small_training / "training_0000.tar")
    frames = inputs.frames(data)
    for frame in frames:  # every frame repeats the context; the first one's is read
        (cal,) = [c for c in frame.context.camera_calibrations if c.name == 2]  # FRONT_LEFT
        del cal.intrinsic[8:]
    (source,) = list_sources(str(inputs.segment_file(tmp_path / "in", "cal", frames)))
    cfg = stage(tmp_path / "store")
    outcome = process_segment(source, cfg)
    assert outcome.status == PARTIAL and outcome.n_frames == 24
    (letter,) = pq.read_table(
        fstore.segment_file(cfg.store, schema.DEAD_LETTERS, outcome.segment)
    ).to_pylist()
    assert (letter["source"], letter["record_index"], letter["stage"]) == (
        source.display,
        0,
        "calibration",
    )
    assert "FRONT_LEFT" in letter["reason"] and "8 intrinsics" in letter["reason"]
    split = {"split": outcome.split}
    cams = pq.read_table(
        fstore.segment_file(cfg.store, schema.CALIBRATIONS, outcome.segment, split)
    )
    boxes = pq.read_table(
        fstore.segment_file(cfg.store, schema.CAMERA_BOXES, outcome.segment, split)
    )
    assert "FRONT_LEFT" not in cams.column("camera").to_pylist() and cams.num_rows == 4
    assert "FRONT_LEFT" not in set(boxes.column("camera").to_pylist())
    assert "FRONT" in set(boxes.column("camera").to_pylist())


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
