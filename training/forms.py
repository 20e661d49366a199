"""What a learned model is fitted to predict, and with which loss: chosen on validation.

A ``Form`` is a target, a loss and, for the torch models that have one, a linear highway:

- ``target``: ``absolute`` (the accelerations themselves, the paper's) or ``residual`` (their
  change over persistence: each target minus its last observed value as the recipe feeds it
  back, ``training.trivial.persistence``). The Predictor adds persistence back to a residual
  model's output (training/predictor.py), so predictions and the ``predictions`` table are in
  m/s^2 either way, and the server, which predicts through the same Predictor, agrees;
- ``loss``: ``mse`` (the paper's), ``l1`` (the metric the report gives: MAE) or ``huber``, for
  the torch models (training/train.py) and the trees (training/baselines.py; ``stacked`` fits
  ``mse`` only: its Ridge and meta-learner are least squares);
- ``highway``: the torch models that can (``nn`` and the LSTMs: ``training.models.has_highway``)
  carry a linear map of the whole window beside the network (``training.models.Highway``,
  LSTNet's), started at the ridge solution with the network's output at zero
  (training/trainers.py), in every form but the paper's. The paper's form is the paper's
  model: no highway. On the 60-segment world of docs/EXPERIMENTS.md the highway took ``nn``'s
  validation MAE x from 0.235 (residual/l1, the last frame's MLP) to 0.137 and the LSTM's from
  0.178 to 0.144: without it, every torch fit overfitted the 24 training segments before it
  matched a linear extrapolation of the lagged accelerations.

``TrainingConfig.target`` / ``loss`` name one, or ``search``: ``candidates`` is then every
combination the model can fit, each fitted on the training split and early-stopped on
validation, and the trainer keeps the one with the lowest validation MAE (m/s^2, all targets,
all horizons; the paper's form first, so it wins ties). ``--target absolute --loss mse`` is the
paper-faithful form. A ``quick`` smoke run does not search: ``search`` means the paper's form.
The chosen form and every candidate's validation MAE are recorded in the checkpoint and the
registry's meta (``target_form``, ``loss``, ``highway``, ``form_search``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from training.baselines import LOSSES, STACKED_LOSSES
from training.config import TrainingConfig
from training.data import Tensors
from training.models import has_highway
from training.specs import ModelSpec
from training.trivial import persistence

SEARCH = "search"
TARGETS = ("absolute", "residual")


@dataclass(frozen=True)
class Form:
    """A target form (``absolute`` | ``residual``), a loss (``mse`` | ``l1`` | ``huber``) and
    whether the torch model carries a linear highway."""

    target: str
    loss: str
    highway: bool = False

    @property
    def label(self) -> str:
        return f"{self.target}/{self.loss}" + ("+highway" if self.highway else "")


PAPER = Form("absolute", "mse")


def with_highway(spec: ModelSpec, target: str, loss: str) -> Form:
    """The form ``(target, loss)`` of ``spec``: with a highway when its model can carry one
    (``has_highway``), unless it is the paper's form."""
    paper = (target, loss) == (PAPER.target, PAPER.loss)
    return Form(target, loss, has_highway(spec.base) and not paper)


def losses_for(spec: ModelSpec) -> tuple[str, ...]:
    """The losses model ``spec`` can fit."""
    return STACKED_LOSSES if spec.base == "stacked" else LOSSES


def candidates(spec: ModelSpec, cfg: TrainingConfig) -> list[Form]:
    """The forms to fit for ``spec`` under ``cfg`` (one when nothing is searched); ValueError
    for a loss the model cannot fit."""
    if cfg.quick:
        targets = (PAPER.target,) if cfg.target == SEARCH else (cfg.target,)
        losses = (PAPER.loss,) if cfg.loss == SEARCH else (cfg.loss,)
    else:
        targets = TARGETS if cfg.target == SEARCH else (cfg.target,)
        losses = losses_for(spec) if cfg.loss == SEARCH else (cfg.loss,)
    bad = [loss for loss in losses if loss not in losses_for(spec)]
    if bad:
        raise ValueError(
            f"{spec.name} cannot fit loss {bad[0]!r}; one of {', '.join(losses_for(spec))}"
        )
    return [with_highway(spec, t, loss) for t in targets for loss in losses]


# The second stage of a searched fit (training/trainers.py ``FormSearch``): once target, loss and
# highway are chosen, the chosen form is refitted in each of these alternatives to the model's
# defaults (keys of the tree's estimator, ``TreeBaseline`` params, the torch model's
# architecture or ``FitConfig``), and the best on validation is kept. Small on purpose: one
# step more or less capacity and regularisation each, at a cost of one or two fits.
SETTINGS: dict[str, tuple[dict[str, Any], ...]] = {
    "lightgbm": ({"num_leaves": 15, "min_child_samples": 50},
                 {"num_leaves": 7, "min_child_samples": 100}),
    "xgboost": ({"max_depth": 4, "min_child_weight": 20},),
    "stacked": ({"max_features": 1.0}, {"cv": 5}),
    "nn": ({"hidden": (32, 16)}, {"weight_decay": 1e-4}),
    "lstm_12": ({"hidden": 64}, {"weight_decay": 1e-4}),
    "lstm_front": ({"weight_decay": 1e-4},),
    "lstm_all": ({"weight_decay": 1e-4},),
    # Its camera-channel dropout (default 0.6) chosen on validation too: one region channel
    # carries a rare cue (a brake light, a light far ahead) that a model can lean on or ignore.
    "lstm_front_roi": ({"cam_dropout": 0.3}, {"cam_dropout": 0.8}, {"weight_decay": 1e-4}),
}  # fmt: skip


def settings_for(spec: ModelSpec) -> tuple[dict[str, Any], ...]:
    """The alternative settings the second stage of a search tries for ``spec``."""
    return SETTINGS.get(spec.base, ())


def residual_tensors(t: Tensors) -> Tensors:
    """``t`` with every split's ``y`` replaced by its change over persistence (m/s^2); inputs,
    normalisers and embeddings are shared, not copied."""
    splits = {}
    for name, s in t.splits.items():
        base = persistence(t.feature_names, t.target_names, s.y.shape[1], s.x_raw)
        splits[name] = dataclasses.replace(s, y=s.y - torch.from_numpy(base))
    return dataclasses.replace(t, splits=splits)
