"""One way to predict with a registered model: ``load(entry) -> Predictor``.

The evaluation, the report and the server all predict through a ``Predictor``, so a served
prediction cannot mean something else than an evaluated one. A Predictor is built from the
checkpoint alone (training/checkpoint.py), which describes itself: the recipe (its full
definition, so the server can apply the same smoothing), the input feature and target names in
order, the window lengths, the normalisation fitted on the training split, the embedding model
id and preparation of camera models, and the FRONT image size of image models.

``Predictor.predict(x_raw, emb=None, img=None)`` takes raw windows, exactly as the dataset
builder makes them from the store (smoothed as the recipe says, unnormalised):

- ``x_raw`` (B, T, F) float32, the ``feature_names`` columns of T = ``past`` frames, oldest first;
- ``emb`` (B, T, C, D) float32, the embedding model's raw vectors of the ``cameras`` (camera
  models only);
- ``img`` (B, 3, H, W) uint8 RGB, the last observed frame's FRONT preview resized to
  ``image_hw`` with ``training.data.decode_previews`` (image models only);

and returns (B, P, K) float32 accelerations in m/s^2 (``target_names``, P = ``future``). A
model whose checkpoint says ``target_form: residual`` (training/forms.py) predicts the change
over persistence; the Predictor adds persistence back, so every caller gets m/s^2.
``predict_split(tensors, split)`` is the same computation over a built dataset's split, and
``differentiable(x_raw)`` the same again on a torch tensor, with autograd (torch models that
read ``x`` only): what closed-loop fine-tuning backpropagates through (simulation/finetune.py).

``predict`` and ``differentiable`` take ``steps``: only the first ``steps`` predicted steps
(B, steps, K), the same values. A model whose forward takes ``steps`` (the LSTMs: a decoder
run forward in time) computes only those; any other computes all P and is cut. A closed-loop
simulation reads the first step alone (simulation/policy.py).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from training.checkpoint import load_checkpoint
from training.data import EmbeddingPrep, Tensors
from training.kinds import Kind, Model, kind_of
from training.models import Normalizer
from training.trivial import persistence

_BATCH = 512


@dataclass
class Predictor:
    """A fitted model with its normalisers and provenance (see the module docstring)."""

    model: Model
    meta: dict[str, Any]
    x_norm: Normalizer | None = None
    y_norm: Normalizer | None = None
    emb_prep: EmbeddingPrep | None = None
    name: str = ""
    version: str = ""
    _inputs: tuple[str, ...] = field(default=(), init=False)
    _kind: Kind = field(init=False, repr=False)
    _prefix: bool = field(default=False, init=False, repr=False)  # forward takes ``steps``

    def __post_init__(self) -> None:
        self._inputs = tuple(getattr(self.model, "inputs", ("x",)))
        self._kind = kind_of(self.model)
        forward = getattr(self.model, "forward", None)
        self._prefix = forward is not None and "steps" in inspect.signature(forward).parameters

    # ------------------------------------------------------------------------ description

    @property
    def kind(self) -> str:
        """``torch`` | ``tree`` | ``idm`` | ``trivial`` (training/kinds.py)."""
        return self._kind.name

    @property
    def feature_names(self) -> list[str]:
        return list(self.meta["feature_names"])

    @property
    def target_names(self) -> list[str]:
        return list(self.meta["target_names"])

    @property
    def recipe(self) -> str:
        return self.meta["recipe"]

    @property
    def past(self) -> int:
        return int(self.meta["past"])

    @property
    def future(self) -> int:
        return int(self.meta["future"])

    @property
    def cameras(self) -> list[str]:
        return list(self.meta.get("cameras") or [])

    @property
    def embedding_model_id(self) -> str | None:
        return self.meta.get("embedding_model_id")

    @property
    def image_hw(self) -> tuple[int, int] | None:
        hw = self.meta.get("image_hw")
        return tuple(hw) if hw else None

    @property
    def target_form(self) -> str:
        """``absolute`` (the model predicts the accelerations) | ``residual`` (their change over
        persistence); checkpoints older than the choice are absolute."""
        return self.meta.get("target_form", "absolute")

    @property
    def inputs(self) -> tuple[str, ...]:
        """What ``predict`` needs besides ``x_raw``: a subset of ``("x", "emb", "img")``."""
        return self._inputs

    def describe(self) -> dict[str, Any]:
        """What a client must send and gets back (JSON-able)."""
        return {
            "name": self.name,
            "version": self.version,
            "kind": self.kind,
            "recipe": self.recipe,
            "dataset_id": self.meta.get("dataset_id"),
            "feature_names": self.feature_names,
            "target_names": self.target_names,
            "past": self.past,
            "future": self.future,
            "inputs": list(self.inputs),
            "cameras": self.cameras,
            "embedding_model_id": self.embedding_model_id,
            "image_hw": list(self.image_hw) if self.image_hw else None,
            "target_form": self.target_form,
        }

    # ------------------------------------------------------------------------ predicting

    def predict(
        self,
        x_raw: np.ndarray,
        emb: np.ndarray | None = None,
        img: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """Raw windows → (B, P, K) float32 m/s^2 (shapes in the module docstring); ``steps``:
        the first ``steps`` of P only."""
        x_raw = np.asarray(x_raw, np.float32)
        if x_raw.ndim != 3 or x_raw.shape[1:] != (self.past, len(self.feature_names)):
            raise ValueError(
                f"x_raw must be (B, {self.past}, {len(self.feature_names)}), got {x_raw.shape}"
            )
        steps = self._steps(steps)
        if self._kind.predict is not None:
            out = self._kind.predict(self.model, x_raw, self.x_norm, self.meta)
            return self._add_base(out[:, :steps], x_raw)
        batch: dict[str, torch.Tensor] = {"x": torch.from_numpy(self.x_norm.transform(x_raw))}
        if "emb" in self.inputs:
            if emb is None:
                raise ValueError(f"{self.name} reads camera embeddings {self.cameras}: pass emb")
            batch["emb"] = torch.from_numpy(self.emb_prep.transform(np.asarray(emb, np.float32)))
        if "img" in self.inputs:
            if img is None:
                raise ValueError(f"{self.name} reads the FRONT image: pass img")
            batch["img"] = torch.as_tensor(np.asarray(img))
        return self._add_base(self._forward(batch, steps), x_raw)

    def predict_split(self, t: Tensors, split: str) -> np.ndarray:
        """Predictions over ``split`` of tensors built with this predictor's normalisers."""
        s = t.splits[split]
        if self._kind.predict is not None:
            out = self._kind.predict(self.model, s.x_raw, self.x_norm, self.meta)
            return self._add_base(out, s.x_raw)
        parts = [np.zeros((0, self.future, len(self.target_names)), np.float32)]
        for start in range(0, len(s), _BATCH):
            idx = torch.arange(start, min(start + _BATCH, len(s)))
            parts.append(self._forward(t.batch(split, idx, self.inputs)))
        return self._add_base(np.concatenate(parts), s.x_raw)

    def differentiable(self, x_raw: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """``predict`` on a torch tensor, with autograd: ``x_raw`` (B, T, F) float32 raw
        windows → (B, P, K) float32 m/s^2, the same normalisers, model and persistence as
        ``predict``. ValueError for a model that is not torch or reads more than ``x``."""
        if self.kind != "torch" or self.inputs != ("x",):
            raise ValueError(
                f"{self.name}:{self.version} is a {self.kind} model reading {list(self.inputs)}: "
                "only a torch model that reads x alone has a differentiable forward"
            )
        x = self.x_norm.transform(x_raw)
        return self._add_base(self._model_out({"x": x}, self._steps(steps)), x_raw)

    def _steps(self, steps: int | None) -> int:
        """``steps`` checked against ``future`` (None: all of them)."""
        if steps is None:
            return self.future
        if not 1 <= steps <= self.future:
            raise ValueError(f"steps must be in [1, {self.future}], got {steps}")
        return steps

    def _add_base(self, out, x_raw):
        """The model's output (B, P, K) in m/s^2: persistence added back to a residual (numpy
        arrays give float32; torch tensors stay tensors)."""
        if self.target_form == "absolute":
            return out
        if self.target_form != "residual":
            raise ValueError(f"{self.name}: unknown target_form {self.target_form!r}")
        steps = out.shape[1]  # persistence holds the last value: its first steps are its own
        total = out + persistence(self.feature_names, self.target_names, steps, x_raw)
        return total.astype(np.float32) if isinstance(total, np.ndarray) else total

    def _model_out(self, batch: dict[str, torch.Tensor], steps: int | None = None) -> torch.Tensor:
        """The torch model's output (B, P, K) in m/s^2 (its y normaliser inverted); ``steps``:
        its first ``steps`` (B, steps, K)."""
        args = {k: batch[k] for k in self.inputs}
        if steps is not None and self._prefix:
            out = self.model(**args, steps=steps)
        else:
            out = self.model(**args)[:, :steps]
        return self.y_norm.inverse_transform(out)

    def _forward(self, batch: dict[str, torch.Tensor], steps: int | None = None) -> np.ndarray:
        self.model.eval()
        with torch.no_grad():
            return self._model_out(batch, steps).numpy()


def load(entry) -> Predictor:
    """The Predictor of a registry Entry (or anything with ``checkpoint``, ``name``,
    ``version``), rebuilt from its checkpoint alone."""
    model, norms, meta = load_checkpoint(entry.checkpoint)
    norms = norms or {}
    prep = meta.get("emb_prep")
    return Predictor(
        model,
        meta,
        x_norm=norms.get("x"),
        y_norm=norms.get("y"),
        emb_prep=EmbeddingPrep.from_state_dict(prep) if prep else None,
        name=entry.name,
        version=entry.version,
    )
