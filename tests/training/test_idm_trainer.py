"""The IDM's trainer fits every named fit on the training split, keeps the one with the lowest
validation MAE (through the Predictor, as the learned models choose their form) and records
the choice, every candidate, and the IDM's and zero's validation MAE with and without a front
car; the test split is never read (these tensors have none)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from training import trainers
from training.data import Split, Tensors
from training.idm import FITS, idm_inputs
from training.specs import get_spec

from .test_idm import make_windows, with_outliers

# The corrected recipe's columns the IDM reads (training.idm._corrected_inputs), and its targets.
FEATURES = ["speed_long_mps", "front_found", "front_gap_m", "front_rel_speed_long_mps"]
TARGETS = ["accel_long_mps2", "accel_lat_mps2"]


def split(n: int, seed: int, outliers: bool) -> Split:
    (v, gap, closing, found), _, y = make_windows(n, seed)
    if outliers:
        y = with_outliers(y, seed + 100)
    x_raw = np.stack([v, found.astype(float), gap, -closing], axis=-1).astype(np.float32)
    return Split(x=torch.from_numpy(x_raw), y=torch.from_numpy(y.astype(np.float32)),
                 obs=torch.zeros(x_raw.shape[:2], dtype=torch.long),
                 segment=np.array([f"s{seed}"] * n), x_raw=x_raw)  # fmt: skip


def tensors(n_val: int = 400) -> Tensors:
    dataset = SimpleNamespace(recipe=SimpleNamespace(name="corrected"), feature_names=FEATURES,
                              target_names=TARGETS)  # fmt: skip
    splits = {"train": split(1500, 0, outliers=True), "val": split(n_val, 1, outliers=False)}
    return Tensors(dataset=dataset, splits=splits, x_norm=None)


def train(t: Tensors) -> trainers.Fitted:
    spec = get_spec("idm")
    return trainers.trainer_for(spec).fit(spec, t, SimpleNamespace(quick=False))


@pytest.fixture(scope="module")
def chosen():
    t = tensors()
    return t, train(t)


def test_every_fit_is_tried_and_the_lowest_validation_mae_kept(chosen):
    t, fitted = chosen
    report = fitted.meta["idm"]
    assert report is fitted.model.report  # the registry's meta is the checkpoint's report
    tried = report["fit_search"]
    assert [c["fit"] for c in tried] == [f.label for f in FITS]
    best = min(tried, key=lambda c: c["val_mae"])
    assert report["fit"] == best["fit"] and report["params"] == best["params"]
    assert report["val_mae"]["idm"] == best["val_mae"]
    # recorded as the Predictor computes it: recomputed here from the fitted model
    again = trainers.validation_mae(fitted, t, trainers.IDMTrainer.ABSOLUTE)
    assert again == pytest.approx((best["val_mae"], best["val_mae_x"]))
    # train has outliers, validation none: a robust fit wins, and beats the textbook one
    assert report["loss"] == "soft_l1"
    assert best["val_mae"] < tried[0]["val_mae"]
    assert all(set(c) == {"fit", "val_mae", "val_mae_x", "params", "at_bound"} for c in tried)


def test_the_idm_and_zero_are_measured_on_windows_with_a_front_car(chosen):
    t, fitted = chosen
    r = fitted.meta["idm"]
    va = t.splits["val"]
    y = va.y.numpy()
    front = va.x_raw[:, -1, FEATURES.index("front_found")] > 0.5
    assert r["val_windows"] == len(va) and r["val_front_windows"] == front.sum() > 0
    # zero predicts 0: its MAE is the mean |y| (computed here without the Predictor)
    assert r["val_mae"]["zero"] == pytest.approx(np.abs(y).mean(), rel=1e-5)
    assert r["val_mae_front"]["zero"] == pytest.approx(np.abs(y[front]).mean(), rel=1e-5)
    assert r["val_mae_front_x"]["zero"] == pytest.approx(np.abs(y[front, :, 0]).mean(), rel=1e-5)
    pred = fitted.model.predict(*idm_inputs("corrected", FEATURES, va.x_raw))
    assert r["val_mae_front"]["idm"] == pytest.approx(np.abs(pred - y)[front].mean(), rel=1e-5)
    # on IDM data the IDM is far better than zero, everywhere
    assert r["val_mae"]["idm"] < r["val_mae"]["zero"] / 5
    assert r["val_mae_front"]["idm"] < r["val_mae_front"]["zero"] / 5


def test_the_choice_follows_the_validation_mae(monkeypatch):
    """Scores that favour the last fit make it the one kept: the choice is validation's."""
    scores = iter(range(len(FITS), 0, -1))
    real = trainers.validation_mae

    def fake(fitted, t, form):
        if fitted.model.__class__.__name__ != "IDM" or "fit_search" in fitted.model.report:
            return real(fitted, t, form)  # the measurement against zero, after the choice
        s = float(next(scores))
        return s, s

    monkeypatch.setattr(trainers, "validation_mae", fake)
    fitted = train(tensors(n_val=50))
    assert fitted.meta["idm"]["fit"] == FITS[-1].label
    assert [c["val_mae"] for c in fitted.meta["idm"]["fit_search"]] == list(
        map(float, range(len(FITS), 0, -1))
    )


def test_without_validation_the_textbook_fit_is_kept_unchosen():
    t = tensors()
    va = t.splits["val"]
    t.splits["val"] = Split(va.x[:0], va.y[:0], va.obs[:0], va.segment[:0], va.x_raw[:0])
    r = train(t).meta["idm"]
    assert r["fit"] == FITS[0].label and r["fit_search"] is None and "val_mae" not in r


def test_models_show_prints_the_fit_its_parameters_and_the_validation_maes(chosen, tmp_path,
                                                                          capsys):  # fmt: skip
    from drivecast.cli import main
    from training.registry import Registry

    from .test_registry import register

    _, fitted = chosen
    r = fitted.meta["idm"]
    reg = Registry(str(tmp_path))
    register(reg, "idm", kind="idm", recipe="corrected", **fitted.meta)
    assert main(["models", "show", "idm", "--models", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("idm:v0001: kind idm")
    assert f"IDM fit: {r['fit']} (chosen on validation)" in out
    for name, value in r["params"].items():
        assert any(line.split()[:2] == [name, f"{value:.4f}"] for line in out.splitlines()), name
    front = next(line for line in out.splitlines() if line.startswith("front car ("))
    assert front.split()[-2:] == [f"{r['val_mae_front'][k]:.4f}" for k in ("idm", "zero")]
    assert all(f"{c['fit']}  " in out for c in r["fit_search"])
    assert main(["models", "show", "idm:1", "--json", "--models", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["idm"]["params"] == r["params"]
    assert main(["models", "show", "nope", "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no model 'nope'" in err
