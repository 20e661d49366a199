"""One small trainer per kind of model, behind one interface.

``trainer_for(spec).fit(spec, tensors, config, on_epoch) -> Fitted``: the fitted model, the
normalisers its Predictor needs (always ``x``, fitted on the training split; ``y`` for torch
models) and what the kind adds to the registry's metadata (history, fit settings, fitted
parameters). Kinds (training/specs.py):

- ``trivial``: persist / zero (training/trivial.py), nothing to fit;
- ``idm``: the IDM's bounded least squares (training/idm.py), its inputs taken by the recipe's
  own mapping, in each named fit (``training.idm.FITS``: loss, windows, horizon); the one with
  the lowest validation MAE is kept and every candidate recorded, as for the learned kinds;
- ``tree``: XGBoost, LightGBM, stacked (training/baselines.py), early-stopped on validation;
- ``torch``: every ``build_model`` model (training/models.py) through the one loop of
  training/train.py.

The learned kinds (tree, torch) are fitted in each candidate ``Form`` (training/forms.py:
absolute or residual targets, and the loss) and the one with the lowest validation MAE is kept;
its form and every candidate's validation MAE go into the metadata.

The test split is never read here: the session evaluates a Fitted through its Predictor.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Protocol

import numpy as np
import torch

from training.baselines import TreeBaseline
from training.config import TrainingConfig
from training.data import IMG_HW, Tensors
from training.forms import Form, candidates, residual_tensors, settings_for
from training.idm import FITS, IDM, idm_inputs
from training.models import Normalizer, build_model
from training.predictor import Predictor
from training.specs import IDM as IDM_KIND
from training.specs import TORCH, TREE, TRIVIAL, ModelSpec
from training.train import FitConfig, History, fit
from training.trivial import TrivialBaseline

OnEpoch = Callable[[History], None]
# The highway's ridge penalty on standardised inputs and targets: 1 beat 10 and 100 on the
# validation split of the 60-segment world (docs/EXPERIMENTS.md).
RIDGE_ALPHA = 1.0
log = logging.getLogger("drivecast.train")


@dataclass
class Fitted:
    """A fitted model, its normalisers and the metadata its kind adds."""

    model: Any
    norms: dict[str, Normalizer]
    meta: dict[str, Any] = field(default_factory=dict)
    history: History | None = None


class Trainer(Protocol):
    def fit(
        self, spec: ModelSpec, t: Tensors, cfg: TrainingConfig, on_epoch: OnEpoch | None = None
    ) -> Fitted: ...


def conv_arch(cfg: TrainingConfig) -> dict[str, Any]:
    """The image encoder's size (CNNEncoder's defaults unless quick)."""
    return {"embed_dim": 16, "channels": [8, 16, 16]} if cfg.quick else {}


def arch_for(base: str, t: Tensors, cfg: TrainingConfig) -> dict[str, Any]:
    """Architecture arguments of torch model ``base`` on tensors ``t``."""
    f, k = len(t.feature_names), len(t.target_names)
    conv = conv_arch(cfg)
    if base.startswith("lstm_"):
        arch = {
            "n_features": f,
            "n_targets": k,
            "cell": cfg.cell,
            "hidden": 16 if cfg.quick else 128,
        }
        if base != "lstm_12":
            arch |= {
                "emb_dim": t.emb_dim,
                "cam_proj": 8 if cfg.quick else 16,
                "cam_hidden": 8 if cfg.quick else 16,
                "cam_dropout": cfg.cam_dropout,
            }
        return arch
    if base == "nn":
        return {"n_features": f, "n_targets": k}
    if base == "cnn":
        return {"n_targets": k} | conv
    if base == "nn_cnn":
        return {"n_features": f, "n_targets": k} | conv
    raise ValueError(f"{base!r} is not a torch model")


# The LSTMs' optimisation (FitConfig overrides) in every form but the paper's (those with a
# highway, training/forms.py) outside quick runs: a cosine schedule over LSTM_EPOCHS. Chosen on
# the validation split of the 204-segment world (docs/EXPERIMENTS.md): lstm_12 residual/l1
# reached MAE x 0.130 in 30 epochs against 0.132 in 73 at a constant rate, at 40 % of the time.
# ``nn`` keeps the constant rate: 100 cosine epochs gave it 0.136 against 0.132 at a constant
# rate, for an epoch ten times cheaper than the LSTM's. The paper's form keeps the constant rate
# and up to 150 epochs, so ``make train`` (the paper's form) keeps its models and its time.
LSTM_EPOCHS = 30


def fit_defaults(base: str, cfg: TrainingConfig, highway: bool) -> dict[str, Any]:
    """``FitConfig`` overrides of torch model ``base`` with(out) a highway under ``cfg``
    (--epochs wins)."""
    if cfg.quick or not highway or not base.startswith("lstm_"):
        return {}
    return {"schedule": "cosine"} | ({"epochs": LSTM_EPOCHS} if cfg.epochs is None else {})


class TrivialTrainer:
    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        tr = t.splits["train"]
        model = TrivialBaseline.for_recipe(
            spec.base, t.feature_names, t.target_names, tr.y.shape[1]
        )
        return Fitted(model.fit(tr.x_raw, tr.y.numpy()), {"x": t.x_norm})


class IDMTrainer:
    """The IDM in each of ``training.idm.FITS`` on the training split; keeps the one with the
    lowest validation MAE (all targets, all horizons, through ``validation_mae``: the Predictor)
    and records every candidate, and the IDM's and zero's validation MAE over all windows and
    over those with a front car at the last observed frame (``val_mae_front``)."""

    ABSOLUTE = Form("absolute", "mse")  # the IDM predicts accelerations (validation_mae's form)

    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        tr, va = t.splits["train"], t.splits["val"]
        inputs = idm_inputs(t.dataset.recipe.name, t.feature_names, tr.x_raw)
        fits = [f for f in FITS if f.windows == "all" or inputs[3][:, -1].any()]
        if not len(va):
            log.warning(f"{spec.name}: no validation windows: fitted {fits[0].label}, not chosen")
            fits = fits[:1]
        best: tuple[float, Fitted] | None = None
        tried = []
        for how in fits:
            fitted = Fitted(IDM.for_fit(how).fit(*inputs, tr.y.numpy()), {"x": t.x_norm})
            if len(fits) == 1:
                best = (float("nan"), fitted)
                break
            mae, mae_x = validation_mae(fitted, t, self.ABSOLUTE)
            r = fitted.model.report
            tried.append({"fit": how.label, "val_mae": mae, "val_mae_x": mae_x,
                          "params": r["params"], "at_bound": r["at_bound"]})  # fmt: skip
            log.info(f"{spec.name} {how.label}: validation MAE {mae:.4f} (x {mae_x:.4f}) m/s^2")
            if best is None or mae < best[0]:
                best = (mae, fitted)
        assert best is not None
        fitted = best[1]
        model = fitted.model
        model.report["fit_search"] = tried or None
        if len(va):
            model.report |= self.against_zero(fitted, t)
            log.info(f"{spec.name}: chose {model.report['fit']} on validation")
        fitted.meta = {"idm": model.report}
        return fitted

    def against_zero(self, fitted: Fitted, t: Tensors) -> dict[str, Any]:
        """Validation MAE (all targets, and x) of the IDM and of zero, over every window and
        over those with a front car at the last observed frame (None where there is none)."""
        va = t.splits["val"]
        zero = TrivialBaseline.for_recipe("zero", t.feature_names, t.target_names, va.y.shape[1])
        models = {"idm": fitted, "zero": Fitted(zero, {"x": t.x_norm})}
        front = idm_inputs(t.dataset.recipe.name, t.feature_names, va.x_raw)[3][:, -1]
        sel = torch.from_numpy(front)
        tf = replace(t, splits={"val": replace(va, x=va.x[sel], y=va.y[sel], obs=va.obs[sel],
                                               segment=va.segment[front],
                                               x_raw=va.x_raw[front])})  # fmt: skip
        out: dict[str, Any] = {"val_windows": len(va), "val_front_windows": int(front.sum())}
        for key, tt in (("val_mae", t), ("val_mae_front", tf)):
            maes = {n: validation_mae(f, tt, self.ABSOLUTE) if len(tt.splits["val"]) else
                    (None, None) for n, f in models.items()}  # fmt: skip
            out[key] = {n: m[0] for n, m in maes.items()}
            out[f"{key}_x"] = {n: m[1] for n, m in maes.items()}
        return out


class TreeTrainer:
    def fit(self, spec, t, cfg, on_epoch=None, loss="mse", highway=False, settings=None):
        model = TreeBaseline(
            spec.base,
            quick=cfg.quick,
            seed=cfg.train_seed,
            n_jobs=cfg.tree_jobs,
            loss=loss,
            **(settings or {}),
        )
        tr, va = t.splits["train"], t.splits["val"]
        val = (va.x.numpy(), va.y.numpy()) if len(va) else (None, None)
        model.fit(tr.x.numpy(), tr.y.numpy(), *val)
        return Fitted(model, {"x": t.x_norm}, {"validation": bool(len(va))})


def start_linear(model: torch.nn.Module, t: Tensors, y_norm: Normalizer) -> None:
    """Start a model with a highway at the ridge solution of the training windows
    (standardised targets), its network's output layer at zero: the fit begins as the linear
    model (training.models.Highway)."""
    tr = t.splits["train"]
    model.highway.init_ridge(tr.x, torch.as_tensor(y_norm.transform(tr.y)), RIDGE_ALPHA)
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()


class TorchTrainer:
    def fit(self, spec, t, cfg, on_epoch=None, loss="mse", highway=False, settings=None):
        """``settings`` override the architecture (``arch_for``) or the optimisation
        (``FitConfig``: weight_decay, patience, ...), whichever names the key."""
        torch.manual_seed(cfg.train_seed)
        fit_keys = {f.name for f in fields(FitConfig)}
        settings = settings or {}
        arch = arch_for(spec.base, t, cfg) | ({"highway": True} if highway else {})
        arch |= {k: v for k, v in settings.items() if k not in fit_keys}
        model = build_model(spec.base, **arch)
        fit_cfg = replace(cfg.fit_config(), loss=loss, **fit_defaults(spec.base, cfg, highway)
                          | {k: v for k, v in settings.items() if k in fit_keys})  # fmt: skip
        init = start_linear if highway else None
        y_norm, history = fit(model, t, fit_cfg, on_epoch, init=init)
        meta: dict[str, Any] = {"train_config": asdict(fit_cfg), "history": history.to_dict()}
        if spec.images:
            meta["image_hw"] = list(IMG_HW)
        return Fitted(model, {"x": t.x_norm, "y": y_norm}, meta, history)


class FormSearch:
    """A learned kind's trainer run in each candidate Form (training/forms.py), then the chosen
    form in each of its base's alternative settings (``forms.SETTINGS``) when the form was
    searched; keeps the fit with the lowest validation MAE and records every try."""

    def __init__(self, inner: TreeTrainer | TorchTrainer) -> None:
        self.inner = inner

    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        forms = candidates(spec, cfg)
        if len(forms) == 1:
            return self.record(self.fit_form(spec, t, cfg, forms[0], {}, on_epoch), forms[0], {})
        if not len(t.splits["val"]):
            raise ValueError(f"{spec.name}: no validation windows to choose target and loss on")
        tried: list[dict[str, Any]] = []
        best: tuple[float, Form, dict[str, Any], Fitted] | None = None

        def attempt(form: Form, settings: dict[str, Any]) -> None:
            nonlocal best
            fitted = self.fit_form(spec, t, cfg, form, settings, on_epoch)
            mae, mae_x = validation_mae(fitted, t, form)
            tried.append({"target_form": form.target, "loss": form.loss, "highway": form.highway,
                          "settings": settings, "val_mae": mae, "val_mae_x": mae_x})  # fmt: skip
            what = form.label + "".join(f" {k}={v}" for k, v in settings.items())
            log.info(f"{spec.name} {what}: validation MAE {mae:.4f} (x {mae_x:.4f}) m/s^2")
            if best is None or mae < best[0]:
                best = (mae, form, settings, fitted)

        for form in forms:  # the first stage: every form in the model's defaults
            attempt(form, {})
        assert best is not None
        for alternative in settings_for(spec):  # the second: the chosen form's alternatives
            attempt(best[1], alternative)
        assert best is not None
        _, form, settings, fitted = best
        log.info(f"{spec.name}: chose {form.label} {settings or 'default settings'} on validation")
        return self.record(fitted, form, settings, tried)

    @staticmethod
    def record(fitted: Fitted, form: Form, settings: dict[str, Any], tried=None) -> Fitted:
        fitted.meta |= {"target_form": form.target, "loss": form.loss, "highway": form.highway,
                        "settings": settings, "form_search": tried}  # fmt: skip
        return fitted

    def fit_form(self, spec, t, cfg, form: Form, settings: dict[str, Any], on_epoch=None):
        """``spec`` fitted in ``form`` (its targets residual or absolute, its loss, its
        highway) with ``settings`` over its defaults."""
        tt = residual_tensors(t) if form.target == "residual" else t
        return self.inner.fit(spec, tt, cfg, on_epoch, loss=form.loss, highway=form.highway,
                              settings=settings)  # fmt: skip


def validation_predictions(fitted: Fitted, t: Tensors, form: Form) -> np.ndarray:
    """(W, P, K) m/s^2 predictions of ``fitted`` (fitted in ``form``) on ``t``'s validation
    split, through the Predictor the evaluation and the server use (any kind: the IDM's reads
    the recipe's name)."""
    meta = {"feature_names": t.feature_names, "target_names": t.target_names,
            "past": t.splits["val"].x.shape[1], "future": t.splits["val"].y.shape[1],
            "target_form": form.target, "recipe": t.dataset.recipe.name}  # fmt: skip
    p = Predictor(fitted.model, meta, x_norm=fitted.norms.get("x"),
                  y_norm=fitted.norms.get("y"), emb_prep=t.emb_prep)  # fmt: skip
    return p.predict_split(t, "val")


def validation_mae(fitted: Fitted, t: Tensors, form: Form) -> tuple[float, float]:
    """``(MAE over all targets, MAE of the first target)`` in m/s^2 of ``fitted`` on ``t``'s
    validation split (``validation_predictions``)."""
    err = abs(validation_predictions(fitted, t, form) - t.splits["val"].y.numpy())  # (W, P, K)
    return float(err.mean()), float(err[..., 0].mean())


TRAINERS: dict[str, Trainer] = {
    TRIVIAL: TrivialTrainer(),
    IDM_KIND: IDMTrainer(),
    TREE: FormSearch(TreeTrainer()),
    TORCH: FormSearch(TorchTrainer()),
}


def trainer_for(spec: ModelSpec) -> Trainer:
    """The trainer of ``spec``'s kind."""
    return TRAINERS[spec.kind]
