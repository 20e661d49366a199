"""Image encoders as embedding models, and the trainer's side of the embedding cache.

Two kinds of embedding model, each with a ``model_id`` that changes with anything that changes
its vectors, so a cached vector can never be served for another model:

- ``PreviewResNet``: a torchvision ResNet through the ETL's own ``Embedder`` (same decode,
  weights and batching), fed the store's preview JPEGs. Its id is the ETL's ``model_id(spec)``
  plus ``_src-preview``: the ETL embeds the full-size camera images from the tars, which the
  trainer never reads, and a preview gives slightly different vectors.
- ``StoreCNN``: a ``CNNEncoder`` trained on the store itself (the ``cnn`` baseline's body,
  trained on training segments only); id ``storecnn-<sha256 of its weights>_...``.
- ``CropCNN``: the crop encoder trained on the store's region crops (training/crop_encoder.py)
  fed each crop at its own size; id ``storecnn-<sha256 of its weights>_pp1-native-rgb``.

``ensure_embeddings`` fills the store's embedding cache (feature_store/embeddings.py, the one
home of its rules) for a dataset: it finds the images of the dataset's segments that lack their
vector under the model id, copies vectors already computed for the same image bytes elsewhere,
embeds only the rest (once), merges them into the ``embeddings`` table (one file per segment
and camera, as the ETL does) and says how many it computed. ``ensure_region_embeddings`` does
the same for the region crops, through the ETL's own code (pipelines/region_embed.py: one file
per segment and region, a dead letter for a crop that does not decode).
"""

from __future__ import annotations

import hashlib
import io
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from feature_store import embeddings as emb
from feature_store import store as fstore
from feature_store.datasets import BuiltDataset
from training.data import IMG_HW, decode_crops, decode_previews
from training.models import CNNEncoder

STORE_CNN_PREFIX = "storecnn-"
PREVIEW_SUFFIX = "_src-preview"


class PreviewResNet:
    """The ETL's ResNet ``Embedder`` on preview JPEGs (see the module docstring)."""

    def __init__(self, spec, batch_size: int = 32) -> None:
        from pipelines.embedding import Embedder

        self.embedder = Embedder(spec, batch_size=batch_size, device="cpu")
        self.model_id = self.embedder.model_id + PREVIEW_SUFFIX
        self.dim = self.embedder.dim

    def embed_jpegs(self, jpegs: list[bytes]) -> np.ndarray:
        """N JPEGs → (N, D) float32."""
        return self.embedder.embed_jpegs(jpegs)

    def describe(self) -> dict[str, object]:
        return self.embedder.describe() | {"model_id": self.model_id, "source": "preview_jpeg"}


class StoreCNN:
    """A trained ``CNNEncoder`` as an embedding model over previews resized to ``hw``."""

    def __init__(self, encoder: CNNEncoder, hw: tuple[int, int] = IMG_HW, batch: int = 256):
        self.encoder = encoder.eval()
        self.hw, self.batch, self.dim = hw, batch, encoder.embed_dim
        buf = io.BytesIO()
        torch.save(encoder.state_dict(), buf)
        digest = hashlib.sha256(buf.getvalue()).hexdigest()[:16]
        self.model_id = f"{STORE_CNN_PREFIX}{digest}_pp1-{hw[0]}x{hw[1]}-stretch-area-rgb"

    def embed_jpegs(self, jpegs: list[bytes]) -> np.ndarray:
        """N JPEGs → (N, D) float32."""
        out = [np.zeros((0, self.dim), np.float32)]
        for s in range(0, len(jpegs), self.batch):
            img = torch.from_numpy(decode_previews(jpegs[s : s + self.batch], self.hw))
            out.append(self.encoder.embed(img).numpy())  # (b, D)
        return np.concatenate(out)

    def describe(self) -> dict[str, object]:
        return {"model_id": self.model_id, "model": "cnn_encoder", "arch": self.encoder.arch,
                "image_hw": list(self.hw), "dim": self.dim, "source": "preview_jpeg"}  # fmt: skip


class CropCNN:
    """A trained crop ``CNNEncoder`` as an embedding model of region crops, each decoded as the
    ETL decodes them for the ResNet (``decode_native``: full size, RGB) and fed at its size;
    the ``try_embed_jpegs`` of the ETL's ``Embedder``, so pipelines/region_embed.py runs it."""

    def __init__(self, encoder: CNNEncoder, batch: int = 256) -> None:
        self.encoder, self.batch, self.dim = encoder.eval(), batch, encoder.embed_dim
        buf = io.BytesIO()
        torch.save(encoder.state_dict(), buf)
        digest = hashlib.sha256(buf.getvalue()).hexdigest()[:16]
        self.model_id = f"{STORE_CNN_PREFIX}{digest}_pp1-native-rgb"

    def try_embed_jpegs(self, jpegs: Sequence[bytes], names: Sequence[str]):
        """Embed the crops that decode (one region's: one size), report the rest."""
        from pipelines.embedding.batch import EmbedResult

        images, ok, errors = decode_crops(jpegs, names)
        out = [np.zeros((0, self.dim), np.float32)]
        for s in range(0, len(images), self.batch):
            batch = torch.from_numpy(np.stack(images[s : s + self.batch]))  # (b, 3, h, w)
            out.append(self.encoder.embed(batch).numpy())  # (b, D)
        return EmbedResult(np.concatenate(out), ok, errors)

    def describe(self) -> dict[str, object]:
        return {"model_id": self.model_id, "model": "cnn_encoder", "arch": self.encoder.arch,
                "dim": self.dim, "source": "region_crop", "trained_as": "crop encoder"}  # fmt: skip


@dataclass
class CacheReport:
    """What ``ensure_embeddings`` did: images computed (one per distinct image content), rows
    copied from the vector of identical image bytes (stored before, or computed in this call),
    rows already there, and the seconds it took."""

    model_id: str
    computed: int = 0
    copied: int = 0
    cached: int = 0
    seconds: float = 0.0

    def line(self) -> str:
        return (f"embeddings [{self.model_id}]: {self.computed} computed, {self.copied} copied "
                f"from identical images, {self.cached} cached ({self.seconds:.1f} s)")  # fmt: skip


def _segments(dataset: BuiltDataset) -> list[str]:
    return sorted(set(dataset.frame_keys().column("segment").to_pylist()))


def coverage(store: str, dataset: BuiltDataset, model_id: str, cameras: Sequence[str]) -> float:
    """Fraction of the dataset's images of ``cameras`` that have their vector under
    ``model_id`` (feature_store/embeddings.py says when an image has one)."""
    got, total = emb.counts(store, model_id, _segments(dataset), cameras)
    return got / total if total else 0.0


def ensure_embeddings(
    store: str, dataset: BuiltDataset, model, cameras: Sequence[str]
) -> CacheReport:
    """Give every image of ``dataset``'s segments and ``cameras`` a vector under
    ``model.model_id`` (``model.embed_jpegs``), computing only those whose bytes have no
    vector under the id anywhere in the store."""
    start = time.perf_counter()
    mid, segments = model.model_id, _segments(dataset)
    report = CacheReport(mid)
    missing = emb.missing_images(store, mid, segments, cameras, previews=True)
    report.cached = emb.counts(store, mid, segments, cameras)[0]
    if missing.num_rows == 0:
        report.seconds = time.perf_counter() - start
        return report
    shas = missing.column("image_sha256").to_pylist()
    vectors = emb.known_vectors(store, mid, set(shas))
    todo: dict[str, bytes] = {}
    for sha, jpeg in zip(shas, missing.column("preview_jpeg").to_pylist(), strict=True):
        if sha not in vectors:
            todo.setdefault(sha, jpeg)  # one embedding per content
    if todo:
        vecs = model.embed_jpegs(list(todo.values()))  # (n, D)
        vectors.update(zip(todo, vecs, strict=True))
    report.computed = len(todo)
    report.copied = missing.num_rows - len(todo)  # rows served by identical image bytes
    with fstore.store_lock(store):
        _write(store, model, missing, vectors)
    report.seconds = time.perf_counter() - start
    return report


def ensure_region_embeddings(store: str, dataset: BuiltDataset, model) -> CacheReport:
    """Give every region crop of ``dataset``'s segments a vector under ``model.model_id``,
    computing only the crops whose bytes have none under the id anywhere in the store."""
    from pipelines.region_embed import embed_regions

    start = time.perf_counter()
    segments = _segments(dataset)
    report = CacheReport(model.model_id)
    lacking = emb.missing_region_units(store, model.model_id, segments)
    total = emb.region_crops(store, model.model_id, segments).num_rows
    if lacking:
        with fstore.store_lock(store):
            done = embed_regions(store, model, [(s, c) for s, c, _ in lacking])
        report.computed = sum(o.n_embedded for o in done)
        failed = sum(o.n_failed for o in done)  # dead letters, written by embed_regions
        report.copied = sum(n for _, _, n in lacking) - report.computed - failed
    report.cached = total - sum(n for _, _, n in lacking)
    report.seconds = time.perf_counter() - start
    return report


def _write(store: str, model, missing: pa.Table, vectors: dict[str, np.ndarray]) -> None:
    """Merge the new rows into each (segment, camera) file of the model id."""
    seg = np.asarray(missing.column("segment").to_pylist(), dtype=object)
    cam = np.asarray(missing.column("camera").to_pylist(), dtype=object)
    for s, c in sorted(set(zip(seg, cam, strict=True))):
        part = missing.take(pa.array(np.flatnonzero((seg == s) & (cam == c))))
        shas = part.column("image_sha256").to_pylist()
        rows = {
            "timestamp_micros": part.column("timestamp_micros").to_numpy(),
            "image_sha256": shas,
            "embedding": [vectors[h] for h in shas],
        }
        emb.merge_vectors(store, model.model_id, s, c, rows, model.describe())


def store_model_ids(store: str) -> list[str]:
    """Every embedding model id in the store, sorted."""
    return emb.model_ids(store)


def region_coverage(store: str, dataset: BuiltDataset, model_id: str) -> float:
    """Fraction of the region crops of ``dataset``'s segments that have their vector under
    ``model_id`` (0.0 when the store holds no crop of them)."""
    t = emb.region_crops(store, model_id, _segments(dataset))
    return float(np.mean(t.column("embedded").to_numpy())) if t.num_rows else 0.0


def etl_model_ids(store: str) -> list[str]:
    """The ids of the ETL's own vectors in the store (not the trainer's preview or store-CNN
    ones), ``DEFAULT_EMBEDDING_MODEL``'s first."""
    from pipelines.embedding.ids import DEFAULT_EMBEDDING_MODEL

    ids = [m for m in store_model_ids(store)
           if not m.startswith(STORE_CNN_PREFIX) and PREVIEW_SUFFIX not in m]  # fmt: skip
    return sorted(ids, key=lambda m: (not m.startswith(f"{DEFAULT_EMBEDDING_MODEL}-"), m))
