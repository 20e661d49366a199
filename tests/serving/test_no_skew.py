"""No skew: a served prediction from the store's raw values equals the evaluation's, to 1e-5,
for every test window; ``:predict_frames`` on a segment file gives the ETL's stored features."""

from __future__ import annotations

import base64
import io
import math

import numpy as np
import pytest
from serving_windows import eval_windows, store_instances

from feature_store import catalog
from serving.client import Client

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("label", ["lstm_12", "lightgbm", "idm", "lstm_front"])
def test_served_equals_evaluation_on_every_test_window(world, server, label):
    entry = world.entries[label]
    w = eval_windows(entry, world.store)
    with Client(server) as c:
        info = c.model(entry.name)
        assert (info.name, info.version) == (entry.name, entry.version)
        instances = store_instances(world.store, w, [f.name for f in info.features],
                                    info.embedding_model_id, tuple(info.cameras))  # fmt: skip
        # windows at a run's start carry fewer frames: both kinds must be among them
        lengths = {len(next(iter(i.values()))) for i in instances}
        assert info.history in lengths and info.min_history in lengths
        out = c.predict(entry.name, instances)
    assert out.model.version == entry.version
    served = np.array([[p[t] for t in entry.meta()["target_names"]] for p in out.predictions])
    served = served.transpose(0, 2, 1)  # (W, K, P) -> (W, P, K)
    np.testing.assert_allclose(served, w.pred, rtol=0, atol=1e-5)


def _store_rows(store: str, segment: str) -> list[dict]:
    with catalog.connect(store) as con:
        t = con.sql(
            "SELECT * EXCLUDE (split, source) FROM frames WHERE segment = $1 ORDER BY frame_index",
            params=[segment],
        ).to_arrow_table()
    return t.to_pylist()


def _same(a, b) -> bool:
    if isinstance(b, float) and math.isnan(b):
        return a is None
    if isinstance(b, float):
        return isinstance(a, (int, float)) and a == b
    if isinstance(b, list):
        return isinstance(a, list) and len(a) == len(b) and all(map(_same, a, b))
    return a == b


@pytest.mark.parametrize("label", ["lstm_12", "lstm_front", "cnn"])
def test_predict_frames_gives_the_etl_features_and_the_evaluation_predictions(world, server, label):
    """From a segment file's bytes: the ETL's stored features, and the evaluation's predictions
    (camera models embed the frames' own JPEGs; cnn reads the FRONT image's preview)."""
    entry = world.entries[label]
    w = eval_windows(entry, world.store)
    segment = str(w.segment[0])  # a test segment
    body = world.segment_file(segment)
    with Client(server) as c:
        out = c.predict_frames(entry.name, body, every=True)
    assert out.segment == segment
    stored = _store_rows(world.store, segment)
    assert len(out.features) == len(stored)
    for got, want in zip(out.features, stored, strict=True):
        assert set(got) == set(want)
        bad = [k for k in want if not _same(got[k], want[k])]
        assert not bad, f"frame {want['frame_index']}: {[(k, got[k], want[k]) for k in bad]}"
    # every window of the segment that evaluation predicted, by its last observed frame
    served = {p.timestamp_micros: p.prediction for p in out.predictions}
    mine = np.flatnonzero(w.segment == segment)
    assert len(mine) > 0 and len(served) >= len(mine)
    targets = entry.meta()["target_names"]
    for i in mine:
        p = served[int(w.timestamp_micros[i])]
        got = np.array([p[t] for t in targets]).T  # (P, K)
        np.testing.assert_allclose(got, w.pred[i], rtol=0, atol=1e-5)


def test_camera_model_embeds_jpegs_as_the_etl_did(world, server):
    """The same windows with camera JPEGs instead of the store's vectors: the server embeds them
    with the model's own embedding model and the ETL's code, so predictions agree."""
    from pipelines.waymo.reader import iter_frames
    from pipelines.waymo.records import camera_images

    entry = world.entries["lstm_front"]
    w = eval_windows(entry, world.store)
    with Client(server) as c:
        info = c.model(entry.name)
        assert info.images and info.cameras == ["FRONT"]
        picks = [i for i, s in enumerate(w.segment) if s == w.segment[0]][:3]
        sub = type(w)(w.pred[picks], w.segment[picks], w.frame_index[picks], w.run_index[picks],
                      w.timestamp_micros[picks], w.recipe)  # fmt: skip
        instances = store_instances(world.store, sub, [f.name for f in info.features],
                                    info.embedding_model_id, ("FRONT",))  # fmt: skip
        body = world.segment_file(str(w.segment[0]))
        jpeg = {}
        for _, frame in iter_frames(io.BytesIO(body), "segment", len(body)):
            jpeg[frame.timestamp_micros] = dict(camera_images(frame, ("FRONT",)))["FRONT"]
        ts_of = _frame_times(world.store, str(w.segment[0]))
        for inst, fis in zip(instances, sub.frame_index, strict=True):
            del inst["embeddings"]
            inst["images"] = {"FRONT": [base64.b64encode(jpeg[ts_of[int(i)]]).decode()
                                        for i in fis]}  # fmt: skip
        out = c.predict(entry.name, instances)
    targets = [t.name for t in info.targets]
    served = np.array([[p[t] for t in targets] for p in out.predictions])
    np.testing.assert_allclose(served.transpose(0, 2, 1), sub.pred, rtol=0, atol=1e-5)


def _frame_times(store: str, segment: str) -> dict[int, int]:
    """frame_index -> timestamp_micros of a segment's frames."""
    with catalog.connect(store) as con:
        rows = con.execute(
            "SELECT frame_index, timestamp_micros FROM frames WHERE segment = ?", [segment]
        ).fetchall()
    return {int(f): int(t) for f, t in rows}
