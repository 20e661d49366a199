"""Downscaled JPEG previews of camera images, for the CNN baseline and videos (no tars needed).

One decode serves a preview and an embedding. A preview is decoded at the largest libjpeg
reduction that keeps at least ``width`` pixels across *and* ``DECODE_MIN_PX`` pixels each way,
the size the ETL's embedding input needs (pipelines/embedding/decode.py), then downscaled with
INTER_AREA. So the embedding stage, which makes the previews of the cameras it embeds, takes its
model input from the very pixels it made the preview of (``shares_decode``), and a preview is
the same bytes whoever makes it: the segment stage for a camera that is not embedded, the
embedding stage for one that is, and the server (serving/images.py) for a JPEG it is sent.
The price: a camera that is not embedded decodes at that finer reduction too (a 1920x1280 FRONT
frame at 1/4, 480x320, not 1/8; the synthetic 480x320 at full size, not 1/2).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

from feature_store import schema
from pipelines.embedding.decode import (
    ImageDecodeError,
    choose_reduction,
    decode_reduced,
    jpeg_size,
)

PREVIEW_QUALITY = 90
# The ETL's embedding input side (EmbeddingSpec's default image_size, pixels).
DECODE_MIN_PX = 224


class Preview(NamedTuple):
    """A downscaled JPEG and its size, with the original's (pixels); fields are named as the
    ``images`` table's columns (feature_store/schema.py)."""

    preview_jpeg: bytes
    preview_width: int
    preview_height: int
    width: int
    height: int


def decode_for_preview(jpeg: bytes, width: int, name: str = "<bytes>"):
    """``(bgr, (width, height))``: ``jpeg`` decoded as a preview ``width`` px wide is (see the
    module docstring), and the original's size in pixels. Raises ``ImageDecodeError`` naming
    ``name`` (also for a truncated JPEG)."""
    dims = jpeg_size(jpeg) if jpeg else None
    if dims is None:
        raise ImageDecodeError(name, "not a JPEG (no readable frame header)")
    return decode_reduced(jpeg, max(width, DECODE_MIN_PX), DECODE_MIN_PX, name), dims


def decode_full(jpeg: bytes, name: str = "<bytes>"):
    """``(bgr, (width, height))``: ``jpeg`` decoded at its full size (no reduction), for the
    regions cut from it (pipelines/crops.py). Raises ``ImageDecodeError`` naming ``name``."""
    dims = jpeg_size(jpeg) if jpeg else None
    if dims is None:
        raise ImageDecodeError(name, "not a JPEG (no readable frame header)")
    return decode_reduced(jpeg, dims[0], dims[1], name), dims


def previews_at_full_size(dims: tuple[int, int], width: int) -> bool:
    """Whether a preview ``width`` px wide of an image of ``dims`` is decoded at full size (the
    module docstring's rule), so that ``decode_full``'s pixels give the very same preview: the
    synthetic 480 px images, not the real 1920 px ones (those decode at 1/4)."""
    return choose_reduction(*dims, max(width, DECODE_MIN_PX), DECODE_MIN_PX) == 1


def shares_decode(dims: tuple[int, int], width: int, size: int) -> bool:
    """Whether the decode of a preview ``width`` px wide of an image of ``dims`` is the one
    ``decode_image(jpeg, size)`` makes (the same reduction), so that its pixels are the
    embedding's input too: always for ``width <= DECODE_MIN_PX == size``."""
    return choose_reduction(*dims, max(width, DECODE_MIN_PX), DECODE_MIN_PX) == choose_reduction(
        *dims, size, size
    )


def preview_from_pixels(
    bgr: np.ndarray, dims: tuple[int, int], width: int, name: str = "<bytes>"
) -> Preview:
    """The ``Preview`` of pixels from ``decode_for_preview`` (``dims``: the original's size):
    ``width`` px wide (never upscaled), aspect ratio kept."""
    w0, h0 = dims
    out_w = min(width, w0)
    out_h = max(1, round(h0 * out_w / w0))
    if bgr.shape[1] != out_w or bgr.shape[0] != out_h:
        bgr = cv2.resize(bgr, (out_w, out_h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, PREVIEW_QUALITY])
    if not ok:
        raise ImageDecodeError(name, "preview could not be encoded")
    return Preview(buf.tobytes(), out_w, out_h, w0, h0)


def make_preview(jpeg: bytes, width: int, name: str = "<bytes>") -> Preview:
    """The ``Preview`` of one camera JPEG: ``width`` px wide (never upscaled), aspect ratio
    kept, decoded by the embeddings' decoder with its checks at the reduction of the module
    docstring. Raises ``ImageDecodeError`` naming ``name`` (also for a truncated JPEG)."""
    bgr, dims = decode_for_preview(jpeg, width, name)
    return preview_from_pixels(bgr, dims, width, name)


def images_columns(
    segment: str,
    frame_index: Sequence[int],
    timestamps: Sequence[int],
    shas: Sequence[str],
    previews: Sequence[Preview],
) -> dict:
    """The ``images`` table's columns (split and camera excluded: they are its partitions) of
    one camera's images of a segment, one per frame given."""
    cols = {
        schema.SEGMENT.name: [segment] * len(shas),
        schema.TIMESTAMP.name: np.asarray(timestamps, dtype=np.int64),
        schema.FRAME_INDEX.name: np.asarray(frame_index, dtype=np.int32),
        schema.IMAGE_SHA256.name: list(shas),
    }
    for name in Preview._fields:
        cols[name] = [getattr(p, name) for p in previews]
    return cols
