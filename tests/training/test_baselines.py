"""Tree/linear baselines on flattened windows: they learn, keep shapes, and round-trip exactly."""

import numpy as np
import pytest
import torch

from training.baselines import NAMES, TreeBaseline
from training.checkpoint import load_checkpoint, save_checkpoint
from training.models import Normalizer

pytestmark = pytest.mark.slow

torch.set_num_threads(1)
T, F, P, K = 10, 4, 5, 2


def make_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """y depends on the last frame (linearly and through a threshold) and on frame 0."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, T, F)).astype(np.float32)  # (B, T, F)
    base = np.stack([x[:, -1, 0] + 0.5 * x[:, 0, 1], np.where(x[:, -1, 2] > 0, 1.0, -1.0)], 1)
    y = base[:, None, :] * np.linspace(1.0, 0.5, P)[None, :, None]  # (B, P, K)
    return x, (y + 0.05 * rng.normal(size=y.shape)).astype(np.float32)


@pytest.fixture(scope="module")
def data():
    return make_data(300, 0), make_data(100, 1)


@pytest.fixture(scope="module")
def fitted(data):
    (x, y), (xv, yv) = data
    return {n: TreeBaseline(n, quick=True, n_jobs=1).fit(x, y, xv, yv) for n in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_learns_better_than_the_mean(name, data, fitted):
    (x, y), (xv, yv) = data
    pred = fitted[name].predict(xv)
    assert pred.shape == (len(xv), P, K) and pred.dtype == np.float32
    mae = np.abs(pred - yv).mean()
    mae_mean = np.abs(y.mean(0) - yv).mean()
    assert mae < 0.5 * mae_mean, (mae, mae_mean)


@pytest.mark.parametrize("name", NAMES)
def test_save_load_and_checkpoint_round_trip(name, data, fitted, tmp_path):
    (x, _), (xv, _) = data
    model = fitted[name]
    model.save(tmp_path / "m.joblib")
    np.testing.assert_array_equal(TreeBaseline.load(tmp_path / "m.joblib").predict(xv),
                                  model.predict(xv))  # fmt: skip
    norm = Normalizer().fit(x)
    meta = {"recipe": "paper", "dataset_id": "ds", "features": list("abcd")}
    save_checkpoint(tmp_path / "m.pt", model, None, norm, meta)
    loaded, loaded_norm, loaded_meta = load_checkpoint(tmp_path / "m.pt")
    assert isinstance(loaded, TreeBaseline) and loaded.arch == model.arch
    np.testing.assert_array_equal(loaded.predict(xv), model.predict(xv))
    np.testing.assert_array_equal(loaded_norm.std, norm.std)
    assert loaded_meta == meta


def test_early_stopping_uses_the_validation_split(data):
    (x, y), (xv, yv) = data
    # A high learning rate overfits quickly: with a validation split, xgboost stops early.
    model = TreeBaseline("xgboost", quick=True, n_jobs=1, n_estimators=400, learning_rate=0.5)
    model.fit(x, y, xv, yv)
    assert model.models[0].best_iteration < 399
    lgbm = TreeBaseline("lightgbm", quick=True, n_jobs=1, n_estimators=400, learning_rate=0.5)
    lgbm.fit(x, y, xv, yv)
    assert all(m.best_iteration_ < 400 for m in lgbm.models)


def test_checks_inputs(data, fitted):
    (x, y), _ = data
    with pytest.raises(ValueError, match="unknown baseline"):
        TreeBaseline("catboost")
    with pytest.raises(ValueError, match="unknown stacked"):
        TreeBaseline("stacked", max_depth=3)
    with pytest.raises(ValueError, match="both"):
        TreeBaseline("xgboost", quick=True).fit(x, y, x_val=x)
    with pytest.raises(ValueError, match=r"\(B, 10, 4\)"):
        fitted["lightgbm"].predict(x[:, :, :3])
    with pytest.raises(RuntimeError, match="not fitted"):
        TreeBaseline("stacked").predict(x)
