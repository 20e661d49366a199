"""IDM: parameters of a known IDM are recovered from its windows (robustly, despite outliers, in
each named fit) and its rollouts reproduced."""

import math

import numpy as np
import pytest

from training.checkpoint import load_checkpoint, save_checkpoint
from training.idm import FITS, IDM, Fit, IDMParams, idm_acceleration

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


def with_outliers(y: np.ndarray, seed: int, frac: float = 0.05, size: float = -6.0) -> np.ndarray:
    """``y`` with a few windows braking hard for what the IDM cannot see (a red light, a queue
    beyond the labels): ``size`` m/s^2 added to every step of ``frac`` of the windows."""
    rng = np.random.default_rng(seed)
    out = y.copy()
    out[rng.choice(len(y), int(frac * len(y)), replace=False), :, 0] += size
    return out


def worst_relative_error(model: IDM) -> float:
    return max(abs(getattr(model.params, n) / true - 1) for n, true in TRUE.items())


@pytest.mark.parametrize("horizon", ["first", "rollout"])
def test_a_robust_fit_recovers_known_parameters_despite_outliers(horizon):
    arrays, _, y_noisy = make_windows(1500, 0)
    y = with_outliers(y_noisy, 7)
    plain = IDM(dt=DT, horizon=horizon).fit(*arrays, y)
    robust = IDM(dt=DT, loss="soft_l1", horizon=horizon).fit(*arrays, y)
    assert worst_relative_error(robust) < 0.05, robust.params
    assert worst_relative_error(plain) > 0.1, plain.params  # the outliers pull it off
    assert worst_relative_error(robust) < worst_relative_error(plain) / 4
    assert robust.report["fit"] == f"soft_l1/all/{horizon}" and robust.report["at_bound"] == []
    assert robust.report["f_scale_mps2"] == 0.5 and plain.report["f_scale_mps2"] is None


def test_a_front_fit_reads_only_windows_with_a_front_car():
    arrays, _, y_noisy = make_windows(1500, 0)
    model = IDM.for_fit(Fit("soft_l1", "front", "rollout"), dt=DT).fit(*arrays, y_noisy)
    found = arrays[3][:, -1]
    assert model.report["n_fit_windows"] == found.sum() < model.report["n_windows"] == 1500
    for name, true in TRUE.items():  # v0 too: the free term acts behind a lead as well
        assert getattr(model.params, name) == pytest.approx(true, rel=0.1), name
    with pytest.raises(ValueError, match="no training window has a front car"):
        IDM(windows="front").fit(*arrays[:3], np.zeros_like(arrays[3]), y_noisy)


def test_the_named_fits():
    assert FITS[0] == Fit() and FITS[0].label == "linear/all/first"  # the textbook fit first
    assert len({f.label for f in FITS}) == len(FITS) == 8
    with pytest.raises(ValueError, match="unknown IDM fit 'l2'"):
        Fit(loss="l2")


def test_a_checkpoint_from_before_the_fits_loads_as_the_textbook_fit(fitted):
    arch = {"name": "idm", "dt": DT, "delta": 4.0, "fit_delta": False, "min_gap_m": 0.5}
    state = fitted.state_dict()
    old = IDM.from_state_dict(arch, state)
    assert old.how == Fit() and old.params == fitted.params
    arrays, _, _ = make_windows(20, 2)
    np.testing.assert_array_equal(old.predict(*arrays), fitted.predict(*arrays))
