"""A session trains residual models with a chosen loss, records the form in the checkpoint and
the registry, evaluates them in m/s^2 as a reload does, and chooses a form on validation."""

from __future__ import annotations

import numpy as np
import pytest

from training.checkpoint import load_checkpoint
from training.forms import PAPER, Form
from training.session import TrainingSession, evaluate_entry

from .conftest import quick_options

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def residual(tiny_store, tmp_path_factory):
    opts = quick_options(tiny_store, tmp_path_factory.mktemp("res"), target="residual",
                         loss="huber")  # fmt: skip
    session = TrainingSession(opts)
    return session, {n: session.train(n) for n in ("lightgbm", "nn", "persist")}


@pytest.mark.parametrize("name", ["lightgbm", "nn"])
def test_the_form_is_in_the_checkpoint_and_the_registry(residual, name):
    _, entries = residual
    entry = entries[name]
    _, _, ckpt_meta = load_checkpoint(entry.checkpoint)
    for meta in (ckpt_meta, entry.meta()):
        assert (meta["target_form"], meta["loss"]) == ("residual", "huber")
        assert meta["form_search"] is None  # named, not searched
    if name == "nn":
        assert entry.meta()["train_config"]["loss"] == "huber"


@pytest.mark.parametrize("name", ["lightgbm", "nn"])
def test_a_reloaded_residual_model_evaluates_as_trained(residual, tiny_store, name):
    _, entries = residual
    entry = entries[name]
    trained = np.load(f"{entry.path}/predictions.npz")["pred"]
    again = evaluate_entry(entry, tiny_store)
    np.testing.assert_allclose(again.pred, trained, rtol=0, atol=1e-6)
    # in m/s^2: the residual model's predictions sit near persistence's, not near zero
    persist = np.load(f"{entries['persist'].path}/predictions.npz")["pred"]
    assert np.abs(trained - persist).mean() < np.abs(trained).mean()


def test_the_search_keeps_the_form_with_the_lowest_validation_mae(residual, monkeypatch):
    from training import trainers
    from training.specs import get_spec

    session, _ = residual
    forms = [PAPER, Form("residual", "l1")]
    monkeypatch.setattr(trainers, "candidates", lambda spec, cfg: forms)
    t, _, _ = session.tensors()
    fitted = trainers.trainer_for(get_spec("nn")).fit(get_spec("nn"), t, session.config)
    tried = fitted.meta["form_search"]
    # first every form in its defaults, then the best of them in each alternative setting
    n = len(forms)
    assert [(c["target_form"], c["loss"]) for c in tried[:n]] == [(f.target, f.loss) for f in forms]
    assert all(c["settings"] == {} for c in tried[:n])
    first = min(tried[:n], key=lambda c: c["val_mae"])
    alternatives = trainers.settings_for(get_spec("nn"))
    assert len(alternatives) >= 1 and [c["settings"] for c in tried[n:]] == list(alternatives)
    assert all((c["target_form"], c["loss"]) == (first["target_form"], first["loss"])
               for c in tried[n:])  # fmt: skip
    best = min(tried, key=lambda c: c["val_mae"])
    meta = fitted.meta
    assert (meta["target_form"], meta["loss"], meta["settings"]) == (
        best["target_form"], best["loss"], best["settings"])  # fmt: skip
    again = trainers.validation_mae(fitted, t, Form(best["target_form"], best["loss"]))
    assert again[0] == pytest.approx(best["val_mae"])
