"""Regions of interest cut from camera images at full resolution: fixed-size JPEG crops.

The geometry (which box of which frame) is feature_store/regions.py's; this module turns a
full-size decode of one image into its crops and, when the segment stage makes the image's
preview as well, that preview from the same pixels where the preview's decode is the full-size
one (pipelines/previews.py: the synthetic 480 px images). Real 1920 px images are previewed
from a 1/4 decode, so there a preview costs a second, reduced decode of its own.

A crop is resized with INTER_AREA where it shrinks by ``AREA_FROM_SHRINK`` or more (a real
image's ahead band, 4x: averaging keeps a far lamp's light, which skipping pixels would lose)
and with INTER_LINEAR otherwise (a far car's box grows to 64 px; the 480 px images' bands shrink
by 1-2x, where INTER_LINEAR still reads every pixel and costs a fifth of INTER_AREA's
non-integer path), and encoded as previews are (``PREVIEW_QUALITY``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import cv2
import numpy as np

from feature_store import schema
from feature_store.regions import REGIONS
from pipelines.embedding.decode import ImageDecodeError
from pipelines.previews import (
    PREVIEW_QUALITY,
    Preview,
    decode_full,
    make_preview,
    preview_from_pixels,
    previews_at_full_size,
)

AREA_FROM_SHRINK = 2.0


class Crop(NamedTuple):
    """One region of one image: its name, box ``x0, y0, x1, y1`` (full-image pixels) and
    JPEG, ``schema.REGIONS``' columns."""

    region: str
    box: tuple[int, int, int, int]
    jpeg: bytes


class Cut(NamedTuple):
    """What one decode of an image gave: its crops and, when asked for, its preview."""

    crops: list[Crop]
    preview: Preview | None


def crop_jpeg(bgr: np.ndarray, box: Sequence[int], size: tuple[int, int], name: str) -> bytes:
    """The JPEG of ``bgr[y0:y1, x0:x1]`` resized to ``size`` (width, height) pixels."""
    x0, y0, x1, y1 = box
    patch = bgr[y0:y1, x0:x1]
    if patch.size == 0:
        raise ImageDecodeError(name, f"crop box {tuple(box)} is outside the image")
    shrink = min(patch.shape[1] / size[0], patch.shape[0] / size[1])
    mode = cv2.INTER_AREA if shrink >= AREA_FROM_SHRINK else cv2.INTER_LINEAR
    patch = cv2.resize(patch, size, interpolation=mode)
    ok, buf = cv2.imencode(".jpg", patch, [cv2.IMWRITE_JPEG_QUALITY, PREVIEW_QUALITY])
    if not ok:
        raise ImageDecodeError(name, "crop could not be encoded")
    return buf.tobytes()


def cut_image(
    jpeg: bytes,
    boxes: Mapping[str, np.ndarray],
    preview_width: int | None,
    name: str = "<bytes>",
) -> Cut:
    """One full-size decode of ``jpeg``: a crop per region of ``boxes`` (region -> box ``(4,)``
    in full-image pixels; NaN: no crop) and, with ``preview_width``, its preview (the same
    bytes ``make_preview`` gives). Raises ``ImageDecodeError`` naming ``name``."""
    bgr, dims = decode_full(jpeg, name)
    crops = []
    for region, box in boxes.items():
        if np.isnan(box).any():
            continue
        r = REGIONS[region]
        ints = tuple(int(v) for v in box)
        crops.append(Crop(region, ints, crop_jpeg(bgr, ints, (r.width_px, r.height_px), name)))
    preview = None
    if preview_width is not None:
        preview = (
            preview_from_pixels(bgr, dims, preview_width, name)
            if previews_at_full_size(dims, preview_width)
            else make_preview(jpeg, preview_width, name)
        )
    return Cut(crops, preview)


def regions_columns(
    segment: str,
    frame_index: Sequence[int],
    timestamps: Sequence[int],
    shas: Sequence[str],
    crops: Sequence[Sequence[Crop]],
) -> dict:
    """The ``regions`` table's columns (split and camera excluded: its partitions) of one
    camera's images of a segment: a row per crop, in frame order, then region order."""
    rows = [
        (f, t, sha, c)
        for f, t, sha, cs in zip(frame_index, timestamps, shas, crops, strict=True)
        for c in cs
    ]
    cols: dict[str, object] = {
        schema.SEGMENT.name: [segment] * len(rows),
        schema.TIMESTAMP.name: np.array([r[1] for r in rows], dtype=np.int64),
        schema.FRAME_INDEX.name: np.array([r[0] for r in rows], dtype=np.int32),
        "region": [r[3].region for r in rows],
        schema.IMAGE_SHA256.name: [r[2] for r in rows],
    }
    for j, edge in enumerate(("x0", "y0", "x1", "y1")):
        cols[edge] = np.array([r[3].box[j] for r in rows], dtype=np.int32)
    cols["width"] = np.array([REGIONS[r[3].region].width_px for r in rows], dtype=np.int32)
    cols["height"] = np.array([REGIONS[r[3].region].height_px for r in rows], dtype=np.int32)
    cols["jpeg"] = [r[3].jpeg for r in rows]
    return cols
