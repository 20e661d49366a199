"""process_segment on its own (no Beam): its outcome and letters (its commit, its ledger row and
its failures: test_ledger.py)."""

from __future__ import annotations

import pyarrow.parquet as pq

from feature_store import schema
from feature_store import store as fstore
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.ledger import PARTIAL
from pipelines.segment_stage import process_segment
from pipelines.waymo.sources import list_sources
from pipelines.work_items import SegmentWork


def stage(store, **kw):
    return etl.stage_config(ETLConfig(input=["x"], store=str(store), cameras="none", **kw))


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
