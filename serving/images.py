"""Camera JPEGs → the vectors a camera model was trained on, with the ETL's own embedding code.

A camera model names its embedding model id (``meta["embedding_model_id"]``). Three kinds of
id exist, and each is rebuilt from the id alone (plus the registry for the store-trained one):

- an ETL ResNet id (pipelines/embedding/ids.py, ``resnet18-avgpool_random-seed0-...``): the
  ETL's ``Embedder`` on the camera JPEG, exactly as ``drivecast etl`` embeds it;
- the same id with ``_src-preview`` (training/encoder.py): the trainer embedded the store's
  previews, so the JPEG is first made into the preview the ETL would store
  (``pipelines.previews.make_preview`` at the store's preview width), then embedded;
- ``storecnn-<hash>_...``: the store-trained ``CNNEncoder`` registered as ``cnn_encoder``,
  found in the registry by its id, on that preview too.

An id that cannot be rebuilt (weights from a file this server does not have) leaves the
model servable with embeddings only; ``ImagesUnavailable`` says why.

Before embedding, every JPEG's vector is looked up in the store's embedding cache by its
content (feature_store/embeddings.py: ``known_vectors`` by the JPEG's sha256 under the model
id): an image the ETL or the trainer embedded before gets exactly their vector, and only the
others are embedded. A request never writes into the store.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence

import numpy as np

from feature_store import embeddings
from training.encoder import PREVIEW_SUFFIX, STORE_CNN_PREFIX
from training.registry import Registry

CNN_ENCODER = "cnn_encoder"
_PP = re.compile(r"_pp\d+-(?P<size>\d+)x(?P=size)-[A-Za-z0-9-]+$")
_RANDOM = re.compile(r"^random-seed(?P<seed>\d+)-tv[0-9.]+$")
Encode = Callable[[Sequence[bytes], Sequence[str]], np.ndarray]  # N JPEGs, names -> (N, D)


class ImagesUnavailable(RuntimeError):
    """This server cannot embed JPEGs for the model id (the message says why)."""


def spec_from_model_id(model_id: str):
    """The ``EmbeddingSpec`` whose ``model_id`` is ``model_id``; ``ImagesUnavailable`` if none."""
    from pipelines.embedding.ids import FEATURE_DIMS, EmbeddingSpec, model_id_of

    for arch in FEATURE_DIMS:
        prefix = f"{arch}-avgpool_"
        if not model_id.startswith(prefix):
            continue
        pp = _PP.search(model_id)
        if pp is None:
            break
        weights_tag = model_id[len(prefix) : pp.start()]
        size = int(pp.group("size"))
        random = _RANDOM.match(weights_tag)
        if random:
            spec = EmbeddingSpec(arch, "random", int(random.group("seed")), size)
        elif weights_tag.startswith("imagenet"):
            spec = EmbeddingSpec(arch, "imagenet", 0, size)
        else:
            raise ImagesUnavailable(
                f"embedding model {model_id!r} has weights from a file this server does not "
                "have: send embeddings instead of images"
            )
        if model_id_of(spec.model, spec.weights, spec.seed, spec.image_size) != model_id:
            break  # e.g. another torchvision version's random weights
        return spec
    raise ImagesUnavailable(
        f"embedding model {model_id!r} cannot be rebuilt by this code: send embeddings"
    )


def _store_cnn(registry: Registry, model_id: str):
    from training.checkpoint import load_checkpoint
    from training.encoder import StoreCNN

    for entry in reversed(registry.versions(CNN_ENCODER)):
        meta = entry.meta()
        if meta.get("embedding_model_id") != model_id:
            continue
        encoder, _, _ = load_checkpoint(entry.checkpoint)
        store_cnn = StoreCNN(encoder, tuple(meta["image_hw"]))
        if store_cnn.model_id != model_id:
            raise ImagesUnavailable(f"{entry.path}: its weights no longer give id {model_id!r}")
        return store_cnn
    raise ImagesUnavailable(f"no {CNN_ENCODER} in {registry.root} has id {model_id!r}")


def previews(jpegs: Sequence[bytes], width: int, names: Sequence[str]) -> list[bytes]:
    """The previews the ETL stores for camera JPEGs (``make_preview`` at ``width`` px);
    ``ImageDecodeError`` carries the bad image's name."""
    from pipelines.previews import make_preview

    return [make_preview(j, width, n)[0] for j, n in zip(jpegs, names, strict=True)]


def cached(encode: Encode, store: str, model_id: str) -> Encode:
    """``encode`` behind the store's embedding cache: each JPEG's vector under ``model_id`` by
    its sha256 when the store has one, ``encode`` (one call) for the rest; reads only."""
    from pipelines.embedding.decode import image_sha256

    def run(jpegs: Sequence[bytes], names: Sequence[str]) -> np.ndarray:
        shas = [image_sha256(j) for j in jpegs]
        known = embeddings.known_vectors(store, model_id, set(shas))
        todo = [i for i, h in enumerate(shas) if h not in known]
        new = encode([jpegs[i] for i in todo], [names[i] for i in todo]) if todo else None
        dim = new.shape[1] if new is not None else len(next(iter(known.values())))
        out = np.empty((len(jpegs), dim), np.float32)  # (N, D)
        for i, h in enumerate(shas):
            if h in known:
                out[i] = known[h]
        if new is not None:
            out[todo] = new
        return out

    return run


def camera_encoder(
    model_id: str, registry: Registry, preview_width: int | None, store: str
) -> Encode:
    """``encode(jpegs, names)`` → (N, D) float32 under ``model_id``: the store's vector of a
    JPEG seen before, else the model run now (its weights loaded here); ``ImagesUnavailable``
    when this server cannot rebuild the model. ``encode`` raises ``ImageDecodeError`` with
    the bad image's name."""
    return cached(model_encoder(model_id, registry, preview_width), store, model_id)


def model_encoder(model_id: str, registry: Registry, preview_width: int | None) -> Encode:
    """The embedding model of ``model_id`` as ``encode(jpegs, names)`` (no cache): what the
    ETL, or the trainer on previews, runs for that id."""
    from pipelines.embedding import Embedder, WeightsUnavailable

    def on_previews(encode: Encode) -> Encode:
        if preview_width is None:
            raise ImagesUnavailable(
                f"{model_id!r} embeds the store's previews, and their width is unknown (no "
                "ETL ledger in the store): pass --preview-width"
            )
        return lambda jpegs, names: encode(previews(jpegs, preview_width, names), names)

    if model_id.startswith(STORE_CNN_PREFIX):
        store_cnn = _store_cnn(registry, model_id)
        return on_previews(lambda jpegs, _names: store_cnn.embed_jpegs(list(jpegs)))
    preview = model_id.endswith(PREVIEW_SUFFIX)
    spec = spec_from_model_id(model_id[: -len(PREVIEW_SUFFIX)] if preview else model_id)
    try:
        embedder = Embedder(spec, batch_size=32, device="cpu")
    except WeightsUnavailable as exc:
        raise ImagesUnavailable(str(exc)) from exc
    return on_previews(embedder.embed_jpegs) if preview else embedder.embed_jpegs
