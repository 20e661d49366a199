"""No skew: a served prediction from the store's raw values equals the evaluation's row of the
store's ``predictions`` table, to 1e-5, for every test window; ``:predict_frames`` on a segment
file gives the ETL's stored features."""

from __future__ import annotations

import base64
import io
import math
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest
from serving_server import pinned, running, settings_for
from serving_windows import observed_frames, store_instances, table_windows, window_sizes

from feature_store import catalog
from serving.client import Client, server_timing

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("label", ["lstm_12", "lightgbm", "idm", "persist", "lstm_front"])
def test_served_equals_the_predictions_table_on_every_test_window(world, server, label):
    entry = world.entries[label]
    w = table_windows(world.store, entry)
    instances = store_instances(world.store, w, entry)
    with Client(server) as c:
        info = c.model(entry.name)
        assert (info.name, info.version) == (entry.name, entry.version)
        assert [f.name for f in info.features] == entry.meta()["feature_names"]
        # windows at a run's start carry fewer frames: both kinds must be among them
        lengths = {len(next(iter(i.values()))) for i in instances}
        assert info.history in lengths and info.min_history in lengths
        out = c.predict(entry.name, instances)
    assert out.model.version == entry.version
    served = np.array([[p[t] for t in entry.meta()["target_names"]] for p in out.predictions])
    served = served.transpose(0, 2, 1)  # (W, K, P) -> (W, P, K)
    np.testing.assert_allclose(served, w.pred, rtol=0, atol=1e-5)


def test_the_served_tree_and_camera_model_are_residual_models(world):
    """The no-skew test above covers a residual tree and a residual camera model: the server
    adds persistence back exactly as the evaluation did (training/forms.py)."""
    for label in ("lightgbm", "lstm_front"):
        meta = world.entries[label].meta()
        assert (meta["target_form"], meta["loss"]) == ("residual", "l1")
    assert world.entries["lstm_12"].meta()["target_form"] == "absolute"


def test_server_timing_splits_a_request_into_overhead_smoothing_and_forward(world, server):
    """The figures benchmarks/serve.py takes the server's overhead from: the app's time, and
    within it the inputs (checks and smoothing), the smoothing and the forward."""
    entry = world.entries["lstm_12"]
    w = table_windows(world.store, entry)
    instance = store_instances(world.store, w, entry)[0]
    r = httpx.post(f"{server}/v1/models/{entry.name}:predict", json={"instances": [instance]})
    assert r.status_code == 200
    timing = server_timing(r)
    assert set(timing) == {"app", "inputs", "smooth", "model"}
    assert 0 < timing["smooth"] < timing["inputs"]
    assert 0 < timing["model"] and timing["inputs"] + timing["model"] < timing["app"]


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
    """From a segment file's bytes: the ETL's stored features, and the predictions table's
    rows (camera models embed the frames' own JPEGs; cnn reads the FRONT image's preview)."""
    entry = world.entries[label]
    w = table_windows(world.store, entry)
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


def _jpeg_instances(world, entry, w):
    """``w``'s instances with the FRONT camera's JPEGs of the observed frames (base64)."""
    jpegs = _segment_jpegs(world, str(w.segment[0]))
    past = window_sizes(entry)[0]
    instances = store_instances(world.store, w, entry)
    for inst, times in zip(instances, observed_frames(world.store, w, entry), strict=True):
        del inst["embeddings"]
        inst["images"] = {"FRONT": [base64.b64encode(jpegs[t]).decode() for t in times[-past:]]}
    return instances


def _first_segment(w):
    return w.take([i for i, s in enumerate(w.segment) if s == w.segment[0]][:3])


@pytest.mark.parametrize("cache", ["store vectors", "no vectors"])
def test_camera_jpegs_give_the_predictions_table(world, tmp_path, cache):
    """The same windows with camera JPEGs instead of vectors. With the store's vectors the
    server takes each JPEG's own by its sha256; on a store without any it embeds the JPEGs
    with the model's embedding model and the ETL's code: the same predictions either way."""
    entry = world.entries["lstm_front"]
    sub = _first_segment(table_windows(world.store, entry))
    instances = _jpeg_instances(world, entry, sub)
    store = world.store
    if cache == "no vectors":
        store = str(tmp_path / "store")
        shutil.copytree(world.store, store, ignore=shutil.ignore_patterns("embeddings"))
    with running(settings_for(world, pinned(world, "lstm_front"), store=store)) as url:
        with Client(url) as c:
            info = c.model(entry.name)
            assert info.images and info.cameras == ["FRONT"]
            out = c.predict(entry.name, instances)
    targets = [t.name for t in info.targets]
    served = np.array([[p[t] for t in targets] for p in out.predictions])
    np.testing.assert_allclose(served.transpose(0, 2, 1), sub.pred, rtol=0, atol=1e-5)


def _files(root: str) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in Path(root).rglob("*") if p.is_file()}  # fmt: skip


def test_jpegs_the_store_embedded_take_its_vectors_and_nothing_is_written(world):
    """serving.images.cached: a JPEG whose bytes the store embedded under the model id gets
    the stored vector (not embedded again); a new JPEG is embedded; the store is unchanged."""
    import cv2

    from serving.images import cached, model_encoder
    from training.registry import Registry

    entry = world.entries["lstm_front"]
    mid = entry.meta()["embedding_model_id"]
    segment = str(table_windows(world.store, entry).segment[0])
    jpegs = _segment_jpegs(world, segment)
    times = sorted(jpegs)[:3]
    known = [jpegs[t] for t in times]
    image = cv2.imdecode(np.frombuffer(known[0], np.uint8), cv2.IMREAD_COLOR)
    new = cv2.imencode(".jpg", image[:, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    real = model_encoder(mid, Registry(world.models), 160)
    calls: list[int] = []

    def counting(batch, names):
        calls.append(len(batch))
        return real(batch, names)

    before = _files(world.store)
    out = cached(counting, world.store, mid)([*known, new], ["a", "b", "c", "new"])
    assert calls == [1] and out.shape[0] == 4 and out.dtype == np.float32
    with catalog.connect(world.store) as con:
        stored = dict(con.execute(
            "SELECT timestamp_micros, embedding FROM embeddings WHERE model_id = ? AND "
            "segment = ? AND camera = 'FRONT'", [mid, segment]).fetchall())  # fmt: skip
    np.testing.assert_array_equal(out[:3], np.array([stored[t] for t in times], np.float32))
    np.testing.assert_array_equal(out[3], real([new], ["new"])[0])
    assert _files(world.store) == before


def _segment_jpegs(world, segment: str) -> dict[int, bytes]:
    """timestamp_micros -> the FRONT camera JPEG of a segment's frames, from its file."""
    from pipelines.waymo.reader import iter_frames
    from pipelines.waymo.records import camera_images

    body = world.segment_file(segment)
    return {
        frame.timestamp_micros: dict(camera_images(frame, ("FRONT",)))["FRONT"]
        for _, frame in iter_frames(io.BytesIO(body), "segment", len(body))
    }
