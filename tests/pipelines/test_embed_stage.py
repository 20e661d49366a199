"""embed_unit on its own (no Beam), with a real resnet18 at a small input size."""

from __future__ import annotations

import math
import os

import pytest
import torch

from drivecast.config import ETLConfig
from feature_store import schema
from feature_store import store as fs
from feature_store.catalog import connect
from feature_store.embeddings import vector_file
from pipelines import etl
from pipelines.embed_stage import embed_unit
from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.segment_stage import process_segment
from pipelines.units import EmbedUnit
from pipelines.waymo.sources import list_sources


@pytest.fixture(scope="module")
def embedder():
    torch.set_num_threads(1)
    return Embedder(EmbeddingSpec("resnet18", "random", 0, image_size=64), batch_size=6)


def _processed(source, store):
    cfg = ETLConfig(input=["x"], store=str(store), cameras="FRONT")
    return process_segment(source, etl.stage_config(cfg))


def test_embed_unit_writes_one_vector_per_image_then_serves_the_cache(
    tiny_world, tmp_path, embedder
):
    source = list_sources(str(tiny_world / "training_0000.tar"))[0]
    store = str(tmp_path / "store")
    segment = _processed(source, store).segment
    unit = EmbedUnit(source, segment, "FRONT")
    outcome, letters = embed_unit(unit, embedder, store)
    assert (outcome.n_images, outcome.n_embedded, outcome.n_cached) == (12, 12, 0)
    assert letters == []
    with connect(store) as con:
        joined = con.execute(
            "SELECT count(*), min(len(e.embedding)) FROM images i JOIN embeddings e "
            "USING (segment, timestamp_micros, camera, image_sha256)"
        ).fetchall()[0]
    assert joined == (12, 512)
    path = vector_file(store, embedder.model_id, unit.segment, unit.camera)
    mtime = os.stat(path).st_mtime_ns
    again, _ = embed_unit(unit, embedder, store)
    assert (again.n_embedded, again.n_cached) == (0, 12)
    assert os.stat(path).st_mtime_ns == mtime  # nothing new: the file is not rewritten


def test_images_of_rejected_frames_are_not_embedded(tiny_world, inputs, tmp_path, embedder):
    (_, data), _ = inputs.members(tiny_world / "training_0000.tar")
    frames = inputs.frames(data)
    frames[2].pose.transform[0] = math.nan  # this frame never enters the store
    (source,) = list_sources(str(inputs.segment_file(tmp_path / "in", "s", frames)))
    store = str(tmp_path / "store")
    outcome = _processed(source, store)
    assert outcome.n_frames == 11
    result, _ = embed_unit(EmbedUnit(source, outcome.segment, "FRONT"), embedder, store)
    assert result.n_images == 11 and result.n_embedded == 11
    with connect(store) as con:
        ts = {r[0] for r in con.execute("SELECT timestamp_micros FROM embeddings").fetchall()}
    assert frames[2].timestamp_micros not in ts and len(ts) == 11
    assert fs.segment_files(store, schema.EMBEDDINGS, outcome.segment)
