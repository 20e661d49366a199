"""A registered model as a function of raw per-frame values: the recipe's smoothing, then
training's own ``Predictor`` (training/predictor.py), the code evaluation predicts with.

Values come in raw, as the store's ``frames`` table holds them. The server smooths each input
series with the recipe's own smoothing (feature_store.smoothing: the same numbers as the
dataset builder's SQL window averages, shrinking at a run's start included) and keeps the last
``past`` frames: a raw window exactly as the dataset builder makes it. From there training's
``Predictor.predict`` does the rest, as it does for an evaluation: the checkpoint's input
normaliser, the model (torch, trees, IDM or a trivial baseline), the target normaliser's
inverse. So a window served from the store's raw values gives the evaluation's prediction.

How much history an instance carries: ``history = past + smoothing.preceding`` frames (10 + 4
for the corrected recipe), oldest first. Fewer, down to ``past``, means the run started there
(a segment's first frames, or the first after a time break), which is what the builder does
at a run's start. The recipe is the checkpoint's own definition; one whose input smoothing
reads frames after the one predicted (the paper's centred average) cannot be served online:
``NotServable`` says so (training/servable.py: the rule ``models promote`` applies too).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from feature_store.recipes import Recipe
from feature_store.schema import FRAMES
from feature_store.smoothing import centred_moving_average, trailing_moving_average
from serving.images import Encode, ImagesUnavailable, camera_encoder
from training import predictor as trained
from training.registry import Entry, Registry
from training.servable import servable_recipe


@dataclass(frozen=True)
class Column:
    """A served input or output: a ``frames`` column with its unit, frame and meaning."""

    name: str
    unit: str
    frame: str
    description: str

    @classmethod
    def of(cls, name: str) -> Column:
        col = FRAMES.column(name)
        return cls(col.name, col.unit, col.frame, col.description)


def smooth(series: np.ndarray, recipe: Recipe) -> np.ndarray:
    """``series`` (N, L, F) raw → (N, past, F) float32: the recipe's input smoothing over the
    L frames (axis 1), then the last ``past`` frames."""
    return _smoothed(series, recipe).astype(np.float32)


def smoothing_weights(length: int, recipe: Recipe) -> np.ndarray:
    """``smooth`` of ``length`` frames as a matrix ``(past, length)`` float64: ``smooth(series)
    == weights @ series`` (to rounding) for any ``series`` (N, length, F), numpy or torch.
    A moving average is linear along time, so its weights are the smoothing of the identity:
    computed by ``smooth``'s own code, not a second copy of the rule (closed-loop fine-tuning
    smooths torch tensors with it, simulation/finetune.py)."""
    return _smoothed(np.eye(length)[None], recipe)[0]  # row p: the frames' weights in frame p


def _smoothed(series: np.ndarray, recipe: Recipe) -> np.ndarray:
    s = recipe.smoothing
    by_time = np.moveaxis(np.asarray(series, np.float64), 1, 0)  # (L, N, F)
    if s.kind == "trailing":
        out = trailing_moving_average(by_time, s.window)
    else:
        out = centred_moving_average(by_time, s.window)
    return np.moveaxis(out[-recipe.past :], 0, 1)  # (N, past, F) float64


@dataclass
class Predictor:
    """One loaded model version: training's ``Predictor`` (``trained``) with what serving adds
    (the recipe's smoothing, camera JPEG embedding, test metrics). Built by ``load_predictor``."""

    entry: Entry
    trained: trained.Predictor
    recipe: Recipe
    cameras: tuple[str, ...] = ()
    encode: Encode | None = None  # camera JPEGs -> raw vectors (None: embeddings only)
    images_unavailable: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def name(self) -> str:
        return self.entry.name

    @property
    def version(self) -> str:
        return self.entry.version

    @property
    def meta(self) -> dict[str, Any]:
        """The checkpoint's description of the model (training/checkpoint.py)."""
        return self.trained.meta

    @property
    def kind(self) -> str:
        """``torch`` | ``tree`` | ``idm`` | ``trivial``."""
        return self.trained.kind

    @cached_property
    def inputs(self) -> tuple[str, ...]:
        """The model's input columns, in order (features, then past targets)."""
        return tuple(self.trained.feature_names)

    @cached_property
    def input_set(self) -> frozenset[str]:
        return frozenset(self.inputs)

    @cached_property
    def targets(self) -> tuple[str, ...]:
        return tuple(self.trained.target_names)

    @property
    def past(self) -> int:
        return self.recipe.past

    @property
    def future(self) -> int:
        return self.recipe.future

    @property
    def history(self) -> int:
        """Frames an instance carries: the window plus what the smoothing reads before it."""
        return self.recipe.past + self.recipe.smoothing.preceding

    @property
    def model_inputs(self) -> tuple[str, ...]:
        """What the model reads: ``x``, and ``emb`` (camera vectors) or ``img`` (FRONT image)."""
        return self.trained.inputs

    @property
    def image_hw(self) -> tuple[int, int] | None:
        return self.trained.image_hw

    @property
    def emb_dim(self) -> int:
        """Width D of the raw vectors a camera model takes (before its own projection)."""
        prep = self.trained.emb_prep
        return len(prep.norm.mean) if prep is not None and "emb" in self.model_inputs else 0

    @property
    def embedding_model_id(self) -> str | None:
        return self.trained.embedding_model_id if self.cameras else None

    def forward(
        self,
        x_raw: np.ndarray,
        emb: np.ndarray | None = None,
        img: np.ndarray | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """One batched forward: ``x_raw`` (N, past, F) smoothed float32 inputs, ``emb`` (N,
        past, C, D) raw camera vectors, ``img`` (N, 3, H, W) uint8 → (N, future, K) float32
        in the targets' units (training's ``Predictor.predict``); ``steps``: only the first
        ``steps`` of the future (N, steps, K), the same values, computed alone where the model
        can (a simulation reads one)."""
        if self.kind == "torch":  # torch modules in eval mode take concurrent forwards
            return self.trained.predict(x_raw, emb, img, steps)
        with self._lock:  # one booster (or fitted estimator) per caller at a time
            return self.trained.predict(x_raw, emb, img, steps)

    def decode_front(
        self, jpegs: list[bytes], names: list[str], preview_width: int | None
    ) -> np.ndarray:
        """The image models' input from FRONT camera JPEGs: the ETL's preview, resized as the
        trainer does (training/data.py) → (N, 3, H, W) uint8."""
        from serving.images import previews
        from training.data import decode_previews

        if preview_width is None:
            raise ImagesUnavailable(
                "image models read the store's previews, whose width is unknown (no ETL "
                "ledger in the store): pass --preview-width"
            )
        return decode_previews(previews(jpegs, preview_width, names), self.image_hw)


def load_predictor(
    entry: Entry, store: str, registry: Registry, preview_width: int | None = None
) -> Predictor:
    """Load ``entry`` with training's loader (``training.predictor.load``) as a serving
    ``Predictor``; ``NotServable`` for a model that must not or cannot be served (a recipe
    that reads the future, inputs this server cannot give)."""
    core = trained.load(entry)
    label = entry.ref
    recipe = servable_recipe(core, label)  # the rule models promote applies too
    ins = core.inputs
    p = Predictor(entry, core, recipe)
    try:
        p.metrics = entry.metrics()
    except FileNotFoundError:
        p.metrics = {}
    if "emb" in ins:
        p.cameras = tuple(core.cameras)
        try:
            p.encode = camera_encoder(core.embedding_model_id, registry, preview_width, store)
        except ImagesUnavailable as exc:
            p.images_unavailable = str(exc)
    if "img" in ins:
        p.cameras = ("FRONT",)
        if preview_width is None:
            p.images_unavailable = "the store's preview width is unknown: pass --preview-width"
    return p
