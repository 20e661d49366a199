"""The store-trained encoder of the regions' crops, fitted from the acceleration signal alone.

``train_crop_encoder(t, store, quick)`` fits a ``RegionCNN`` (training/models.py): one small
``CNNEncoder`` shared by every region of ``ROI_REGIONS`` (the lead car's box, the band at the
horizon, the next lanes: feature_store/regions.py), fed each window's crops at its last
observed frame, at their own size, beside that frame's numeric features, to predict the
window's future accelerations. The training split fits it and the validation split stops it
(training/train.py's loop); the test split is never read, and neither are the synthetic
world's cue flags: real Waymo logs have none, so the encoder learns a cue only as far as the
acceleration shows it.

One encoder for all regions keeps the embedding cache's rule (a vector is a function of the
crop's bytes under a model id, feature_store/embeddings.py). The fitted encoder becomes an
embedding model (``CropCNN``, training/encoder.py) that the trainer runs into the cache once,
and the ``-roienc`` models read its vectors as ``-roi`` models read the ETL's ResNet ones.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

from feature_store.embeddings import region_camera
from training.data import Tensors, with_crops
from training.models import CNNEncoder, RegionCNN, build_model
from training.specs import ROI_REGIONS
from training.train import FitConfig, History, fit

# The encoder's size and its optimisation, set for cost and not tuned on validation: channels
# 8, 16, 32 train an epoch of the 108-segment camera world's 2,904 windows in 14 s on one
# thread, against 34 s for 16, 32, 64 (docs/EXPERIMENTS.md).
ARCH: dict[str, Any] = {"embed_dim": 32, "channels": [8, 16, 32], "pool": "avgmax"}
QUICK_ARCH: dict[str, Any] = {"embed_dim": 8, "channels": [8, 8, 8], "pool": "avgmax"}
FIT = FitConfig(epochs=25, batch_size=64, lr=1e-3, weight_decay=1e-4, patience=5)


def channels(camera: str = "FRONT") -> tuple[str, ...]:
    """The region channels the encoder reads, in the head's order."""
    return tuple(region_camera(camera, r) for r in ROI_REGIONS)


def train_crop_encoder(
    t: Tensors,
    store: str,
    quick: bool = False,
    seed: int = 0,
    on_epoch: Callable[[History], None] | None = None,
) -> tuple[CNNEncoder, History]:
    """Fit the crop encoder on ``t``'s training windows (numeric tensors of the dataset,
    ``store``'s crops), early-stopped on validation; returns the encoder alone (a
    ``build_model("cnn_encoder", ...)`` module) and the fit's history."""
    arch = QUICK_ARCH if quick else ARCH
    tc = with_crops(t, store, channels())
    model = RegionCNN(len(t.feature_names), len(t.target_names), len(ROI_REGIONS),
                      arch["embed_dim"], tuple(arch["channels"]), arch["pool"],
                      n_pred=t.splits["train"].y.shape[1])  # fmt: skip
    cfg = FitConfig.quick(seed=seed) if quick else replace(FIT, seed=seed)
    _, history = fit(model, tc, cfg, on_epoch)
    encoder = build_model("cnn_encoder", **arch)
    encoder.load_state_dict(model.encoder.state_dict())
    return encoder.eval(), history
