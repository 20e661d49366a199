"""Downscaled JPEG previews of camera images, for the CNN baseline and videos (no tars needed)."""

from __future__ import annotations

import cv2

from pipelines.embedding.decode import ImageDecodeError, decode_reduced, jpeg_size

PREVIEW_QUALITY = 90


def make_preview(
    jpeg: bytes, width: int, name: str = "<bytes>"
) -> tuple[bytes, int, int, int, int]:
    """``(preview JPEG, preview width, preview height, original width, original height)``.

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
    return buf.tobytes(), out_w, out_h, w0, h0
