"""IDM: parameters of a known IDM are recovered from its windows and its rollouts reproduced."""

import math

import numpy as np
import pytest

from training.checkpoint import load_checkpoint, save_checkpoint
from training.idm import IDM, IDMParams, idm_acceleration

T, P, K, DT = 10, 5, 2, 0.1
TRUE = {"a_max": 1.4, "v0": 28.0, "time_headway": 1.3, "s0": 3.0, "b": 2.2}


def true_accel(v: float, s: float, dv: float, found: bool) -> float:
    """The IDM written out by hand, one car at a time (independent of training.idm)."""
    a, v0, t_h, s0, b = TRUE.values()
    free = 1 - (max(v, 0.0) / v0) ** 4
    if not found:
        return a * free
    s_star = max(s0 + v * t_h + v * dv / (2 * math.sqrt(a * b)), 0.0)
    return a * (free - (s_star / max(s, 0.5)) ** 2)


def make_windows(n: int, seed: int, noise: float = 0.02):
    """Windows whose last observed state is random and whose future follows the true IDM
    behind a lead car at constant speed; earlier observed frames are filler (not read)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(1.0, 30.0, n)
    found = rng.random(n) < 0.8
    gap = np.where(found, 4.0 + v * rng.uniform(0.5, 2.5, n), 0.0)
    dv = np.where(found, rng.uniform(-2.0, 3.0, n), 0.0)
    y = np.zeros((n, P, K))
    for i in range(n):
        vi, si, v_lead = v[i], gap[i], v[i] - dv[i]
        for p in range(P):
            v_next = max(vi + true_accel(vi, si, vi - v_lead, found[i]) * DT, 0.0)
            y[i, p, 0] = (v_next - vi) / DT
            si -= DT * ((vi + v_next) / 2 - v_lead)
            vi = v_next
    arrays = [np.repeat(a[:, None], T, axis=1) for a in (v, gap, dv, found)]
    y_noisy = y.copy()
    y_noisy[:, 0, 0] += noise * rng.normal(size=n)
    return arrays, y, y_noisy


@pytest.fixture(scope="module")
def fitted():
    arrays, _, y_noisy = make_windows(1500, 0)
    return IDM(dt=DT).fit(*arrays, y_noisy)


def test_recovers_known_parameters(fitted):
    for name, true in TRUE.items():
        got = getattr(fitted.params, name)
        assert got == pytest.approx(true, rel=0.1), (name, got, true)
    assert fitted.report["success"] and fitted.report["rmse_mps2"] < 0.05
    assert fitted.report["n_free_road"] > 0 and fitted.report["at_bound"] == []


def test_predictions_match_the_true_rollout(fitted):
    arrays, y_true, _ = make_windows(200, 1)
    pred = fitted.predict(*arrays)
    assert pred.shape == (200, P, K)
    np.testing.assert_array_equal(pred[..., 1], 0.0)  # lateral is not modelled
    assert np.abs(pred - y_true)[..., 0].mean() < 0.02
    # The rollout matters: later steps differ from repeating the first.
    assert np.abs(y_true[:, -1, 0] - y_true[:, 0, 0]).mean() > 0.05


def test_free_road_ignores_gap():
    p = IDMParams(**TRUE)
    v = np.array([10.0, 10.0])
    free = idm_acceleration(p, v, np.array([0.0, 5.0]), np.array([0.0, 4.0]), np.array([0, 0]))
    np.testing.assert_allclose(free, TRUE["a_max"] * (1 - (10 / 28) ** 4))
    near = idm_acceleration(p, v, np.array([5.0]), np.array([4.0]), np.array([True]))
    assert near[0] < -5.0  # closing fast on a 5 m gap: hard braking


def test_stopped_car_does_not_reverse():
    model = IDM(dt=DT)
    model.params, model.shape = IDMParams(**TRUE), {"n_pred": P, "n_targets": K}
    ones = np.ones((1, T))
    pred = model.predict(0.2 * ones, 1.0 * ones, 0.2 * ones, ones.astype(bool))
    assert pred[0, 0, 0] == pytest.approx(-0.2 / DT)  # exactly the speed it had, then 0
    np.testing.assert_allclose(pred[0, 1:, 0], 0.0)


def test_checkpoint_round_trip(fitted, tmp_path):
    arrays, _, _ = make_windows(20, 2)
    save_checkpoint(tmp_path / "idm.pt", fitted, meta={"recipe": "corrected"})
    loaded, norm, meta = load_checkpoint(tmp_path / "idm.pt")
    assert loaded.params == fitted.params and norm is None and meta == {"recipe": "corrected"}
    np.testing.assert_array_equal(loaded.predict(*arrays), fitted.predict(*arrays))


def test_checks_inputs():
    arrays, y, _ = make_windows(5, 3)
    with pytest.raises(ValueError, match=r"\(B, T\)"):
        IDM().fit(arrays[0][:, :5], *arrays[1:], y)
    with pytest.raises(RuntimeError, match="not fitted"):
        IDM().predict(*arrays)
    bad = arrays[1].copy()
    bad[arrays[3]] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        IDM().fit(arrays[0], bad, *arrays[2:], y)
