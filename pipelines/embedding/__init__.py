"""Image embeddings: camera JPEG bytes -> frozen ResNet penultimate features, batched.

``decode`` turns bytes into model-ready pixels, ``ids`` names a model (without torch),
``models`` builds the backbone, ``batch`` runs both with decode overlapped on the forward pass.
Names are imported lazily, so ``pipelines.embedding.decode`` or ``.ids`` never pull in torch.
"""

from importlib import import_module

_EXPORTS = {
    "Embedder": "batch",
    "EmbedResult": "batch",
    "ImageDecodeError": "decode",
    "decode_image": "decode",
    "image_sha256": "decode",
    "FEATURE_DIMS": "ids",
    "PREPROCESS_VERSION": "ids",
    "EmbeddingSpec": "ids",
    "WeightsUnavailable": "ids",
    "model_id": "ids",
    "DEFAULT_EMBEDDING_MODEL": "ids",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)
