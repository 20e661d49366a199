"""The model names the trainer knows, and what each one reads: plain data, importable without torch.

A name fixes the kind of trainer (training/trainers.py), the inputs and, for the camera models,
where the embeddings come from:

- ``persist``, ``zero``: the trivial baselines (last observed acceleration held for the whole
  future; zero). Every table starts with them: a model that does not beat persistence has
  learned nothing a constant could not say.
- ``idm``: the Intelligent Driver Model fitted by least squares (a reference the paper lacks).
- ``nn``, ``cnn``, ``nn_cnn``: the paper's dense and image baselines (FRONT preview images).
- ``xgboost``, ``lightgbm``, ``stacked``: the paper's tree and linear baselines.
- ``lstm_12``: the encoder-decoder on the numeric features; ``lstm_front`` / ``lstm_all``: +
  FRONT / all five cameras' ResNet embeddings (the ETL's vectors, else the ETL's ResNet run on
  the previews); ``lstm_front-cnnenc`` / ``lstm_all-cnnenc``: the same with the embeddings of
  the store-trained encoder (``cnn``'s body, registered as ``cnn_encoder``);
  ``lstm_front-roi``: one channel per region of the FRONT image (``ROI_REGIONS``: the lead
  car's box, the lane at the horizon, the next lanes; feature_store/regions.py), the ETL's
  vectors of the crops (``drivecast etl --regions``). A frame without a region's crop (no front
  car in view) gives that channel zeros, as camera-channel dropout does. ``lstm_front-roienc``:
  the same with the vectors of the store-trained crop encoder (training/crop_encoder.py,
  registered as ``crop_encoder``, trained first when the dataset has none).
"""

from __future__ import annotations

from dataclasses import dataclass

from feature_store.embeddings import region_camera
from feature_store.regions import REGIONS
from feature_store.schema import CAMERAS

TRIVIAL, IDM, TREE, TORCH = "trivial", "idm", "tree", "torch"
CNN_ENCODER = "cnn_encoder"
CROP_ENCODER = "crop_encoder"
# The registry's embedding models: encoders, not predictors (no test evaluation, no report row).
ENCODERS = (CNN_ENCODER, CROP_ENCODER)
ROI, ROI_ENC = "roi", "roienc"  # the crops' vectors: the ETL's ResNet's, the crop encoder's
# The regions a ``-roi`` model reads, one channel each: every region feature_store/regions.py cuts.
ROI_REGIONS = tuple(REGIONS)


@dataclass(frozen=True)
class ModelSpec:
    """One trainable model name: its ``kind`` of trainer, the ``base`` model it builds (a name of
    ``training.models.MODELS``, ``training.baselines.NAMES`` or ``training.trivial.NAMES``), how
    many cameras' embeddings it reads, whether it reads the FRONT image, the embedding
    source (``resnet`` | ``cnnenc`` | ``roi`` | ``roienc``) for camera models and, for the
    region sources, the regions of those cameras it reads."""

    name: str
    kind: str
    base: str
    cameras: int = 0
    images: bool = False
    embedding: str = ""
    regions: tuple[str, ...] = ()

    @property
    def channels(self) -> tuple[str, ...]:
        """The ``embeddings`` camera partitions it reads, one input channel each, in order:
        the cameras (FRONT, or all five) or their regions' (``FRONT.lead``, ...)."""
        cams = CAMERAS[: self.cameras]
        if self.regions:
            return tuple(region_camera(c, r) for c in cams for r in self.regions)
        return cams


def _spec(name: str, kind: str, **kw) -> ModelSpec:
    base, _, emb = name.partition("-")
    cams = kw.pop("cameras", 0)
    if emb in (ROI, ROI_ENC):  # its own module: one channel per region
        base = f"{base}_{ROI}"
    return ModelSpec(name, kind, base, cams, embedding=(emb or "resnet") if cams else "", **kw)


# In the report's order: the trivial baselines first.
MODELS: dict[str, ModelSpec] = {
    s.name: s
    for s in (
        _spec("persist", TRIVIAL),
        _spec("zero", TRIVIAL),
        _spec("idm", IDM),
        _spec("nn", TORCH),
        _spec("xgboost", TREE),
        _spec("lightgbm", TREE),
        _spec("stacked", TREE),
        _spec("lstm_12", TORCH),
        _spec("cnn", TORCH, images=True),
        _spec("nn_cnn", TORCH, images=True),
        _spec("lstm_front", TORCH, cameras=1),
        _spec("lstm_all", TORCH, cameras=5),
        _spec("lstm_front-cnnenc", TORCH, cameras=1),
        _spec("lstm_all-cnnenc", TORCH, cameras=5),
        _spec("lstm_front-roi", TORCH, cameras=1, regions=ROI_REGIONS),
        _spec("lstm_front-roienc", TORCH, cameras=1, regions=ROI_REGIONS),
    )
}
MODEL_NAMES = tuple(MODELS)


def get_spec(name: str) -> ModelSpec:
    """The spec of model ``name``; ValueError lists the known names."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; one of all, {', '.join(MODELS)}") from None
