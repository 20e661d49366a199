"""The store-trained crop encoder (training/crop_encoder.py) and ``lstm_front-roienc``, which
reads its vectors: crops decoded as the embedding decodes them, trained without the test split,
run into the cache once, a vector a function of the crop's bytes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from feature_store import embeddings as emb
from pipelines.embedding.decode import decode_native
from training.crop_encoder import channels, train_crop_encoder
from training.data import load_crops, with_crops
from training.encoder import CropCNN, ensure_region_embeddings, region_coverage
from training.models import RegionCNN, build_model
from training.registry import Registry
from training.session import TrainingSession
from training.specs import CROP_ENCODER, get_spec

from .conftest import quick_options

ROIENC = "lstm_front-roienc"


def _crops(store: str, segments=None) -> dict[tuple[str, int, str], bytes]:
    t = emb.region_crops(store, "none", segments, jpegs=True)
    keys = zip(t.column("segment").to_pylist(), t.column("timestamp_micros").to_pylist(),
               t.column("camera").to_pylist(), strict=True)  # fmt: skip
    return dict(zip(keys, t.column("jpeg").to_pylist(), strict=True))


def test_the_region_cnn_ignores_an_absent_crop_and_takes_each_regions_size():
    torch.manual_seed(0)
    model = RegionCNN(n_features=3, n_targets=2, n_regions=2, embed_dim=4, channels=(4, 4))
    x = torch.randn(5, 10, 3)
    lead = torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8)
    band = torch.randint(0, 255, (5, 3, 64, 256), dtype=torch.uint8)
    absent = torch.tensor([[0.0, 1.0]] * 5)
    out = model(x, [lead, band], absent)
    assert out.shape == (5, 5, 2)
    other = torch.randint(0, 255, (5, 3, 64, 64), dtype=torch.uint8)
    torch.testing.assert_close(model(x, [other, band], absent), out)  # absent: not read
    assert not torch.allclose(model(x, [other, band], torch.ones(5, 2)), out)


def test_a_crop_that_does_not_decode_is_reported_and_the_rest_embedded():
    encoder = build_model("cnn_encoder", embed_dim=4, channels=[4, 4], pool="avgmax")
    model = CropCNN(encoder)
    import cv2

    ok, jpeg = cv2.imencode(".jpg", np.full((64, 96, 3), 120, np.uint8))
    result = model.try_embed_jpegs([b"not a jpeg", jpeg.tobytes()], ["bad", "good"])
    assert result.indices == [1] and result.vectors.shape == (1, 4)
    assert "bad" in str(result.errors[0])
    assert model.model_id.startswith("storecnn-") and model.model_id.endswith("_pp1-native-rgb")
    other = build_model("cnn_encoder", embed_dim=4, channels=[4, 4], pool="avgmax")
    assert CropCNN(other).model_id != model.model_id  # the id changes with the weights


@pytest.mark.slow
def test_crops_are_decoded_as_the_embedding_decodes_them(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    ds = session.dataset
    rows = np.arange(ds.frame_keys().num_rows)
    crops, index, failed = load_crops(tiny_store, ds, channels(), rows)
    assert failed == 0 and [c.shape[1:] for c in crops] == [
        (3, 64, 64), (3, 64, 256), (3, 64, 96), (3, 64, 96)
    ]  # fmt: skip
    assert all((c[0] == 0).all() for c in crops), "entry 0 is the blank crop"
    jpegs = _crops(tiny_store)
    keys = ds.frame_keys()
    seg, ts = keys.column("segment").to_pylist(), keys.column("timestamp_micros").to_pylist()
    n_lead = 0
    for r in rows:
        for c, name in enumerate(channels()):
            data = jpegs.get((seg[r], ts[r], name))
            assert (index[r, c] > 0) == (data is not None)
            if data is not None:
                want = decode_native(data).transpose(2, 0, 1)
                np.testing.assert_array_equal(crops[c][index[r, c]], want)
                n_lead += c == 0
    assert 0 < n_lead < len(rows), "the world has frames with and without a lead"


@pytest.mark.slow
def test_the_encoder_never_sees_a_test_window(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    t, _, _ = session.tensors()
    tc = with_crops(t, tiny_store, channels())
    fit_rows = {int(r) for s in ("train", "val") for r in t.splits[s].obs[:, -1]}
    loaded = set(np.flatnonzero((tc.crop_index.numpy() > 0).any(axis=1)).tolist())
    assert loaded and loaded <= fit_rows
    test_only = {int(r) for r in t.splits["test"].obs[:, -1]} - fit_rows
    assert test_only and not (test_only & loaded)
    encoder, history = train_crop_encoder(t, tiny_store, quick=True)
    assert history.epochs >= 1 and np.isfinite(history.train_loss).all()
    assert encoder.embed_dim == 8 and not encoder.training


@pytest.mark.slow
def test_the_roienc_model_trains_its_encoder_once_and_reads_its_cached_vectors(trained, tiny_store):
    session, entries = trained
    meta = entries[ROIENC].meta()
    encoders = Registry(session.config.models_dir).versions(CROP_ENCODER)
    assert len(encoders) == 1, "trained once for the dataset"
    enc_meta = encoders[0].meta()
    assert meta["embedding_model_id"] == enc_meta["embedding_model_id"]
    assert meta["cameras"] == list(get_spec(ROIENC).channels)
    assert not set(enc_meta["train_segments"] + enc_meta["val_segments"]) & set(
        meta["test_segments"]
    )
    mid = meta["embedding_model_id"]
    assert region_coverage(tiny_store, session.dataset, mid) == 1.0
    # Run again: nothing computed, every crop's vector found in the cache.
    model_id, crop = session.embedding_model("roienc", get_spec(ROIENC).channels)
    assert model_id == mid
    report = ensure_region_embeddings(tiny_store, session.dataset, crop)
    assert report.computed == 0 and report.cached > 0
    # A cached vector is the encoder applied to that crop's bytes.
    (segment, ts, camera), data = next(iter(_crops(tiny_store).items()))
    t = emb.region_crops(tiny_store, mid, [segment])
    assert all(t.column("embedded").to_pylist())
    from feature_store import catalog

    with catalog.connect(tiny_store) as con:
        (got,) = con.execute(
            "SELECT embedding FROM embeddings WHERE model_id = ? AND segment = ? "
            "AND timestamp_micros = ? AND camera = ?",
            [mid, segment, ts, camera],
        ).fetchone()
    img = torch.from_numpy(decode_native(data).transpose(2, 0, 1)[None].copy())
    np.testing.assert_allclose(got, crop.encoder.embed(img).numpy()[0], rtol=1e-5, atol=1e-6)
