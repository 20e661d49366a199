"""The four kinds of model, told apart in one place: ``kind_of(model)`` is the model's ``Kind``,
which says how a checkpoint holds it (training/checkpoint.py) and how it runs on raw windows
(training/predictor.py).

- ``torch``: a ``build_model`` module (training/models.py); the checkpoint holds its
  ``state_dict``, checked at save time to rebuild from ``arch``. It runs through the Predictor's
  batched forward (normalised inputs, camera vectors or images, the ``y`` normaliser
  inverted), so its ``predict`` is None;
- ``tree``: a ``TreeBaseline`` (training/baselines.py), held as its joblib bytes in a uint8
  tensor; it reads the normalised ``x``;
- ``idm``: an ``IDM`` (training/idm.py), held as its fitted parameters; it reads its inputs by
  the recipe's own mapping;
- ``trivial``: a ``TrivialBaseline`` (persist or zero, training/trivial.py), all of it in
  ``arch``; it reads the raw ``x``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from training.baselines import TreeBaseline
from training.idm import IDM, idm_predict
from training.models import Normalizer, build_model
from training.specs import IDM as IDM_KIND
from training.specs import TORCH, TREE, TRIVIAL
from training.trivial import TrivialBaseline

Model = nn.Module | TreeBaseline | IDM | TrivialBaseline
# (model, x_raw (B, T, F) raw windows, the x normaliser, the checkpoint's meta) -> (B, P, K)
Predict = Callable[[Any, np.ndarray, Normalizer | None, Mapping[str, Any]], np.ndarray]


@dataclass(frozen=True)
class Kind:
    """One kind of model: its name (the checkpoint's ``kind``), its class, the checkpoint's
    ``state`` of a model (given its ``arch``), the model rebuilt from ``arch`` and ``state``,
    and its prediction on raw windows (None: the Predictor's torch forward)."""

    name: str
    cls: type
    state: Callable[[Any, dict[str, Any]], Any]
    rebuild: Callable[[dict[str, Any], Any], Any]
    predict: Predict | None = None


def _torch_state(model: nn.Module, arch: dict[str, Any]) -> dict[str, torch.Tensor]:
    state = model.state_dict()
    rebuilt = build_model(**arch).state_dict()
    want = {k: tuple(v.shape) for k, v in state.items()}
    got = {k: tuple(v.shape) for k, v in rebuilt.items()}
    if want != got:
        diff = sorted(set(want.items()) ^ set(got.items()))[:5]
        raise ValueError(f"arch {arch} does not rebuild this model; first differences: {diff}")
    return state


def _torch_rebuild(arch: dict[str, Any], state: Mapping[str, torch.Tensor]) -> nn.Module:
    model = build_model(**arch)
    model.load_state_dict(state)
    model.eval()
    return model


def _tree_state(model: TreeBaseline, arch: dict[str, Any]) -> torch.Tensor:
    return torch.frombuffer(bytearray(model.to_bytes()), dtype=torch.uint8)


def _tree_rebuild(arch: dict[str, Any], state: torch.Tensor) -> TreeBaseline:
    return TreeBaseline.from_bytes(state.numpy().tobytes())


def _tree_predict(model: TreeBaseline, x_raw: np.ndarray, x_norm, meta) -> np.ndarray:
    return model.predict(x_norm.transform(x_raw))


def _idm_predict(model: IDM, x_raw: np.ndarray, x_norm, meta) -> np.ndarray:
    return idm_predict(model, meta["recipe"], list(meta["feature_names"]), x_raw)


def _trivial_predict(model: TrivialBaseline, x_raw: np.ndarray, x_norm, meta) -> np.ndarray:
    return model.predict(x_raw)


KINDS = (
    Kind(TORCH, nn.Module, _torch_state, _torch_rebuild),
    Kind(TREE, TreeBaseline, _tree_state, _tree_rebuild, _tree_predict),
    Kind(IDM_KIND, IDM, lambda m, arch: m.state_dict(), IDM.from_state_dict, _idm_predict),
    Kind(TRIVIAL, TrivialBaseline, lambda m, arch: {},
         lambda arch, state: TrivialBaseline.from_arch(arch), _trivial_predict),
)  # fmt: skip
BY_NAME = {k.name: k for k in KINDS}


def kind_of(model: Any) -> Kind:
    """The Kind of ``model``; TypeError for anything else."""
    for kind in KINDS:
        if isinstance(model, kind.cls):
            return kind
    raise TypeError(f"a {type(model).__name__} is no kind of model ({', '.join(BY_NAME)})")
