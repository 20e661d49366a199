"""A tiny store for the training tests, built once per session by the real ETL.

Two training and two validation segments of 40 frames, five 160-px cameras, previews in the
store; no embeddings of the images (the trainer's cache fills them): the ETL runs with
``cameras="none"``. It cuts the FRONT regions (``--regions``), whose crops are then embedded
as an ETL that embeds does (pipelines/region_embed.py, the seeded random ResNet18 on each crop at
its own size), for ``lstm_front-roi``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from feature_store.embeddings import missing_region_units
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.embedding.ids import region_spec
from pipelines.region_embed import embed_regions
from pipelines.synthetic.writer import write_world

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("train_store")
    write_world(root / "world", tars=1, segments_per_tar=2, frames=40, seed=3, image_width=160)
    tars = sorted(str(p) for p in Path(root / "world").glob("*.tar"))
    store = str(root / "store")
    regions = ["lead", "ahead", "next_left", "next_right"]
    etl.run(ETLConfig(input=tars, store=store, cameras="none", preview_width=160, regions=regions))
    embedder = Embedder(region_spec(EmbeddingSpec("resnet18", "random", 0)), batch_size=32)
    units = missing_region_units(store, embedder.model_id)
    embed_regions(store, embedder, [(segment, camera) for segment, camera, _ in units])
    return store


def quick_options(store: str, tmp_path: Path, **kw):
    from training.config import TrainingConfig

    # The store has no ETL vectors: camera models embed previews with a small random ResNet.
    kw = {"embedding_model": "resnet18", "weights": "random", "image_size": 32} | kw
    return TrainingConfig(store=store, models_dir=str(tmp_path / "models"), quick=True,
                          threads=1, **kw)  # fmt: skip


@pytest.fixture(scope="session")
def trained(tiny_store, tmp_path_factory):
    """Every model of the table trained once in quick mode: ``(session, {name: entry})``."""
    from training.session import TrainingSession
    from training.specs import MODELS

    session = TrainingSession(quick_options(tiny_store, tmp_path_factory.mktemp("trained")))
    return session, dict(zip(MODELS, session.train_all(tuple(MODELS)), strict=True))
