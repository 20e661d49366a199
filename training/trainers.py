"""One small trainer per kind of model, behind one interface.

``trainer_for(spec).fit(spec, tensors, config, on_epoch) -> Fitted``: the fitted model, the
normalisers its Predictor needs (always ``x``, fitted on the training split; ``y`` for torch
models) and what the kind adds to the registry's metadata (history, fit settings, fitted
parameters). Kinds (training/specs.py):

- ``trivial``: persist / zero (training/trivial.py), nothing to fit;
- ``idm``: the IDM's least squares on the last observed state (training/idm.py), its inputs
  taken by the recipe's own mapping;
- ``tree``: XGBoost, LightGBM, stacked (training/baselines.py), early-stopped on validation;
- ``torch``: every ``build_model`` model (training/models.py) through the one loop of
  training/train.py.

The test split is never read here: the session evaluates a Fitted through its Predictor.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import torch

from training.baselines import TreeBaseline
from training.config import TrainingConfig
from training.data import IMG_HW, Tensors
from training.idm import IDM, idm_inputs
from training.models import Normalizer, build_model
from training.specs import IDM as IDM_KIND
from training.specs import TORCH, TREE, TRIVIAL, ModelSpec
from training.train import History, fit
from training.trivial import TrivialBaseline

OnEpoch = Callable[[History], None]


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


class TrivialTrainer:
    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        tr = t.splits["train"]
        model = TrivialBaseline.for_recipe(
            spec.base, t.feature_names, t.target_names, tr.y.shape[1]
        )
        return Fitted(model.fit(tr.x_raw, tr.y.numpy()), {"x": t.x_norm})


class IDMTrainer:
    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        tr = t.splits["train"]
        inputs = idm_inputs(t.dataset.recipe.name, t.feature_names, tr.x_raw)
        model = IDM().fit(*inputs, tr.y.numpy())
        return Fitted(model, {"x": t.x_norm}, {"idm": model.report})


class TreeTrainer:
    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        model = TreeBaseline(spec.base, quick=cfg.quick, seed=cfg.train_seed, n_jobs=cfg.tree_jobs)
        tr, va = t.splits["train"], t.splits["val"]
        val = (va.x.numpy(), va.y.numpy()) if len(va) else (None, None)
        model.fit(tr.x.numpy(), tr.y.numpy(), *val)
        return Fitted(model, {"x": t.x_norm}, {"validation": bool(len(va))})


class TorchTrainer:
    def fit(self, spec, t, cfg, on_epoch=None) -> Fitted:
        torch.manual_seed(cfg.train_seed)
        model = build_model(spec.base, **arch_for(spec.base, t, cfg))
        fit_cfg = cfg.fit_config()
        y_norm, history = fit(model, t, fit_cfg, on_epoch)
        meta: dict[str, Any] = {"train_config": asdict(fit_cfg), "history": history.to_dict()}
        if spec.images:
            meta["image_hw"] = list(IMG_HW)
        return Fitted(model, {"x": t.x_norm, "y": y_norm}, meta, history)


TRAINERS: dict[str, Trainer] = {
    TRIVIAL: TrivialTrainer(),
    IDM_KIND: IDMTrainer(),
    TREE: TreeTrainer(),
    TORCH: TorchTrainer(),
}


def trainer_for(spec: ModelSpec) -> Trainer:
    """The trainer of ``spec``'s kind."""
    return TRAINERS[spec.kind]
