"""The embedding cache: computed once into the store, read (never recomputed) when training;
the no-cache mode embeds per batch and gives the same vectors."""

import numpy as np
import pytest
import torch

from training import encoder as enc
from training.data import build_tensors
from training.models import build_model
from training.session import TrainingSession
from training.train import FitConfig, fit

from .conftest import quick_options

pytestmark = pytest.mark.slow


class Counting(enc.StoreCNN):
    """A real store-trained encoder that counts the images it embeds."""

    calls = 0
    images = 0

    def embed_jpegs(self, jpegs):
        self.calls += 1
        self.images += len(jpegs)
        return super().embed_jpegs(jpegs)


def make_encoder(seed: int = 0) -> Counting:
    torch.manual_seed(seed)
    return Counting(build_model("cnn_encoder", embed_dim=8, channels=[4, 8, 8]))


def test_missing_embeddings_are_computed_once_and_cached(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    ds, cams = session.dataset, ("FRONT", "SIDE_LEFT")
    model = make_encoder(1)
    assert enc.coverage(tiny_store, ds, model.model_id, cams) == 0.0
    first = enc.ensure_embeddings(tiny_store, ds, model, ("FRONT",))
    n_front = first.computed
    assert n_front > 0 and first.cached == 0
    both = enc.ensure_embeddings(tiny_store, ds, model, cams)  # only SIDE_LEFT is missing
    assert both.cached == n_front and both.computed + both.copied == n_front
    again = enc.ensure_embeddings(tiny_store, ds, model, cams)
    assert (again.computed, again.copied, again.cached) == (0, 0, 2 * n_front)
    assert model.images == first.computed + both.computed
    assert enc.coverage(tiny_store, ds, model.model_id, cams) == 1.0
    assert model.model_id in enc.store_model_ids(tiny_store)


def test_training_reads_the_cache_and_never_runs_the_cnn(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    model = make_encoder(2)
    enc.ensure_embeddings(tiny_store, session.dataset, model, ("FRONT",))
    model.calls = 0
    t = build_tensors(session.dataset, tiny_store, model.model_id, cameras=("FRONT",))
    net = build_model("lstm_front", n_features=len(t.feature_names), n_targets=2, hidden=8,
                      emb_dim=t.emb_dim, cam_proj=4, cam_hidden=4)  # fmt: skip
    fit(net, t, FitConfig.quick())
    assert model.calls == 0


def test_no_cache_mode_embeds_per_batch_with_the_same_vectors(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path))
    model = make_encoder(3)
    enc.ensure_embeddings(tiny_store, session.dataset, model, ("FRONT",))
    cached = build_tensors(session.dataset, tiny_store, model.model_id, cameras=("FRONT",))
    naive = build_tensors(session.dataset, tiny_store, model.model_id, cameras=("FRONT",),
                          embed_fn=model.embed_jpegs, emb_prep=cached.emb_prep)  # fmt: skip
    model.calls, model.images = 0, 0
    idx = torch.arange(6)
    a = cached.batch("train", idx, ("x", "emb"))["emb"]  # (B, T, C, D)
    assert model.calls == 0
    b = naive.batch("train", idx, ("x", "emb"))["emb"]
    assert model.calls == 1 and model.images == 6 * a.shape[1]  # every image of every window
    np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-4)


def test_model_ids_change_with_the_weights():
    assert make_encoder(4).model_id != make_encoder(5).model_id
    assert make_encoder(4).model_id == make_encoder(4).model_id
