"""Camera JPEG bytes -> model-ready pixels: reduced decode, resize, RGB, ImageNet normalisation.

Geometry (part of the model id, see ``models.preprocess_tag``): the whole frame is resized to
``size x size`` (default 224x224) without cropping. Waymo frames are wide (FRONT 3:2, SIDE about
2.2:1); a centre crop would cut the traffic lights at the top, brake lights of cars beside the
lane and most of a side camera's view, and those are what the car-following model needs. The
price is an anisotropic squash (480x320 -> 224x224 shrinks x by 2.14 and y by 1.43), which the
frozen ImageNet backbone tolerates; it is the same for every image, so features stay comparable.

Decode: libjpeg can decode at 1/2, 1/4 or 1/8 scale by skipping DCT work
(``cv2.IMREAD_REDUCED_COLOR_*``), far cheaper than a full decode followed by a resize. We pick
the largest reduction whose output (``ceil(side / r)``) is still at least ``size`` in both
dimensions, then resize with ``cv2.INTER_AREA`` to exactly ``size x size``. For the real
1920x1280 FRONT frames that is 1/4 (480x320); for 1920x886 SIDE frames 1/2 (960x443, since
1/4 gives 222 rows < 224); the synthetic 480x320 / 480x221 renders decode at full size.
EXIF orientation is ignored (camera logs carry none, and the header size we pick the
reduction from is the stored, unrotated one).
"""

from __future__ import annotations

import hashlib
import math

import cv2
import numpy as np

# ImageNet statistics, RGB order, of pixels scaled to [0, 1] (torchvision's Normalize values).
IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)

REDUCTIONS = (8, 4, 2, 1)  # largest first: the first that keeps the target size wins
_DECODE_FLAGS = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
# Start-of-frame markers carry the image size: SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM, RST0..RST7 (SOI is consumed before the loop).
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})

# uint8 -> normalised float32 per RGB channel, (v / 255 - mean) / std, as a lookup table
# (1, 256, 3): cv2.LUT applies it in one pass, ~4x faster than float arithmetic in numpy.
_LEVELS = np.arange(256, dtype=np.float64)[:, None] / 255.0
_NORM_LUT = ((_LEVELS - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB).astype(np.float32)[None]


class ImageDecodeError(ValueError):
    """An image's bytes could not be decoded; ``name`` says which image, ``reason`` why.

    Callers route the image to a dead-letter output with ``str(error)`` as the reason.
    """

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"cannot decode image {name}: {reason}")
        self.name = name
        self.reason = reason


def image_sha256(jpeg_bytes: bytes) -> str:
    """Hex SHA-256 of an image's encoded bytes: the content key of the embedding cache."""
    return hashlib.sha256(jpeg_bytes).hexdigest()


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in pixels from a JPEG's start-of-frame header, without decoding.

    Returns None where ``data`` is not a JPEG or its header cannot be read (the caller then
    decodes at full size and lets the decoder judge the bytes).
    """
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in _STANDALONE_MARKERS:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            # height 0 means "defined later by a DNL marker": too rare to parse, decode fully
            return (width, height) if width and height else None
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def choose_reduction(width: int, height: int, size: int, min_height: int | None = None) -> int:
    """Largest JPEG decode reduction r in {8, 4, 2, 1} keeping ceil(width / r) >= ``size`` and
    ceil(height / r) >= ``min_height`` (default ``size``).

    libjpeg's scaled decode yields ``ceil(width / r) x ceil(height / r)`` pixels.
    """
    min_h = size if min_height is None else min_height
    for r in REDUCTIONS:
        if math.ceil(width / r) >= size and math.ceil(height / r) >= min_h:
            return r
    return 1


def decode_reduced(
    data: bytes, min_width: int, min_height: int, name: str = "<bytes>"
) -> np.ndarray:
    """A camera JPEG decoded to BGR at the largest reduction keeping ``min_width`` x
    ``min_height`` pixels (the full size when its header cannot be read).

    ``name`` identifies the image in the ``ImageDecodeError`` raised for bytes that are empty,
    not an image, or truncated (libjpeg would otherwise return a silently grey-filled frame).
    """
    if not data:
        raise ImageDecodeError(name, "empty bytes")
    dims = jpeg_size(data)
    if dims is not None and b"\xff\xd9" not in data[-64:]:
        raise ImageDecodeError(name, "truncated JPEG (no end-of-image marker)")
    reduction = choose_reduction(*dims, min_width, min_height) if dims is not None else 1
    flags = _DECODE_FLAGS[reduction] | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        raise ImageDecodeError(name, f"OpenCV error: {exc}") from exc
    if bgr is None:
        raise ImageDecodeError(name, f"not a decodable image ({len(data)} bytes)")
    return bgr


def decode_image(data: bytes, size: int, name: str = "<bytes>") -> np.ndarray:
    """Decode a camera JPEG to ``(size, size, 3)`` uint8 RGB: reduced decode, then INTER_AREA.

    ``name`` identifies the image in the ``ImageDecodeError`` raised for bytes that are empty,
    not an image, or truncated (libjpeg would otherwise return a silently grey-filled frame).
    """
    return embedding_input(decode_reduced(data, size, size, name), size)


def decode_native(data: bytes, size: int = 0, name: str = "<bytes>") -> np.ndarray:
    """Decode a JPEG to ``(H, W, 3)`` uint8 RGB at its own size (full decode, no resize):
    the input of a ``native`` spec (the regions' crops, already cut to their fixed size).
    ``size`` is unused, for the signature ``decode_image`` has; errors as there."""
    full = 1 << 30  # no reduction keeps that many pixels: the full decode
    return cv2.cvtColor(decode_reduced(data, full, full, name), cv2.COLOR_BGR2RGB)


def embedding_input(bgr: np.ndarray, size: int) -> np.ndarray:
    """``decode_image``'s last step: BGR pixels decoded by ``decode_reduced(data, size, size)``
    → ``(size, size, 3)`` uint8 RGB (INTER_AREA resize). Callers that decode once for more than
    the embedding (pipelines/previews.py) pass those pixels here, so the input is identical."""
    if bgr.shape[:2] != (size, size):
        bgr = cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def normalise_batch(images: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32 with ImageNet mean/std normalisation."""
    b, h, w, _ = images.shape
    out = np.empty((b, 3, h, w), np.float32)
    for i in range(b):
        out[i] = cv2.LUT(images[i], _NORM_LUT).transpose(2, 0, 1)  # (H, W, 3) -> (3, H, W)
    return out


def preprocess_jpegs(jpegs: list[bytes], size: int, names: list[str] | None = None) -> np.ndarray:
    """Decode and normalise JPEGs into one model-ready batch (B, 3, size, size) float32."""
    names = names or [f"#{i}" for i in range(len(jpegs))]
    if not jpegs:
        return np.zeros((0, 3, size, size), np.float32)
    return normalise_batch(
        np.stack([decode_image(b, size, n) for b, n in zip(jpegs, names, strict=True)])
    )
