"""The replay's per-step rules are written once and take numpy arrays and torch tensors alike
(closed-loop fine-tuning rolls them out in torch, simulation/finetune.py): each gives the same
numbers either way, and the smoothing's matrix is the smoothing."""

from __future__ import annotations

import numpy as np
import torch

from feature_store.recipes import RECIPES
from serving.predictor import smooth, smoothing_weights
from simulation.policy import ACCEL_BOUNDS_MPS2, applied
from simulation.replay import moved
from training.trivial import TrivialBaseline, persistence

RNG = np.random.default_rng(0)


def test_applied_clips_and_never_reverses_on_numpy_and_torch_alike():
    pred = np.array([-20.0, -3.0, 0.5, 8.0, np.nan])
    speed = np.array([10.0, 0.1, 5.0, 5.0, 5.0])
    a, v = applied(pred, speed, 0.1)
    assert np.allclose(a[:4], [-9.0, -1.0, 0.5, 5.0]) and np.isnan(a[4])  # 0.1 m/s stops
    assert np.allclose(v[:4], [9.1, 0.0, 5.05, 5.5]) and np.isnan(v[4])
    ta, tv = applied(torch.from_numpy(pred), torch.from_numpy(speed), 0.1, ACCEL_BOUNDS_MPS2)
    assert np.allclose(ta.numpy(), a, equal_nan=True) and np.allclose(tv.numpy(), v, equal_nan=True)


def test_moved_is_the_trapezoid_and_the_path_gap_on_numpy_and_torch_alike():
    args = [RNG.uniform(0, 30, 6) for _ in range(7)]
    pos, gap, rel = moved(*args)
    p0, v0, v1, dt, lg, lp, lead = args
    assert np.allclose(pos, p0 + (v0 + v1) / 2 * dt)
    assert np.allclose(gap, lg + lp - pos) and np.allclose(rel, lead - v1)
    for a, b in zip(moved(*map(torch.from_numpy, args)), (pos, gap, rel), strict=True):
        assert np.allclose(a.numpy(), b)


def test_the_smoothing_weights_are_the_smoothing():
    recipe = RECIPES["corrected"]
    for length in (recipe.past, recipe.past + recipe.smoothing.preceding):
        series = RNG.normal(size=(3, length, 4))
        w = smoothing_weights(length, recipe)
        assert w.shape == (recipe.past, length)
        assert np.allclose(w @ series, smooth(series, recipe), atol=1e-6)
        t = (torch.from_numpy(w) @ torch.from_numpy(series)).float().numpy()
        assert np.abs(t - smooth(series, recipe)).max() <= 1e-6
        assert np.allclose(w.sum(axis=1), 1.0)  # an average


def test_persistence_of_a_tensor_is_persistence_and_differentiable():
    names, targets = ["a", "accel_x", "b", "accel_y"], ["accel_x", "accel_y"]
    x = RNG.normal(size=(4, 10, 4)).astype(np.float32)
    want = persistence(names, targets, 5, x)
    assert want.dtype == np.float32 and want.shape == (4, 5, 2)
    base = TrivialBaseline.for_recipe("persist", names, targets, 5)
    assert np.array_equal(base.predict(x), want)
    t = torch.from_numpy(x).requires_grad_()
    got = persistence(names, targets, 5, t)
    assert np.array_equal(got.detach().numpy(), want)
    got.sum().backward()
    assert t.grad[:, -1, [1, 3]].eq(5).all() and t.grad.sum() == 4 * 2 * 5
