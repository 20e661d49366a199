"""The trivial baselines every table starts with: persistence and zero.

- ``persist``: the last observed value of each target, held for all P future frames. The value
  is the target as the recipe feeds it back as an input (``past_targets_as_inputs``: smoothed
  with the recipe's input smoothing, causal in the corrected recipe), so persistence sees
  exactly what every learned model sees and nothing more.
- ``zero``: 0 m/s^2 for every target and frame.

Both read the raw (unnormalised) window ``x_raw`` (B, T, F) and return (B, P, K) float32 in
m/s^2; ``fit`` only checks and records shapes. ``arch`` rebuilds a fitted one (checkpoint.py).
``persistence`` (what a residual model's output is added to) takes a numpy array or a torch
tensor alike, so the differentiable forward of closed-loop fine-tuning (simulation/finetune.py)
adds back the same persistence as every prediction.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

NAMES = ("persist", "zero")


class TrivialBaseline:
    """``persist`` or ``zero`` (module docstring); ``target_index`` are the input columns of the
    targets, in target order (persist only)."""

    def __init__(self, name: str, n_pred: int, target_index: Sequence[int]) -> None:
        if name not in NAMES:
            raise ValueError(f"unknown trivial baseline {name!r}; one of {list(NAMES)}")
        self.name, self.n_pred, self.target_index = (
            name,
            int(n_pred),
            [int(i) for i in target_index],
        )
        self.arch: dict[str, Any] = {
            "name": name,
            "n_pred": self.n_pred,
            "target_index": self.target_index,
        }

    @classmethod
    def for_recipe(
        cls, name: str, feature_names: Sequence[str], target_names: Sequence[str], n_pred: int
    ) -> TrivialBaseline:
        """The baseline for a dataset's input and target columns; persistence needs every target
        among the inputs (a recipe with ``past_targets_as_inputs``)."""
        missing = [t for t in target_names if t not in feature_names]
        if name == "persist" and missing:
            raise ValueError(
                f"persist needs the past targets as inputs; this recipe's inputs lack {missing}"
            )
        index = [list(feature_names).index(t) for t in target_names] if not missing else []
        return cls(name, n_pred, index if name == "persist" else [0] * len(target_names))

    def fit(self, x_raw: np.ndarray, y: np.ndarray) -> TrivialBaseline:
        """Nothing to learn: checks that ``y`` (B, P, K) fits this baseline."""
        if y.ndim != 3 or y.shape[1:] != (self.n_pred, len(self.target_index)):
            raise ValueError(
                f"y must be (B, {self.n_pred}, {len(self.target_index)}), got {y.shape}"
            )
        return self

    def predict(self, x_raw: np.ndarray) -> np.ndarray:
        """``x_raw`` (B, T, F) raw inputs → (B, P, K) float32, m/s^2."""
        x_raw = np.asarray(x_raw)
        if x_raw.ndim != 3:
            raise ValueError(f"x_raw must be (B, T, F), got {x_raw.shape}")
        b, k = len(x_raw), len(self.target_index)
        if self.name == "zero":
            return np.zeros((b, self.n_pred, k), np.float32)
        return self.held(x_raw).astype(np.float32)

    def held(self, x_raw):
        """Each target's last observed value held for the P frames: ``x_raw`` (B, T, F), a
        numpy array or a torch tensor (autograd follows) → (B, P, K) of the same kind and
        dtype (pure indexing, which both understand alike)."""
        return x_raw[:, [-1] * self.n_pred][..., self.target_index]

    @classmethod
    def from_arch(cls, arch: dict[str, Any]) -> TrivialBaseline:
        return cls(arch["name"], arch["n_pred"], arch["target_index"])


def persistence(feature_names: Sequence[str], target_names: Sequence[str], n_pred: int, x_raw):
    """``persist``'s prediction (B, P, K), m/s^2, of raw windows ``x_raw`` (B, T, F): what a
    residual model's output is added to (training/forms.py). A numpy array gives float32 (as
    ``persist`` predicts); a torch tensor gives a tensor of its dtype, differentiable."""
    base = TrivialBaseline.for_recipe("persist", feature_names, target_names, n_pred)
    if isinstance(x_raw, np.ndarray):
        return base.predict(x_raw)
    return base.held(x_raw)
