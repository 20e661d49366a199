"""Downscaled JPEG previews of camera images, for the CNN baseline and videos (no tars needed)."""

from __future__ import annotations

from typing import NamedTuple

import cv2

from pipelines.embedding.decode import ImageDecodeError, decode_reduced, jpeg_size

PREVIEW_QUALITY = 90


class Preview(NamedTuple):
    """A downscaled JPEG and its size, with the original's (pixels); fields are named as the
    ``images`` table's columns (feature_store/schema.py)."""

    preview_jpeg: bytes
    preview_width: int
    preview_height: int
    width: int
    height: int


def make_preview(jpeg: bytes, width: int, name: str = "<bytes>") -> Preview:
    """The ``Preview`` of one camera JPEG.

    The preview keeps the aspect ratio at ``width`` pixels wide (never upscaled). The JPEG is
    decoded at the largest libjpeg reduction that keeps at least ``width`` pixels, which is far
    cheaper than a full decode of a 1920-px frame, with the embedding's decoder and checks.
    Raises ``ImageDecodeError`` naming ``name`` (also for a truncated JPEG).
    """
    dims = jpeg_size(jpeg) if jpeg else None
    if dims is None:
        raise ImageDecodeError(name, "not a JPEG (no readable frame header)")
    w0, h0 = dims
    bgr = decode_reduced(jpeg, width, 0, name)
    out_w = min(width, w0)
    out_h = max(1, round(h0 * out_w / w0))
    if bgr.shape[1] != out_w or bgr.shape[0] != out_h:
        bgr = cv2.resize(bgr, (out_w, out_h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, PREVIEW_QUALITY])
    if not ok:
        raise ImageDecodeError(name, "preview could not be encoded")
    return Preview(buf.tobytes(), out_w, out_h, w0, h0)
