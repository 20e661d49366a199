"""What a learned model is fitted to predict, and with which loss: chosen on validation.

A ``Form`` is a target and a loss:

- ``target``: ``absolute`` (the accelerations themselves, the paper's) or ``residual`` (their
  change over persistence: each target minus its last observed value as the recipe feeds it
  back, ``training.trivial.persistence``). The Predictor adds persistence back to a residual
  model's output (training/predictor.py), so predictions and the ``predictions`` table are in
  m/s^2 either way, and the server, which predicts through the same Predictor, agrees;
- ``loss``: ``mse`` (the paper's), ``l1`` (the metric the report gives: MAE) or ``huber``, for
  the torch models (training/train.py) and the trees (training/baselines.py; ``stacked`` fits
  ``mse`` only: its Ridge and meta-learner are least squares).

``TrainingConfig.target`` / ``loss`` name one, or ``search``: ``candidates`` is then every
combination the model can fit, each fitted on the training split and early-stopped on
validation, and the trainer keeps the one with the lowest validation MAE (m/s^2, all targets,
all horizons; the paper's form first, so it wins ties). ``--target absolute --loss mse`` is the
paper-faithful form. A ``quick`` smoke run does not search: ``search`` means the paper's form.
The chosen form and every candidate's validation MAE are recorded in the checkpoint and the
registry's meta (``target_form``, ``loss``, ``form_search``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from training.baselines import LOSSES, STACKED_LOSSES
from training.config import TrainingConfig
from training.data import Tensors
from training.specs import ModelSpec
from training.trivial import persistence

SEARCH = "search"
TARGETS = ("absolute", "residual")


@dataclass(frozen=True)
class Form:
    """A target form (``absolute`` | ``residual``) and a loss (``mse`` | ``l1`` | ``huber``)."""

    target: str
    loss: str

    @property
    def label(self) -> str:
        return f"{self.target}/{self.loss}"


PAPER = Form("absolute", "mse")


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
    return [Form(t, loss) for t in targets for loss in losses]


def residual_tensors(t: Tensors) -> Tensors:
    """``t`` with every split's ``y`` replaced by its change over persistence (m/s^2); inputs,
    normalisers and embeddings are shared, not copied."""
    splits = {}
    for name, s in t.splits.items():
        base = persistence(t.feature_names, t.target_names, s.y.shape[1], s.x_raw)
        splits[name] = dataclasses.replace(s, y=s.y - torch.from_numpy(base))
    return dataclasses.replace(t, splits=splits)
