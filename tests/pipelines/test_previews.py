"""Previews: aspect kept, never upscaled, bad bytes named, and decoded once with the embedding's
input (same decoder, same reduction)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipelines.embed_stage import _Previews
from pipelines.embedding.decode import ImageDecodeError, decode_image, embedding_input
from pipelines.embedding.ids import EmbeddingSpec
from pipelines.previews import (
    DECODE_MIN_PX,
    decode_for_preview,
    make_preview,
    preview_from_pixels,
    shares_decode,
)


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


@pytest.mark.parametrize("w, h", [(1920, 1280), (1920, 886), (480, 320), (480, 221), (160, 106)])
def test_one_decode_gives_the_preview_and_the_embedding_input(w, h):
    jpeg = _jpeg(w, h)
    bgr, dims = decode_for_preview(jpeg, 224)
    assert dims == (w, h) and shares_decode(dims, 224, 224)
    assert preview_from_pixels(bgr, dims, 224) == make_preview(jpeg, 224)
    np.testing.assert_array_equal(embedding_input(bgr, 224), decode_image(jpeg, 224))


def test_a_preview_wider_than_the_input_needs_decodes_finer_and_the_input_stays_exact():
    jpeg = _jpeg(1920, 1280)
    dims = (1920, 1280)
    assert not shares_decode(dims, 500, 224)  # 1/2 for the preview, 1/4 for the input
    previews = _Previews(500, {"img": "sha"})
    np.testing.assert_array_equal(previews.decode(jpeg, 224, "img"), decode_image(jpeg, 224))
    assert previews.made["sha"] == make_preview(jpeg, 500)


def test_the_decode_rule_is_the_etls_embedding_input():
    assert EmbeddingSpec().image_size == DECODE_MIN_PX
