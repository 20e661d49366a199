"""``lstm_front-roi``: one channel per FRONT region (training/specs.py), the ETL's vectors of
the crops, a region absent from a frame given as zeros instead of dropping the window."""

from __future__ import annotations

import numpy as np
import pytest

from training.data import EmbeddingPrep, build_tensors
from training.predictor import load
from training.session import TrainingSession, evaluate_entry
from training.specs import get_spec

from .conftest import quick_options

ROI = "lstm_front-roi"


def test_an_absent_vector_is_left_out_of_the_fit_and_prepared_as_zeros():
    rng = np.random.default_rng(0)
    present = rng.normal(3.0, 2.0, (200, 4)).astype(np.float32)
    with_absent = np.concatenate([present, np.full((50, 4), np.nan, np.float32)])
    prep = EmbeddingPrep.fit(with_absent)
    np.testing.assert_allclose(prep.norm.mean, EmbeddingPrep.fit(present).norm.mean)
    out = prep.transform(with_absent.reshape(25, 10, 4))  # any leading shape
    assert np.isfinite(out).all()
    flat = out.reshape(-1, 4)
    assert (flat[200:] == 0).all() and np.abs(flat[:200]).sum() > 0


def test_the_roi_models_channels_are_the_front_regions():
    spec = get_spec(ROI)
    assert spec.channels == ("FRONT.lead", "FRONT.ahead", "FRONT.next_left", "FRONT.next_right")
    assert get_spec("lstm_front").channels == ("FRONT",)


@pytest.mark.slow
def test_frames_without_a_lead_keep_their_windows_with_zeros(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    numeric, _, _ = session.tensors()
    t, _, _ = session.tensors(get_spec(ROI).channels, False, "roi")
    assert t.embedding_model_id.endswith("_pp1-native-full-rgb-imnorm")
    assert not any(t.dropped.values())
    assert {s: len(v) for s, v in t.splits.items()} == {
        s: len(v) for s, v in numeric.splits.items()
    }
    lead = t.emb[:, 0].abs().sum(dim=1) == 0  # (N,) frames whose lead channel is zeros
    assert 0 < int(lead.sum()) < len(lead), "the world has frames with and without a lead"
    assert (t.emb[:, 1].abs().sum(dim=1) > 0).all(), "the band ahead is in every frame"


@pytest.mark.slow
def test_the_roi_model_trains_registers_and_evaluates_from_its_checkpoint(trained, tiny_store):
    session, entries = trained
    entry = entries[ROI]
    meta = entry.meta()
    assert meta["cameras"] == list(get_spec(ROI).channels)
    assert "native" in meta["embedding_model_id"]
    predictor = load(entry)
    again = evaluate_entry(entry, tiny_store, write_store=False)
    assert np.isfinite(again.pred).all()
    # An absent lead (NaN) predicts from zeros in its channel, not from NaN.
    t, _, _ = session.tensors(get_spec(ROI).channels, False, "roi")
    x_raw = t.splits["test"].x_raw[:2]
    raw = np.random.default_rng(1).normal(
        size=(2, x_raw.shape[1], 4, len(predictor.emb_prep.norm.mean))
    )
    absent = raw.astype(np.float32)
    absent[:, :, 0] = np.nan
    got = predictor.predict(x_raw, absent)
    assert np.isfinite(got).all()
    assert not np.allclose(got, predictor.predict(x_raw, raw.astype(np.float32)))


@pytest.mark.slow
def test_a_store_without_regions_skips_the_roi_model_with_one_line(tmp_path, caplog):
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.synthetic.writer import write_world

    write_world(tmp_path / "w", tars=1, segments_per_tar=2, frames=20, seed=4, image_width=160)
    store = str(tmp_path / "store")
    etl.run(ETLConfig(input=[str(tmp_path / "w" / "*.tar")], store=store, cameras="none"))
    session = TrainingSession(quick_options(store, tmp_path))
    assert session.missing_cameras(ROI) == get_spec(ROI).channels
    assert session.train_all((ROI, "persist"))[0].name == "persist"
    assert "--regions" in caplog.text and ROI in session.skipped
    with pytest.raises(ValueError, match="no crops of FRONT.lead"):
        session.train(ROI)
    with pytest.raises(ValueError, match="no region vectors"):
        build_tensors(session.dataset, store, "none", get_spec(ROI).channels)
