"""A served predictor as the API describes it (``ModelInfo``, ``ModelRef``) and its outputs."""

from __future__ import annotations

import numpy as np

from serving.loader import Slot
from serving.predictor import Column, Predictor
from serving.schemas import ColumnInfo, ModelInfo, ModelRef, Prediction


def _column(name: str) -> ColumnInfo:
    c = Column.of(name)
    return ColumnInfo(name=c.name, unit=c.unit, frame=c.frame, description=c.description)


def model_ref(slot: Slot, p: Predictor) -> ModelRef:
    return ModelRef(served_as=slot.served_as, name=p.name, version=p.version)


def model_info(slot: Slot, p: Predictor) -> ModelInfo:
    m = p.metrics
    mae = {axis: float(m[f"mae_{axis}"]) for axis in "xyz" if f"mae_{axis}" in m}
    needs_x = "x" in p.model_inputs
    return ModelInfo(
        served_as=slot.served_as,
        name=p.name,
        version=p.version,
        kind=p.kind,
        recipe=p.recipe.name,
        recipe_id=p.recipe.recipe_id,
        dataset_id=p.meta.get("dataset_id", ""),
        features=[_column(n) for n in p.inputs] if needs_x else [],
        history=p.history if needs_x else 1,
        min_history=p.past if needs_x else 1,
        past=p.past,
        future=p.future,
        targets=[_column(n) for n in p.targets],
        cameras=list(p.cameras),
        embedding_model_id=p.embedding_model_id,
        embedding_dim=p.emb_dim or None,
        images=bool(p.cameras) and not p.images_unavailable,
        images_unavailable=p.images_unavailable,
        test_mae={k: v for k, v in mae.items() if np.isfinite(v)},
        quick=bool(p.meta.get("options", {}).get("quick", False)),
    )


def predictions(p: Predictor, out: np.ndarray) -> list[Prediction]:
    """(N, future, K) → per instance ``{target: [future values]}``."""
    names = p.targets
    per_target = [out[:, :, k].tolist() for k in range(len(names))]  # K x (N, P)
    return [{t: per_target[k][i] for k, t in enumerate(names)} for i in range(len(out))]
