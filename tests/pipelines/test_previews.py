"""Previews: aspect kept, never upscaled, bad bytes named (same decoder as the embeddings)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipelines.embedding.decode import ImageDecodeError
from pipelines.previews import make_preview


def _jpeg(w: int, h: int) -> bytes:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    img[: h // 2] = (0, 0, 255)  # a red top half, to check the colours survive
    return cv2.imencode(".jpg", img)[1].tobytes()


def test_preview_keeps_aspect_and_content():
    data, pw, ph, w, h = make_preview(_jpeg(1920, 886), 224)
    assert (pw, ph, w, h) == (224, 103, 1920, 886)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (103, 224, 3)
    top = img[: ph // 2 - 5].reshape(-1, 3).mean(axis=0)
    assert top[2] > 200 and top[0] < 60  # BGR: red


def test_preview_is_never_upscaled():
    _, pw, ph, w, h = make_preview(_jpeg(160, 106), 224)
    assert (pw, ph) == (w, h) == (160, 106)


def test_bad_bytes_are_named():
    with pytest.raises(ImageDecodeError, match="FRONT #3.*not a JPEG"):
        make_preview(b"PNG....", 224, "FRONT #3")
    with pytest.raises(ImageDecodeError, match="seg #1.*truncated"):
        make_preview(_jpeg(640, 480)[:-200], 224, "seg #1")
