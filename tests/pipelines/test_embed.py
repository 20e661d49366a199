"""Tests of pipelines.embedding: decode, weights, model id, batched embedding (real resnet18)."""

from __future__ import annotations

import hashlib
import re
import urllib.error

import cv2
import numpy as np
import pytest
import torch
import torchvision

from pipelines.embedding import (
    Embedder,
    EmbeddingSpec,
    ImageDecodeError,
    WeightsUnavailable,
    image_sha256,
    model_id,
)
from pipelines.embedding.decode import (
    IMAGENET_MEAN_RGB,
    choose_reduction,
    decode_image,
    jpeg_size,
    preprocess_jpegs,
)
from pipelines.embedding.models import clear_model_cache, imagenet_cache_path

SMALL = 64  # input side for tests that do not depend on 224: 12x fewer FLOPs


@pytest.fixture(autouse=True)
def _one_thread():
    # The test machine's cores are shared; one intra-op thread also fixes the reduction order.
    torch.set_num_threads(1)


def scene_jpeg(width: int = 480, height: int = 320, k: int = 0, quality: int = 90) -> bytes:
    """A structured BGR scene (sky/road gradient, a 'car', a red 'light') as JPEG bytes."""
    img = np.zeros((height, width, 3), np.uint8)
    img[:, :, 0] = np.linspace(40, 220, height, dtype=np.uint8)[:, None]  # blue: sky to road
    img[:, :, 1] = np.linspace(0, 160, width, dtype=np.uint8)[None, :]
    s = width / 480
    x0 = int((120 + 20 * k) * s)
    cv2.rectangle(img, (x0, int(150 * s)), (x0 + int(140 * s), int(260 * s)), (30, 30, 30), -1)
    cv2.circle(img, (int(400 * s), int(40 * s)), int(15 * s), (0, 0, 255), -1)  # red in BGR
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def random_resnet18_state(seed: int) -> dict[str, torch.Tensor]:
    """A full torchvision resnet18 state dict (fc included, like the real weight files)."""
    torch.manual_seed(seed)
    return torchvision.models.resnet18(weights=None).state_dict()


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """An empty torch cache at tmp_path and a network that refuses every download."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))

    def refuse(url, *args, **kwargs):
        raise urllib.error.URLError("network unreachable (test)")

    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    clear_model_cache()
    yield tmp_path / "torch" / "hub"
    clear_model_cache()


def test_resnet18_vectors_shape_dtype_at_224():
    emb = Embedder(EmbeddingSpec("resnet18", "random", 0, 224), batch_size=2)
    v = emb.embed_jpegs([scene_jpeg(k=0), scene_jpeg(480, 221, k=1), scene_jpeg(k=2)])
    assert v.shape == (3, 512) and v.dtype == np.float32 and emb.dim == 512
    assert np.isfinite(v).all() and (v >= 0).all()  # pooled ReLU outputs
    assert emb.embed_jpegs([]).shape == (0, 512)


@pytest.mark.slow
def test_same_seed_same_vectors_across_fresh_models_other_seed_differs():
    jpegs = [scene_jpeg(k=k) for k in range(3)]
    clear_model_cache()
    a = Embedder(EmbeddingSpec("resnet18", "random", 0, SMALL))
    clear_model_cache()
    b = Embedder(EmbeddingSpec("resnet18", "random", 0, SMALL))
    assert a.model is not b.model  # really two loads, not the cached one
    np.testing.assert_array_equal(a.embed_jpegs(jpegs), b.embed_jpegs(jpegs))
    c = Embedder(EmbeddingSpec("resnet18", "random", 1, SMALL))
    assert np.abs(a.embed_jpegs(jpegs) - c.embed_jpegs(jpegs)).max() > 1e-3
    assert a.model_id != c.model_id


def test_model_loaded_once_per_process():
    a = Embedder(EmbeddingSpec("resnet18", "random", 0, SMALL))
    b = Embedder(EmbeddingSpec("resnet18", "random", 0, 224))
    assert a.model is b.model  # image size is preprocessing, not weights


@pytest.mark.slow
def test_model_id_tracks_everything_and_is_partition_safe(tmp_path):
    path = tmp_path / "w.pt"
    torch.save(random_resnet18_state(0), path)
    ids = {
        "random": model_id(EmbeddingSpec("resnet18", "random", 0)),
        "random1": model_id(EmbeddingSpec("resnet18", "random", 1)),
        "imagenet": model_id(EmbeddingSpec("resnet18", "imagenet")),
        "path": model_id(EmbeddingSpec("resnet18", str(path))),
        "size": model_id(EmbeddingSpec("resnet18", "random", 0, 160)),
        "arch": model_id(EmbeddingSpec("resnet50", "random", 0)),
        "r50in": model_id(EmbeddingSpec("resnet50", "imagenet")),
    }
    assert len(set(ids.values())) == len(ids)
    for mid in ids.values():
        assert re.fullmatch(r"[A-Za-z0-9._-]+", mid), mid
    assert "imagenet1k-v1" in ids["imagenet"] and "imagenet1k-v2" in ids["r50in"]
    assert "random-seed0" in ids["random"] and "imagenet" not in ids["random"]
    sha = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    assert sha in ids["path"]
    torch.save(random_resnet18_state(1), path)  # same path, new bytes -> new id
    assert model_id(EmbeddingSpec("resnet18", str(path))) != ids["path"]


def test_imagenet_offline_raises_naming_alternatives(offline):
    with pytest.raises(WeightsUnavailable) as info:
        Embedder(EmbeddingSpec("resnet18", "imagenet", image_size=SMALL))
    msg = str(info.value)
    assert "--weights random" in msg and "--weights PATH" in msg
    assert str(offline) in msg and "resnet18-f37072fd.pth" in msg
    assert isinstance(info.value.__cause__, urllib.error.URLError)


@pytest.mark.slow
def test_imagenet_loads_from_torch_cache_without_download(offline):
    # A user with the weights cached: the file torchvision expects, where it expects it.
    cached = imagenet_cache_path("resnet18")
    assert cached.parent == offline / "checkpoints"
    cached.parent.mkdir(parents=True)
    torch.save(random_resnet18_state(5), cached)
    jpegs = [scene_jpeg(k=k) for k in range(2)]
    pretrained = Embedder(EmbeddingSpec("resnet18", "imagenet", image_size=SMALL))
    same_tensors = Embedder(EmbeddingSpec("resnet18", "random", 5, SMALL))
    np.testing.assert_array_equal(pretrained.embed_jpegs(jpegs), same_tensors.embed_jpegs(jpegs))
    assert pretrained.model_id != same_tensors.model_id


@pytest.mark.slow
def test_path_weights_load_state_dict(tmp_path):
    path = tmp_path / "resnet18.pt"
    torch.save(random_resnet18_state(3), path)
    jpegs = [scene_jpeg(k=k) for k in range(2)]
    from_file = Embedder(EmbeddingSpec("resnet18", str(path), image_size=SMALL))
    seeded = Embedder(EmbeddingSpec("resnet18", "random", 3, SMALL))
    np.testing.assert_array_equal(from_file.embed_jpegs(jpegs), seeded.embed_jpegs(jpegs))


@pytest.mark.slow
def test_path_weights_errors(tmp_path):
    with pytest.raises(WeightsUnavailable, match="neither"):
        model_id(EmbeddingSpec("resnet18", str(tmp_path / "missing.pt")))
    path = tmp_path / "r18.pt"
    torch.save(random_resnet18_state(0), path)
    with pytest.raises(WeightsUnavailable, match="does not fit resnet50"):
        Embedder(EmbeddingSpec("resnet50", str(path), image_size=SMALL))
    with pytest.raises(ValueError, match="unknown embedding model"):
        EmbeddingSpec("vgg16", "random")


def test_reduction_choice_for_waymo_and_synthetic_sizes():
    assert choose_reduction(1920, 1280, 224) == 4  # 480x320
    assert choose_reduction(1920, 886, 224) == 2  # 1/4 would give 222 rows
    assert choose_reduction(480, 320, 224) == 1
    assert choose_reduction(480, 221, 224) == 1  # upscaled a little in y
    assert choose_reduction(1920, 1280, 112) == 8
    data = scene_jpeg(1920, 886)
    assert jpeg_size(data) == (1920, 886)
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_2).shape == (
        443,
        960,
        3,
    )
    assert jpeg_size(b"\x89PNG....") is None


@pytest.mark.parametrize("size", [(1920, 1280), (1920, 886), (480, 221)])
def test_reduced_decode_close_to_full_decode_and_resize(size):
    data = scene_jpeg(*size)
    fast = decode_image(data, 224)
    full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    ref = cv2.cvtColor(
        cv2.resize(full, (224, 224), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
    )
    assert fast.shape == (224, 224, 3) and fast.dtype == np.uint8
    assert np.abs(fast.astype(float) - ref).mean() < 2.0  # grey levels out of 255


def test_rgb_order_and_imagenet_normalisation():
    data = scene_jpeg(1920, 1280)
    rgb = decode_image(data, 224)
    y, x = int(40 * 224 / 1280 * 4), int(400 * 224 / 480)  # centre of the red light
    assert rgb[y, x, 0] > 200 and rgb[y, x, 2] < 60  # red first: BGR was swapped
    mean_colour = np.round(np.asarray(IMAGENET_MEAN_RGB) * 255).astype(np.uint8)[::-1]  # BGR
    flat = np.broadcast_to(mean_colour, (64, 64, 3)).copy()
    pixels = preprocess_jpegs([cv2.imencode(".png", flat)[1].tobytes()], 64)
    assert pixels.shape == (1, 3, 64, 64) and pixels.dtype == np.float32
    assert np.abs(pixels).max() < 0.01  # the ImageNet mean maps to ~0


@pytest.mark.slow
def test_batch_composition_does_not_change_vectors():
    jpegs = [scene_jpeg(k=k) for k in range(5)] + [scene_jpeg(480, 221, k=9)]
    spec = EmbeddingSpec("resnet18", "random", 0, SMALL)
    batched = Embedder(spec, batch_size=4).embed_jpegs(jpegs)  # batches of 4 and 2
    whole = Embedder(spec, batch_size=16).embed_jpegs(jpegs)
    single = np.concatenate([Embedder(spec, batch_size=1).embed_jpegs([j]) for j in jpegs])
    np.testing.assert_allclose(batched, single, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(whole, single, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(whole, Embedder(spec).embed_jpegs(jpegs))  # deterministic


def test_corrupt_jpeg_raises_naming_it_and_tolerant_mode_routes_it():
    good = [scene_jpeg(k=k) for k in range(3)]
    truncated = good[0][: len(good[0]) // 2]
    jpegs = [good[0], b"not a jpeg at all", good[1], truncated, good[2]]
    names = [f"seg/1000{i}/FRONT" for i in range(5)]
    emb = Embedder(EmbeddingSpec("resnet18", "random", 0, SMALL), batch_size=2)
    with pytest.raises(ImageDecodeError, match="seg/10001/FRONT"):
        emb.embed_jpegs(jpegs, names)
    with pytest.raises(ImageDecodeError, match="seg/10003/FRONT.*truncated"):
        emb.embed_jpegs([good[0], truncated], [names[0], names[3]])
    with pytest.raises(ImageDecodeError, match="empty"):
        decode_image(b"", 224, "x")
    result = emb.try_embed_jpegs(jpegs, names)
    assert result.indices == [0, 2, 4]
    assert [e.name for e in result.errors] == [names[1], names[3]]
    np.testing.assert_allclose(result.vectors, emb.embed_jpegs(good), rtol=1e-5, atol=1e-5)


def test_image_sha256_is_the_content_hash():
    data = scene_jpeg()
    assert image_sha256(data) == hashlib.sha256(data).hexdigest()
    assert image_sha256(data) != image_sha256(scene_jpeg(k=1))
