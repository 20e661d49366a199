"""A segment's records → its ``calibrations`` and ``camera_boxes`` rows, into the store."""

from __future__ import annotations

import numpy as np
import pytest

from feature_store import schema
from feature_store import store as fstore
from feature_store.catalog import connect
from feature_store.features import FeatureParams, segment_features
from pipelines.previews import make_preview
from pipelines.synthetic.cameras import camera_rig
from pipelines.waymo.calibration import camera_tables
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import camera_images, frames_to_records
from pipelines.waymo.sources import list_sources

PREVIEW_WIDTH = 64  # below the small world's 160 px, so previews are really downscaled


@pytest.fixture(scope="module")
def segment(small_training):
    source = list_sources(str(small_training / "training_0000.tar"))[0]
    indexed = list(read_frames(source))
    records = frames_to_records(indexed[0][1].context.name, indexed)
    return indexed, records


def test_rows_of_a_synthetic_segment(segment, tmp_path):
    indexed, records = segment
    tables = camera_tables(records, [f for _, f in indexed], PREVIEW_WIDTH)
    assert tables.problems == []
    store = str(tmp_path)
    name = records.segment
    fstore.write_table(store, schema.CALIBRATIONS, name, tables.calibrations, {"split": "training"})
    fstore.write_table(store, schema.CAMERA_BOXES, name, tables.camera_boxes, {"split": "training"})
    with connect(store) as con:
        cals = con.execute(
            "SELECT camera, f_u, c_u, c_v, width, height, extrinsic FROM calibrations"
        ).fetchall()
        rig = camera_rig(160, "all")
        assert [c[0] for c in cals] == [s.name for s in rig]
        for row, spec in zip(cals, rig, strict=True):
            assert row[1:6] == (spec.f_u, spec.c_u, spec.c_v, spec.width, spec.height)
            assert list(row[6]) == spec.extrinsic.ravel().tolist()
        # Every box is a label of that frame, inside its image and its preview.
        bad = con.execute(
            """SELECT count(*) FROM camera_boxes b JOIN calibrations c USING (segment, camera)
               WHERE NOT (0 <= x0 AND x0 < x1 AND x1 <= c.width
                          AND 0 <= y0 AND y0 < y1 AND y1 <= c.height
                          AND abs(preview_x1 - x1 * 64 / c.width) < 1e-9)"""
        ).fetchall()
        assert bad == [(0,)]
        n = con.execute("SELECT count(*), count(DISTINCT camera) FROM camera_boxes").fetchall()
        assert n[0][0] > 24 and n[0][1] >= 3
    ids = set(zip(records.object_columns["timestamp_micros"].tolist(),
                  records.object_columns["object_id"], strict=True))  # fmt: skip
    boxes = tables.camera_boxes
    assert set(zip(boxes["timestamp_micros"].tolist(), boxes["label_id"], strict=True)) <= ids
    # Preview pixels are those of the images table's previews of the same images.
    _, jpeg = camera_images(indexed[0][1], ["SIDE_LEFT"])[0]
    _, pw, ph, w, h = make_preview(jpeg, PREVIEW_WIDTH)
    side = [i for i, c in enumerate(boxes["camera"]) if c == "SIDE_LEFT"]
    np.testing.assert_allclose(
        np.array(boxes["preview_y1"])[side], np.array(boxes["y1"])[side] * ph / h
    )


def test_the_front_car_has_a_front_camera_box_ahead(segment):
    indexed, records = segment
    boxes = camera_tables(records, [f for _, f in indexed], PREVIEW_WIDTH).camera_boxes
    features = segment_features(records.inputs, FeatureParams(tolerance_m=1.0))
    front = {
        (ts, lid): (x0, x1)
        for ts, cam, lid, x0, x1 in zip(boxes["timestamp_micros"].tolist(), boxes["camera"],
                                        boxes["label_id"], boxes["x0"], boxes["x1"], strict=True)
        if cam == "FRONT"
    }  # fmt: skip
    found = np.flatnonzero(features["front_found"])
    assert len(found) > 0
    for i in found:
        key = (int(records.inputs.timestamp_micros[i]), features["front_id"][i])
        assert key in front, f"front car of frame {i} has no FRONT box"
        x0, x1 = front[key]
        assert x0 < 80 < x1  # ahead: across the image's centre column (160 px wide)
