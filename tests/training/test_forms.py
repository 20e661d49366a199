"""Target forms and losses (training/forms.py): residual over persistence, L1 / Huber / MSE,
chosen on validation, recorded in the checkpoint, undone by the Predictor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.baselines import TreeBaseline
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import TrainingConfig
from training.forms import PAPER, Form, candidates
from training.predictor import Predictor
from training.specs import get_spec
from training.train import LOSSES, FitConfig
from training.trivial import TrivialBaseline, persistence

FEATURES = ["speed_mps", "accel_long_mps2", "accel_lat_mps2"]
TARGETS = ["accel_long_mps2", "accel_lat_mps2"]


def _meta(form: str) -> dict:
    return {"feature_names": FEATURES, "target_names": TARGETS, "past": 4, "future": 3,
            "recipe": "corrected", "target_form": form}  # fmt: skip


def _windows(n: int = 6) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, 4, len(FEATURES))).astype(np.float32)


def test_a_residual_predictor_adds_the_last_observed_targets_back():
    x = _windows()
    zero = TrivialBaseline.for_recipe("zero", FEATURES, TARGETS, 3)
    absolute = Predictor(zero, _meta("absolute")).predict(x)
    residual = Predictor(zero, _meta("residual")).predict(x)
    np.testing.assert_array_equal(absolute, 0.0)
    # a model predicting no change, in residual form, is persistence: x[:, -1, targets]
    np.testing.assert_allclose(residual, np.repeat(x[:, -1:, 1:], 3, axis=1))
    np.testing.assert_allclose(residual, persistence(FEATURES, TARGETS, 3, x))


def test_a_checkpoint_without_a_form_is_absolute(tmp_path):
    zero = TrivialBaseline.for_recipe("zero", FEATURES, TARGETS, 3)
    meta = _meta("absolute")
    del meta["target_form"]
    save_checkpoint(tmp_path / "c.pt", zero, meta=meta)
    model, _, meta = load_checkpoint(tmp_path / "c.pt")
    p = Predictor(model, meta)
    assert p.target_form == "absolute" and p.describe()["target_form"] == "absolute"
    np.testing.assert_array_equal(p.predict(_windows()), 0.0)


def _skewed(n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Targets that are 0 in 80 % of windows and 5 in the rest, of constant inputs: the L2 fit
    is their mean (1), the L1 fit their median (0)."""
    rng = np.random.default_rng(1)
    x = np.zeros((n, 2, 3), np.float32)
    y = np.where(rng.random((n, 1, 1)) < 0.8, 0.0, 5.0).astype(np.float32)
    return x, y


@pytest.mark.parametrize("name", ["lightgbm", "xgboost"])
def test_trees_fit_the_loss_they_are_given(name):
    x, y = _skewed()
    kw = {"n_estimators": 20, "learning_rate": 0.3}
    mse = TreeBaseline(name, loss="mse", n_jobs=1, **kw).fit(x, y).predict(x)
    l1 = TreeBaseline(name, loss="l1", n_jobs=1, **kw).fit(x, y).predict(x)
    assert abs(np.median(mse) - 1.0) < 0.5
    assert abs(np.median(l1)) < 0.2


def test_a_tree_keeps_its_loss_through_the_checkpoint(tmp_path):
    x, y = _skewed()
    tree = TreeBaseline("lightgbm", loss="huber", n_jobs=1, n_estimators=5).fit(x, y)
    save_checkpoint(tmp_path / "c.pt", tree)
    model, _, _ = load_checkpoint(tmp_path / "c.pt")
    assert model.loss == "huber" and model.arch["loss"] == "huber"
    np.testing.assert_allclose(model.predict(x), tree.predict(x))


def test_stacked_fits_least_squares_only():
    with pytest.raises(ValueError, match="stacked cannot fit loss 'l1'"):
        TreeBaseline("stacked", loss="l1")


def test_torch_losses_are_l1_huber_and_mse_of_standardised_targets():
    pred, y = torch.tensor([0.0, 0.0]), torch.tensor([0.5, 3.0])
    assert LOSSES["mse"](pred, y).item() == pytest.approx((0.25 + 9) / 2)
    assert LOSSES["l1"](pred, y).item() == pytest.approx(1.75)
    assert LOSSES["huber"](pred, y).item() == pytest.approx((0.125 + 2.5) / 2)
    assert FitConfig(loss="l1").loss == "l1"
    with pytest.raises(ValueError, match="unknown loss"):
        FitConfig(loss="l3")


def test_search_tries_every_form_a_model_can_fit_paper_form_first():
    full = TrainingConfig()
    forms = candidates(get_spec("lightgbm"), full)
    assert forms[0] == PAPER and len(forms) == 6 and len(set(forms)) == 6
    assert candidates(get_spec("stacked"), full) == [Form("absolute", "mse"),
                                                     Form("residual", "mse")]  # fmt: skip
    # a smoke run does not search: the paper's form, unless one is named
    assert candidates(get_spec("nn"), TrainingConfig(quick=True)) == [PAPER]
    named = TrainingConfig(quick=True, target="residual", loss="huber")
    assert candidates(get_spec("nn"), named) == [Form("residual", "huber", highway=True)]
    # the torch models carry a highway in every form but the paper's; trees never do
    nn_forms = candidates(get_spec("lstm_12"), full)
    assert nn_forms[0] == PAPER and all(f.highway for f in nn_forms[1:]) and len(nn_forms) == 6
    assert not any(f.highway for f in forms)
    paper = TrainingConfig(target="absolute", loss="mse")
    assert candidates(get_spec("nn"), paper) == [PAPER]
    with pytest.raises(ValueError, match="stacked cannot fit loss 'l1'"):
        candidates(get_spec("stacked"), TrainingConfig(loss="l1"))


def test_a_highway_starts_at_the_ridge_solution_and_the_network_at_zero():
    """The highway's ridge start (training.models.Highway.init_ridge) solves the normal
    equations: on noiseless linear data it recovers the map, and the trainer's start
    (trainers.start_linear) makes the whole model that linear model before the first step."""
    from training.models import Highway, Normalizer, build_model
    from training.trainers import start_linear

    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(500, 4, 3)).astype(np.float32))
    w = rng.normal(size=(12, 6)).astype(np.float32)
    y = (x.flatten(1) @ torch.from_numpy(w) + 0.5).view(-1, 3, 2)
    h = Highway(4, 3, 3, 2)
    h.init_ridge(x, y, alpha=1e-6)
    np.testing.assert_allclose(h(x).detach().numpy(), y.numpy(), atol=1e-3)

    class T:  # the two attributes start_linear reads
        splits = {"train": type("S", (), {"x": x, "y": y})()}

    for name, arch in (("nn", {}), ("lstm_12", {"hidden": 8})):
        model = build_model(name, n_features=3, n_targets=2, n_obs=4, n_pred=3, highway=True,
                            **arch)  # fmt: skip
        norm = Normalizer().fit(y.numpy())
        start_linear(model, T, norm)
        with torch.no_grad():
            pred = norm.inverse_transform(model(x))
        np.testing.assert_allclose(pred.numpy(), y.numpy(), atol=0.05)
        assert model.arch["highway"] is True


def test_a_model_without_a_highway_is_unchanged_and_old_checkpoints_have_none(tmp_path):
    from training.models import build_model

    model = build_model("lstm_12", n_features=3, n_targets=2, hidden=8)
    assert model.highway is None and model.arch["highway"] is False
    arch = dict(model.arch)
    del arch["highway"], arch["n_obs"]  # a checkpoint written before the highway existed
    rebuilt = build_model(**arch)
    assert rebuilt.highway is None


def test_stacked_is_ridge_and_trees_under_a_linear_meta_learner_on_every_output():
    """Stack: a linear target is predicted almost exactly (the Ridge carries it and the
    meta-learner weights it), one fitted forest serves every output, and it survives the
    checkpoint."""
    from training.baselines import Stack

    rng = np.random.default_rng(2)
    x = rng.normal(size=(300, 3, 2)).astype(np.float32)
    y = np.stack([x[:, -1, :1] * 2.0 + 1.0, x[:, -2, 1:] - x[:, -1, :1]], axis=2)  # (B, 1, 2)
    y = np.repeat(y, 2, axis=1)  # P = 2, K = 2
    m = TreeBaseline("stacked", n_jobs=1, n_estimators=10).fit(x, y)
    assert len(m.models) == 1 and isinstance(m.models[0], Stack)
    assert len(m.models[0].meta) == 4 and m.models[0].trees.n_outputs_ == 4
    np.testing.assert_allclose(m.predict(x), y, atol=0.05)
    assert m.predict(x).shape == (300, 2, 2)
