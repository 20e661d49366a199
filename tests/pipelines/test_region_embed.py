"""The regions' embeddings (``--regions`` with an embedding model): every crop gets the run's
vector under the run's model id, in the camera partition ``FRONT.<region>``, keyed by the
crop's bytes; a rerun embeds nothing, a lost unit alone is embedded again."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from feature_store import embeddings as emb
from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.dead_letters import embed_letters_name, read_letters
from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.embedding.decode import image_sha256
from pipelines.plan import model_id_of, region_model_id_of
from pipelines.region_embed import embed_regions
from pipelines.synthetic.writer import write_world
from tests.pipelines.conftest import store_files

# Seed 3's first training tar: a segment without a lead and a stop_and_go one with it (as in
# test_regions_etl.py), cut short: the model runs on every image (224 px) and crop (its size).
WORLD = dict(tars=1, segments_per_tar=2, frames=12, seed=3, image_width=480, cameras="FRONT")
REGIONS = ["lead", "ahead"]


def config(world: Path, store: Path, **kw) -> ETLConfig:
    base = dict(cameras="FRONT", embedding_model="resnet18", weights="random", regions=REGIONS)
    return ETLConfig(input=[str(world / "*.tar")], store=str(store), **(base | kw))


def rows(store: Path, sql: str, params=()) -> list[tuple]:
    with connect(str(store)) as con:
        return con.execute(sql, list(params)).fetchall()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("region_world")
    write_world(out, splits=("training",), **WORLD)
    return out


@pytest.fixture(scope="module")
def store(world, tmp_path_factory):
    torch.set_num_threads(1)
    store = tmp_path_factory.mktemp("region_store") / "store"
    summary = etl.run(config(world, store))
    assert summary.complete and not summary.regions_missing
    return store, summary


CROPS = """SELECT r.segment, r.timestamp_micros, r.camera || '.' || r.region, r.jpeg
           FROM regions r ORDER BY 1, 3, 2"""
VECTORS = """SELECT segment, timestamp_micros, camera, image_sha256, embedding FROM embeddings
             WHERE model_id = ? AND camera LIKE 'FRONT.%' ORDER BY 1, 3, 2"""


@pytest.mark.slow
def test_every_region_row_has_the_vector_of_its_crops_bytes(store):
    store, summary = store
    crops = rows(store, CROPS)
    assert {c[2] for c in crops} == {"FRONT.lead", "FRONT.ahead"}
    vectors = rows(store, VECTORS, [summary.plan.region_model_id])
    assert [v[:3] for v in vectors] == [c[:3] for c in crops]
    assert [v[3] for v in vectors] == [image_sha256(c[3]) for c in crops]
    assert summary.regions_embedded == len({image_sha256(c[3]) for c in crops})
    # The whole images keep their own partition: one vector each, none of them a crop's.
    front = rows(store, "SELECT count(*) FROM embeddings WHERE camera = 'FRONT'")[0][0]
    assert front == rows(store, "SELECT count(*) FROM images WHERE camera = 'FRONT'")[0][0]


@pytest.mark.slow
def test_a_crops_vector_is_the_model_applied_to_that_crop(store):
    store, summary = store
    crops = rows(store, CROPS)
    vectors = rows(store, VECTORS, [summary.plan.region_model_id])
    embedder = Embedder(EmbeddingSpec("resnet18", "random", 0, native=True), batch_size=8)
    want = np.concatenate([embedder.embed_jpegs([c[3]]) for c in crops])  # (N, 512)
    got = np.asarray([v[4] for v in vectors], np.float32)
    assert got.shape == want.shape == (len(crops), 512)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.abs(got[0] - got[-1]).max() > 1e-3, "a lead's and an ahead's crop differ"
    # At its own size: the 256 x 64 band is not the band stretched to the 224 px square.
    square = Embedder(EmbeddingSpec("resnet18", "random", 0), batch_size=8)
    ahead = next(i for i, c in enumerate(crops) if c[2] == "FRONT.ahead")
    assert np.abs(square.embed_jpegs([crops[ahead][3]])[0] - got[ahead]).max() > 1e-2


@pytest.mark.slow
def test_region_vectors_are_under_the_runs_model_at_the_crops_size_only(store, world):
    store, summary = store
    cfg = config(world, store)
    mid, region_mid = summary.plan.model_id, summary.plan.region_model_id
    assert mid == model_id_of(cfg) and region_mid == region_model_id_of(cfg)
    assert region_mid.endswith("_pp1-native-full-rgb-imnorm") and region_mid != mid
    assert region_mid.split("_pp1")[0] == mid.split("_pp1")[0]  # the run's model and weights
    assert "random-seed0" in region_mid  # never poses as pretrained
    got = rows(store, "SELECT DISTINCT model_id FROM embeddings WHERE camera LIKE 'FRONT.%'")
    assert got == [(region_mid,)]
    got = rows(store, "SELECT DISTINCT model_id FROM embeddings WHERE camera = 'FRONT'")
    assert got == [(mid,)]
    # Without an embedding model (--cameras none) regions are cut but nothing is embedded.
    bare = etl.plan(config(world, store, cameras="none"), etl.scan_inputs(cfg.input))
    assert bare.model_id is None and bare.region_model_id is None


@pytest.mark.slow
def test_a_rerun_embeds_nothing_and_rewrites_nothing(store, world):
    store, _ = store
    before = store_files(store)
    summary = etl.run(config(world, store))
    assert summary.plan.nothing_to_do and summary.regions_embedded == 0
    assert store_files(store) == before


@pytest.mark.slow
def test_a_lost_region_file_alone_is_embedded_again_with_the_same_vectors(world, tmp_path):
    torch.set_num_threads(1)
    store = tmp_path / "store"
    first = etl.run(config(world, store))
    mid = first.plan.region_model_id
    vectors = rows(store, VECTORS, [mid])
    lead = sorted({(v[0], v[2]) for v in vectors if v[2] == "FRONT.lead"})
    assert lead, "the world should have a segment with a lead car"
    segment, camera = lead[0]
    os.remove(emb.vector_file(str(store), mid, segment, camera))
    n = sum((v[0], v[2]) == (segment, camera) for v in vectors)

    plan = etl.plan(config(world, store), etl.scan_inputs([str(world / "*.tar")]))
    assert plan.regions_to_embed == [(segment, camera)] and not plan.work and not plan.to_embed
    again = etl.run(config(world, store))
    assert again.regions_embedded == n and again.complete
    assert rows(store, VECTORS, [mid]) == vectors


@pytest.mark.slow
def test_a_crop_that_does_not_decode_is_a_dead_letter_and_not_retried(world, tmp_path):
    """embed_regions on a store whose one crop is not a JPEG: its unit stores the other
    crops' vectors, one letter names the frame, and the plan takes the unit as done."""
    torch.set_num_threads(1)
    store = tmp_path / "store"
    etl.run(config(world, store, cameras="none"))  # regions, no embeddings
    path = next(p for p in Path(store, "regions").rglob("*.parquet"))
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    jpegs = table.column("jpeg").to_pylist()
    jpegs[0] = b"not a jpeg"
    table = table.set_column(table.schema.get_field_index("jpeg"), "jpeg", [jpegs])
    pq.write_table(table, path)
    segment = table.column("segment")[0].as_py()
    camera = emb.region_camera("FRONT", table.column("region")[0].as_py())

    embedder = Embedder(EmbeddingSpec("resnet18", "random", 0, native=True), batch_size=8)
    units = [(s, c) for s, c, _ in emb.missing_region_units(str(store), embedder.model_id)]
    outcomes = {(o.segment, o.camera): o for o in embed_regions(str(store), embedder, units)}
    assert outcomes[(segment, camera)].n_failed == 1
    letters = read_letters(str(store), embed_letters_name(segment, embedder.model_id, camera))
    assert [(d["stage"], d["record_index"]) for d in letters] == [
        ("embed", table.column("frame_index")[0].as_py())
    ]
    left = emb.missing_region_units(str(store), embedder.model_id)
    assert left == [(segment, camera, 1)]
    cfg = config(world, store)
    from pipelines.plan import missing_region_units

    done = etl.plan(cfg, etl.scan_inputs(cfg.input)).done
    assert missing_region_units(cfg, embedder.model_id, done) == []
