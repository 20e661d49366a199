"""``training.data.restrict_train``: the train split cut to some segments, the input normaliser
refitted on them, the other splits untouched (a learning curve's subsets)."""

import numpy as np
import pytest
import torch

from training.data import EmbeddingPrep, Split, Tensors, restrict_train
from training.models import Normalizer


def _split(segments: list[str], rng: np.random.Generator, shift: float = 0.0) -> Split:
    w = len(segments)
    x_raw = (rng.normal(size=(w, 4, 3)) + shift).astype(np.float32)  # (W, T, F)
    return Split(
        x=torch.empty(0),
        y=torch.from_numpy(rng.normal(size=(w, 2, 2)).astype(np.float32)),  # (W, P, K)
        obs=torch.arange(w * 4).reshape(w, 4),
        segment=np.array(segments, dtype=object),
        x_raw=x_raw,
    )


def _tensors() -> Tensors:
    rng = np.random.default_rng(0)
    # Segment "b" is shifted: a normaliser fitted with it differs from one fitted without it.
    train = _split(["a"] * 5 + ["b"] * 4 + ["c"] * 3, rng)
    train.x_raw[5:9] += 10.0
    splits = {"train": train, "val": _split(["v"] * 6, rng), "test": _split(["t"] * 2, rng)}
    x_norm = Normalizer().fit(train.x_raw)
    for s in splits.values():
        s.x = torch.from_numpy(x_norm.transform(s.x_raw))
    return Tensors(dataset=None, splits=splits, x_norm=x_norm)  # no dataset is read


def test_train_split_keeps_only_the_named_segments_in_order():
    t = _tensors()
    r = restrict_train(t, ["c", "a"])
    tr = r.splits["train"]
    assert tr.segment.tolist() == ["a"] * 5 + ["c"] * 3
    keep = np.r_[0:5, 9:12]
    np.testing.assert_array_equal(tr.y.numpy(), t.splits["train"].y.numpy()[keep])
    np.testing.assert_array_equal(tr.obs.numpy(), t.splits["train"].obs.numpy()[keep])
    np.testing.assert_array_equal(tr.x_raw, t.splits["train"].x_raw[keep])
    assert list(r.splits) == list(t.splits)
    for name in ("val", "test"):
        assert r.splits[name].y is t.splits[name].y
        assert r.splits[name].segment is t.splits[name].segment
    assert len(t.splits["train"]) == 12  # the input is not changed


def test_input_normaliser_is_refitted_on_the_subset_and_applied_to_every_split():
    t = _tensors()
    r = restrict_train(t, ["a", "c"])
    fresh = Normalizer().fit(t.splits["train"].x_raw[np.r_[0:5, 9:12]])
    np.testing.assert_allclose(r.x_norm.mean, fresh.mean)
    np.testing.assert_allclose(r.x_norm.std, fresh.std)
    assert not np.allclose(r.x_norm.mean, t.x_norm.mean)  # "b" (shifted) is left out
    for name, s in r.splits.items():
        np.testing.assert_allclose(s.x.numpy(), fresh.transform(s.x_raw), rtol=1e-6)
        assert s.x.shape == s.x_raw.shape, name
    # standardised on the subset: mean 0, std 1 per feature over the kept train windows
    x = r.splits["train"].x.numpy().reshape(-1, 3)
    np.testing.assert_allclose(x.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(x.std(0), 1.0, atol=1e-5)


def test_all_segments_give_the_same_normaliser():
    t = _tensors()
    r = restrict_train(t, ["a", "b", "c"])
    np.testing.assert_allclose(r.x_norm.mean, t.x_norm.mean)
    np.testing.assert_allclose(r.splits["val"].x.numpy(), t.splits["val"].x.numpy(), rtol=1e-6)


@pytest.mark.parametrize(
    ("segments", "message"),
    [([], "at least one"), (["a", "v"], "no train window of segment"), (["zz"], "zz")],
)
def test_bad_segments_are_refused(segments, message):
    with pytest.raises(ValueError, match=message):
        restrict_train(_tensors(), segments)


def test_camera_tensors_are_refused():
    t = _tensors()
    t.emb_prep = EmbeddingPrep(Normalizer().fit(np.ones((3, 2))))
    with pytest.raises(ValueError, match="embedding preparation"):
        restrict_train(t, ["a"])
