"""Batched embedding of camera JPEGs: decode on a small thread pool while the model runs.

On a CPU the forward pass dominates (resnet50 at 224 px: ~60 ms per image on 2 cores), but a
serial loop would still leave the cores idle while a batch decodes. Decoding the next batches
in worker threads while the current one is in the model hides that: OpenCV decode/resize and
torch's kernels both release the GIL, and the reduced JPEG decode keeps the decode cheap.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torchvision
from torch import nn

from pipelines.embedding.decode import (
    ImageDecodeError,
    decode_image,
    decode_native,
    normalise_batch,
)
from pipelines.embedding.models import (
    EmbeddingSpec,
    cached_backbone,
    default_device,
    model_id,
    preprocess_tag,
)


@dataclass
class EmbedResult:
    """Outcome of ``Embedder.try_embed_jpegs``.

    ``vectors``: (M, D) float32, one row per image that decoded, in input order;
    ``indices``: the input positions of those M images; ``errors``: one per image that did not,
    in input order.
    """

    vectors: np.ndarray
    indices: list[int]
    errors: list[ImageDecodeError] = field(default_factory=list)


# (JPEG bytes, side in pixels, name) -> (side, side, 3) uint8 RGB, or ImageDecodeError.
Decode = Callable[[bytes, int, str], np.ndarray]


@dataclass
class _Decoded:
    indices: list[int]
    pixels: np.ndarray  # (b, 3, S, S) float32, normalised
    errors: list[ImageDecodeError]


class Embedder:
    """Embeds JPEG bytes with a frozen ResNet's pooled penultimate features.

    The model is loaded once per process (``cached_backbone``), so constructing an Embedder in
    every Beam ``DoFn.setup`` is cheap after the first. Vectors depend only on the image bytes
    and ``model_id`` (not on batch size or composition beyond ~1e-5 float noise). On a CUDA
    device it turns cuDNN's TF32 off for the process (full fp32, matching the CPU).

    ``batch_size``: images per forward pass. ``decode_workers``: decode threads (default 1 on
    the CPU, up to 8 on a GPU). ``prefetch_batches``: batches decoded ahead of the one in the
    model (default decode_workers + 1).
    """

    def __init__(
        self,
        spec: EmbeddingSpec,
        *,
        batch_size: int = 16,
        device: torch.device | str | None = None,
        decode_workers: int | None = None,
        prefetch_batches: int | None = None,
    ) -> None:
        self.device = torch.device(device) if device is not None else default_device()
        if decode_workers is None:
            # CPU: decoding is a few % of the forward's work, one thread stays ahead of it, and
            # every extra thread preempts torch's (a preempted OpenMP thread stalls the whole
            # parallel region). GPU: decoding is the bottleneck, so use the cores.
            decode_workers = 1 if self.device.type == "cpu" else min(8, os.cpu_count() or 1)
        prefetch_batches = prefetch_batches or decode_workers + 1
        if batch_size < 1 or decode_workers < 1 or prefetch_batches < 1:
            raise ValueError("batch_size, decode_workers and prefetch_batches must be >= 1")
        self.spec = spec
        self.batch_size = batch_size
        self.decode_workers = decode_workers
        self.prefetch_batches = prefetch_batches
        self.model_id = model_id(spec)
        self.dim = spec.dim
        self.model: nn.Module = cached_backbone(spec, self.device)
        if self.device.type == "cuda":
            # cuDNN convolutions default to TF32, ~1e-3 off the CPU's vectors under the same
            # model id. Process-wide, set once: a per-call set/restore would race between
            # the threads of a Beam worker.
            torch.backends.cudnn.allow_tf32 = False

    def describe(self) -> dict[str, object]:
        """Provenance for output metadata: id, spec, preprocessing and library versions."""
        return {
            "model_id": self.model_id,
            "model": self.spec.model,
            "weights": self.spec.weights,
            "seed": self.spec.seed if self.spec.weights_kind == "random" else None,
            "image_size": None if self.spec.native else self.spec.image_size,
            "dim": self.dim,
            "preprocessing": preprocess_tag(self.spec.image_size, self.spec.native),
            "device": str(self.device),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "opencv": cv2.__version__,
        }

    def forward(self, pixels: np.ndarray) -> np.ndarray:
        """(B, 3, S, S) float32 normalised pixels -> (B, D) float32 embeddings."""
        x = torch.from_numpy(pixels).to(self.device)
        with torch.inference_mode():
            y = self.model(x)  # (B, D)
        return y.float().cpu().numpy()

    def embed_jpegs(self, jpegs: Sequence[bytes], names: Sequence[str] | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of N JPEGs; raises ``ImageDecodeError`` on a bad one.

        ``names`` label the images in the error (e.g. "segment/timestamp/FRONT"); default "#i".
        """
        result = self._run(jpegs, names, strict=True)
        return result.vectors

    def try_embed_jpegs(
        self,
        jpegs: Sequence[bytes],
        names: Sequence[str] | None = None,
        decode: Decode | None = None,
    ) -> EmbedResult:
        """Embed what decodes and report the rest, so one bad image does not sink a batch.

        ``decode``: the per-image decoder (default ``decode_image``); one that returns the same
        pixels and does more with its decode (the ETL makes previews from it) runs on the
        decode threads too.
        """
        return self._run(jpegs, names, strict=False, decode=decode or self._default_decode)

    @property
    def _default_decode(self) -> Decode:
        return decode_native if self.spec.native else decode_image

    def _decode(
        self, jpegs: Sequence[bytes], names: Sequence[str], idx: range, decode: Decode
    ) -> _Decoded:
        ok: list[int] = []
        images: list[np.ndarray] = []
        errors: list[ImageDecodeError] = []
        size = self.spec.image_size
        for i in idx:
            try:
                images.append(decode(jpegs[i], size, names[i]))
                ok.append(i)
            except ImageDecodeError as exc:
                errors.append(exc)
        pixels = normalise_batch(np.stack(images)) if images else np.zeros((0, 3, size, size))
        return _Decoded(ok, pixels.astype(np.float32, copy=False), errors)

    def _run(
        self,
        jpegs: Sequence[bytes],
        names: Sequence[str] | None,
        strict: bool,
        decode: Decode | None = None,
    ) -> EmbedResult:
        decode = decode or self._default_decode
        n = len(jpegs)
        if names is None:
            names = [f"#{i}" for i in range(n)]
        if len(names) != n:
            raise ValueError(f"{len(names)} names for {n} images")
        chunks = iter(range(s, min(s + self.batch_size, n)) for s in range(0, n, self.batch_size))
        out = np.empty((n, self.dim), np.float32)
        indices: list[int] = []
        errors: list[ImageDecodeError] = []
        pool = ThreadPoolExecutor(self.decode_workers, thread_name_prefix="embed-decode")
        try:
            pending: deque[Future[_Decoded]] = deque()

            def submit_next() -> None:
                chunk = next(chunks, None)
                if chunk is not None:
                    pending.append(pool.submit(self._decode, jpegs, names, chunk, decode))

            for _ in range(self.prefetch_batches):
                submit_next()
            while pending:
                decoded = pending.popleft().result()
                if strict and decoded.errors:
                    raise decoded.errors[0]
                submit_next()  # the next batch decodes while this one is in the model
                errors.extend(decoded.errors)
                if decoded.indices:
                    rows = slice(len(indices), len(indices) + len(decoded.indices))
                    out[rows] = self.forward(decoded.pixels)
                    indices.extend(decoded.indices)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return EmbedResult(out[: len(indices)], indices, errors)
