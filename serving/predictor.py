"""A registered model as a function of raw per-frame values: the recipe's smoothing, the
checkpoint's normalisation, one batched forward.

Values come in raw, as the store's ``frames`` table holds them. The predictor smooths each
input series with the recipe's own smoothing (feature_store.smoothing: the same numbers as the
dataset builder's SQL window averages, shrinking at a run's start included), keeps the last
``past`` frames, and then does exactly what evaluation does with a dataset window
(training/jobs.py): the checkpoint's input normaliser, the model, the target normaliser's
inverse. So a window served from the store's raw values gives the evaluation's prediction.

How much history an instance carries: ``history = past + smoothing.preceding`` frames (10 + 4
for the corrected recipe), oldest first. Fewer, down to ``past``, means the run started there
(a segment's first frames, or the first after a time break), which is what the builder does
at a run's start. A recipe whose input smoothing reads frames after the one predicted (the
paper's centred average) cannot be served online: ``NotServable`` says so.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from feature_store.datasets import MANIFEST, default_out_dir
from feature_store.registry import RECIPES, Recipe
from feature_store.schema import FRAMES
from feature_store.smoothing import centred_moving_average, trailing_moving_average
from serving.images import Encode, ImagesUnavailable, camera_encoder
from training.registry import Entry, Registry


class NotServable(ValueError):
    """A registered model this server refuses to serve; the message says why."""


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
    s = recipe.smoothing
    by_time = np.moveaxis(np.asarray(series, np.float64), 1, 0)  # (L, N, F)
    if s.kind == "trailing":
        out = trailing_moving_average(by_time, s.window)
    else:
        out = centred_moving_average(by_time, s.window)
    return np.moveaxis(out[-recipe.past :], 0, 1).astype(np.float32)  # (N, past, F)


def find_recipe(meta: dict[str, Any], store: str) -> Recipe:
    """The exact recipe a model was trained on: its dataset's manifest, else a shipped recipe
    with the model's recipe id. ``NotServable`` when neither is found."""
    did = meta.get("dataset_id", "")
    for folder in (meta.get("dataset_path"), os.path.join(default_out_dir(store), did)):
        if folder and os.path.isfile(os.path.join(folder, MANIFEST)):
            with open(os.path.join(folder, MANIFEST)) as f:
                recipe = Recipe.from_definition(json.load(f)["recipe"]["definition"])
            if recipe.recipe_id == meta.get("recipe_id"):
                return recipe
    for recipe in RECIPES.values():
        if recipe.recipe_id == meta.get("recipe_id"):
            return recipe
    raise NotServable(
        f"the recipe of this model ({meta.get('recipe')!r}, id {meta.get('recipe_id')!r}) is "
        f"neither in its dataset {did!r} nor a shipped recipe"
    )


@dataclass
class Predictor:
    """One loaded model version (see the module docstring). Built by ``load_predictor``."""

    entry: Entry
    meta: dict[str, Any]
    recipe: Recipe
    model: Any
    kind: str  # torch | tree | idm
    x_norm: Any
    y_norm: Any = None
    emb_prep: Any = None
    image_hw: tuple[int, int] | None = None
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

    @cached_property
    def inputs(self) -> tuple[str, ...]:
        """The model's input columns, in order (features, then past targets)."""
        return tuple(self.meta["feature_names"])

    @cached_property
    def targets(self) -> tuple[str, ...]:
        return tuple(self.meta["target_names"])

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

    @cached_property
    def model_inputs(self) -> tuple[str, ...]:
        """What the model reads: ``x``, and ``emb`` (camera vectors) or ``img`` (FRONT image)."""
        if self.kind == "torch":
            return tuple(self.model.inputs)
        return ("x",)

    @property
    def emb_dim(self) -> int:
        """Width D of the raw vectors a camera model takes (before its own projection)."""
        return len(self.emb_prep.norm.mean) if self.emb_prep is not None else 0

    @property
    def embedding_model_id(self) -> str | None:
        return self.meta.get("embedding_model_id") if self.cameras else None

    def forward(
        self, x_raw: np.ndarray, emb: np.ndarray | None = None, img: np.ndarray | None = None
    ) -> np.ndarray:
        """One batched forward: ``x_raw`` (N, past, F) smoothed float32 inputs, ``emb`` (N,
        past, C, D) raw camera vectors, ``img`` (N, 3, H, W) uint8 → (N, future, K) float32
        in the targets' units."""
        if self.kind == "idm":
            from training.jobs import idm_predict

            return idm_predict(self.model, _Names(list(self.inputs)), x_raw).astype(np.float32)
        x = self.x_norm.transform(x_raw)  # (N, past, F) float32
        if self.kind == "tree":
            with self._lock:  # one booster, one caller at a time
                return self.model.predict(x)
        import torch

        feed: dict[str, Any] = {"x": torch.from_numpy(x)}
        if "emb" in self.model_inputs:
            feed["emb"] = torch.from_numpy(self.emb_prep.transform(emb))  # (N, past, C, D')
        if "img" in self.model_inputs:
            feed["img"] = torch.from_numpy(img)
        with torch.no_grad():
            out = self.model(**{k: feed[k] for k in self.model_inputs})
            return self.y_norm.inverse_transform(out).numpy()  # (N, future, K)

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


@dataclass(frozen=True)
class _Names:
    """What ``training.jobs.idm_predict`` reads of its tensors: the input names."""

    feature_names: list[str]


def load_predictor(
    entry: Entry, store: str, registry: Registry, preview_width: int | None = None
) -> Predictor:
    """Load ``entry``'s checkpoint as a ``Predictor``; ``NotServable`` for a model that must
    not or cannot be served (a recipe that reads the future, an unknown kind)."""
    from training.baselines import TreeBaseline
    from training.checkpoint import load_checkpoint
    from training.data import EmbeddingPrep
    from training.idm import IDM

    model, norms, meta = load_checkpoint(entry.checkpoint)
    label = f"{entry.name}:{entry.version}"
    if "feature_names" not in meta:
        raise NotServable(f"{label} is not a prediction model (no input features)")
    recipe = find_recipe(meta, store)
    if not recipe.causal:
        s = recipe.smoothing
        raise NotServable(
            f"{label} cannot be served online: its recipe {recipe.name!r} smooths the inputs "
            f"with a {s.kind} {s.window}-point average, which reads {s.following} frames after "
            "the last observed one, frames the model must predict (future information leaks "
            "into its inputs). Serve a model of a causal recipe, e.g. 'corrected'."
        )
    norms = norms if isinstance(norms, dict) else {"x": norms}
    kind = "idm" if isinstance(model, IDM) else "tree" if isinstance(model, TreeBaseline) else ""
    kind = kind or "torch"
    p = Predictor(entry, meta, recipe, model, kind, norms.get("x"), norms.get("y"))
    try:
        p.metrics = entry.metrics()
    except FileNotFoundError:
        p.metrics = {}
    ins = p.model_inputs
    if "emb" in ins:
        p.cameras = tuple(meta["cameras"])
        p.emb_prep = EmbeddingPrep.from_state_dict(meta["emb_prep"])
        try:
            p.encode = camera_encoder(meta["embedding_model_id"], registry, preview_width)
        except ImagesUnavailable as exc:
            p.images_unavailable = str(exc)
    if "img" in ins:
        p.cameras = ("FRONT",)
        p.image_hw = tuple(meta["image_hw"])
        if preview_width is None:
            p.images_unavailable = "the store's preview width is unknown: pass --preview-width"
    unknown = sorted(set(ins) - {"x", "emb", "img"})
    if unknown or (kind == "torch" and "x" not in ins and "img" not in ins):
        raise NotServable(f"{label} reads inputs this server cannot give it: {list(ins)}")
    return p
