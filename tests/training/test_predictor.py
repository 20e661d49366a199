"""One predict path: a Predictor from raw store values gives the evaluation's predictions, and
the predictions table holds them; evaluation on another compatible dataset."""

import shutil

import numpy as np
import pytest

from feature_store import catalog
from feature_store.datasets import build_dataset
from training.data import decode_previews, load_embeddings, load_previews
from training.evaluate import load_evaluation
from training.predictor import load
from training.session import IncompatibleDataset, evaluate_entry

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", ["lstm_12", "lstm_all", "nn_cnn", "xgboost", "idm", "persist"])
def test_raw_inputs_give_the_evaluated_predictions(trained, name):
    session, entries = trained
    p = load(entries[name])
    ds, store = session.dataset, session.config.store
    x_raw, _ = ds.numpy("test")
    obs = ds.rows("test")[:, : p.past]  # (W, T) frame rows
    emb = img = None
    if "emb" in p.inputs:
        vec, present = load_embeddings(store, ds, p.embedding_model_id, p.cameras)
        assert present[obs].all()
        emb = vec[obs]  # (W, T, C, D) raw vectors, as a client would send them
    if "img" in p.inputs:
        jpegs, _ = load_previews(store, ds, ("FRONT",))
        img = decode_previews(jpegs[obs[:, -1], 0].tolist(), p.image_hw)
    served = p.predict(x_raw, emb, img)
    evaluated = load_evaluation(entries[name])
    np.testing.assert_allclose(served, evaluated.pred, rtol=1e-5, atol=1e-5)
    assert p.describe()["feature_names"] == ds.feature_names


@pytest.mark.parametrize("name", ["lstm_12", "nn", "xgboost", "idm", "persist"])
def test_the_first_steps_alone_are_the_predictions_first_steps(trained, name):
    """``steps`` (what a simulation asks for: one) gives the full prediction's first steps, by
    every kind of model and form; a torch model given the raw tensor gives them too."""
    import torch

    session, entries = trained
    p = load(entries[name])
    x_raw, _ = session.dataset.numpy("test")
    full = p.predict(x_raw)
    for steps in (1, 2):
        np.testing.assert_allclose(p.predict(x_raw, steps=steps), full[:, :steps], rtol=1e-5,
                                   atol=1e-6)  # fmt: skip
    if p.kind == "torch":
        with torch.no_grad():
            one = p.differentiable(torch.from_numpy(x_raw), steps=1).numpy()
        np.testing.assert_allclose(one, full[:, :1], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="steps must be in"):
        p.predict(x_raw, steps=p.future + 1)


def test_predictions_table_holds_every_window_horizon_and_target(trained):
    session, entries = trained
    ev = load_evaluation(entries["lstm_12"])
    t = catalog.query(
        session.config.store,
        "SELECT segment, timestamp_micros, horizon, target, predicted, actual FROM predictions "
        f"WHERE model = 'lstm_12' AND version = '{entries['lstm_12'].version}' "
        f"AND dataset_id = '{session.dataset.dataset_id}' "
        "ORDER BY segment, timestamp_micros, horizon, target",
    )
    w, p, k = ev.pred.shape
    assert t.num_rows == w * p * k
    order = np.lexsort((ev.timestamp_micros, ev.segment.astype(str)))
    pred = ev.pred[order]  # (W, P, K), targets sorted by name: accel_lat before accel_long
    names = sorted(ev.target_names)
    flat = np.stack([pred[..., ev.target_names.index(n)] for n in names], -1).reshape(-1)
    np.testing.assert_allclose(t.column("predicted").to_numpy(), flat, rtol=1e-6)
    assert set(t.column("horizon").to_pylist()) == set(range(1, p + 1))


def test_evaluate_on_another_compatible_dataset(trained, tmp_path):
    session, entries = trained
    store = str(tmp_path / "store")
    shutil.copytree(session.config.store, store)
    own = load_evaluation(entries["lstm_12"])
    gone = sorted(set(own.segment.tolist()))[0]  # drop one test segment's frames
    for f in (tmp_path / "store" / "frames").rglob("*.parquet"):
        if gone in f.name:
            f.unlink()
    other = build_dataset(store, "corrected")
    assert other.dataset_id != session.dataset.dataset_id
    ev = evaluate_entry(entries["lstm_12"], store, other.dataset_id)
    assert gone not in set(ev.segment.tolist()) and 0 < len(ev.pred) < len(own.pred)
    keep = own.segment != gone
    np.testing.assert_allclose(ev.pred, own.pred[keep], rtol=1e-5, atol=1e-6)
    assert other.dataset_id in entries["lstm_12"].evaluated_datasets()
    assert load_evaluation(entries["lstm_12"], other.dataset_id).dataset_id == other.dataset_id
    paper = build_dataset(store, "paper")
    with pytest.raises(IncompatibleDataset, match="recipe"):
        evaluate_entry(entries["lstm_12"], store, paper.dataset_id)
