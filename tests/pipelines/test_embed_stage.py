"""embed_unit on its own (no Beam), with a real resnet18 at a small input size."""

from __future__ import annotations

import errno
import math
import os
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from feature_store import schema
from feature_store import store as fstore
from feature_store.catalog import connect
from feature_store.embeddings import vector_file
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.dead_letters import images_letters_name, read_letters
from pipelines.embed_stage import embed_unit, letters_name
from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.embedding.decode import ImageDecodeError, decode_reduced, image_sha256
from pipelines.ledger import files_present
from pipelines.plan import missing_embedding_units
from pipelines.previews import make_preview
from pipelines.segment_stage import embed_units, process_segment
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import camera_images
from pipelines.waymo.sources import list_sources
from pipelines.work_items import EmbedUnit, SegmentWork


@pytest.fixture(scope="module")
def embedder():
    torch.set_num_threads(1)
    return Embedder(EmbeddingSpec("resnet18", "random", 0, image_size=64), batch_size=6)


def _cfg(store, cameras="FRONT"):
    return ETLConfig(input=["x"], store=str(store), cameras=cameras)


def _processed(source, store, cameras="FRONT"):
    """The segment stage's outcome and the units it hands the embedding stage."""
    cfg = etl.stage_config(_cfg(store, cameras))
    outcome = process_segment(source, cfg)
    return outcome, embed_units(SegmentWork(source), outcome, cfg)


def _front_jpegs(source) -> list[bytes]:
    return [camera_images(f, ["FRONT"])[0][1] for _, f in read_frames(source)]


def test_embed_unit_writes_vectors_and_previews_then_serves_the_cache(
    tiny_training, tmp_path, embedder
):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    store = str(tmp_path / "store")
    outcome, (unit,) = _processed(source, store)
    row = fstore.read_ledger(store)[outcome.segment]
    assert not files_present(store, row)  # the FRONT previews are the embedding stage's
    done, letters = embed_unit(unit, embedder, store)
    assert (done.n_images, done.n_embedded, done.n_cached, done.n_previews) == (12, 12, 0, 12)
    assert letters == []
    assert files_present(store, row)
    with connect(store) as con:
        joined = con.execute(
            "SELECT count(*), min(len(e.embedding)) FROM images i JOIN embeddings e "
            "USING (segment, timestamp_micros, camera, image_sha256)"
        ).fetchall()[0]
        previews = [r[0] for r in con.execute(
            "SELECT preview_jpeg FROM images ORDER BY frame_index").fetchall()]  # fmt: skip
    assert joined == (12, 512)
    # the same bytes the segment stage (and the server) makes of a camera it does not embed
    assert previews == [make_preview(j, 224).preview_jpeg for j in _front_jpegs(source)]
    # a unit of a segment done before embeds what lacks a vector: nothing, no file rewritten
    path = vector_file(store, embedder.model_id, unit.segment, unit.camera)
    mtime = os.stat(path).st_mtime_ns
    again, _ = embed_unit(EmbedUnit(source, unit.segment, "FRONT"), embedder, store)
    assert (again.n_embedded, again.n_cached) == (0, 12)
    assert os.stat(path).st_mtime_ns == mtime


def test_each_image_is_decoded_once_for_its_preview_and_its_embedding(
    tiny_training, tmp_path, embedder, monkeypatch
):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    store = str(tmp_path / "store")
    _, (unit,) = _processed(source, store)
    calls: Counter[str] = Counter()
    real = decode_reduced

    def counted(data, *args, **kwargs):
        calls[image_sha256(data)] += 1
        return real(data, *args, **kwargs)

    monkeypatch.setattr("pipelines.previews.decode_reduced", counted)
    monkeypatch.setattr("pipelines.embedding.decode.decode_reduced", counted)
    embed_unit(unit, embedder, store)
    jpegs = _front_jpegs(source)
    assert calls == Counter(image_sha256(j) for j in jpegs)  # once each
    # the vectors are those of the embedding's own decode path
    monkeypatch.undo()
    t = pq.read_table(vector_file(store, embedder.model_id, unit.segment, unit.camera))
    np.testing.assert_allclose(
        np.array(t.column("embedding").to_pylist()), embedder.embed_jpegs(jpegs), atol=1e-5
    )


def test_images_of_rejected_frames_are_neither_embedded_nor_previewed(
    tiny_training, inputs, tmp_path, embedder
):
    (_, data), _ = inputs.members(tiny_training / "training_0000.tar")
    frames = inputs.frames(data)
    frames[2].pose.transform[0] = math.nan  # this frame never enters the store
    (source,) = list_sources(str(inputs.segment_file(tmp_path / "in", "s", frames)))
    store = str(tmp_path / "store")
    outcome, (unit,) = _processed(source, store)
    assert outcome.n_frames == 11 and len(unit.images.records) == 11
    result, _ = embed_unit(unit, embedder, store)
    assert result.n_images == 11 and result.n_embedded == 11
    with connect(store) as con:
        ts = {r[0] for r in con.execute("SELECT timestamp_micros FROM embeddings").fetchall()}
        images = con.execute("SELECT timestamp_micros, frame_index FROM images").fetchall()
        frame_ts = con.execute("SELECT timestamp_micros, frame_index FROM frames").fetchall()
    assert frames[2].timestamp_micros not in ts and len(ts) == 11
    assert sorted(images) == sorted(frame_ts)  # one preview per stored frame, same index


def test_an_undecodable_image_is_an_images_letter_and_costs_only_itself(
    tiny_training, inputs, tmp_path, embedder
):
    (_, data), _ = inputs.members(tiny_training / "training_0000.tar")
    frames = inputs.frames(data)
    frames[3].images[0].image = frames[3].images[0].image[:-300]  # a truncated JPEG
    (source,) = list_sources(str(inputs.segment_file(tmp_path / "in", "s", frames)))
    store = str(tmp_path / "store")
    outcome, (unit,) = _processed(source, store)
    result, letters = embed_unit(unit, embedder, store)
    assert [(d["source"], d["record_index"], d["stage"]) for d in letters] == [
        (source.display, 3, "images")
    ]
    assert "truncated" in letters[0]["reason"]
    assert read_letters(store, images_letters_name(unit.segment, "FRONT")) == letters
    assert read_letters(store, letters_name(unit, embedder.model_id)) == []
    assert (result.n_embedded, result.n_previews) == (11, 11)
    assert files_present(store, fstore.read_ledger(store)[outcome.segment])
    with connect(store) as con:
        assert con.execute("SELECT count(*) FROM images").fetchall() == [(11,)]
        assert con.execute("SELECT count(*) FROM embeddings").fetchall() == [(11,)]
    # a plain unit of the done segment finds nothing missing: the bad image has no preview
    cfg = _cfg(store)
    assert missing_embedding_units(cfg, embedder.model_id, {unit.segment: source}) == []


def _failing_decode(bad: str, exc: Exception):
    from pipelines.embedding.decode import decode_image

    def decode(data, size, name="<bytes>"):
        if image_sha256(data) == bad:
            raise exc
        return decode_image(data, size, name)

    return decode


def test_an_image_that_previews_but_cannot_be_embedded_is_not_retried_forever(
    tiny_training, tmp_path, embedder, monkeypatch
):
    """Its unit counted as missing on every run, and every run exited 1."""
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    store = str(tmp_path / "store")
    outcome, _ = _processed(source, store, cameras="none")  # FRONT previewed, not embedded
    done = {outcome.segment: source}
    (unit,) = missing_embedding_units(_cfg(store), embedder.model_id, done)
    bad = image_sha256(_front_jpegs(source)[5])
    error = ImageDecodeError("x", "a decoder that refuses it")
    monkeypatch.setattr("pipelines.embedding.batch.decode_image", _failing_decode(bad, error))
    result, letters = embed_unit(unit, embedder, store)
    assert (result.n_embedded, result.n_failed) == (11, 1)
    assert [(d["source"], d["record_index"], d["stage"]) for d in letters] == [
        (source.display, 5, "embed")
    ]
    assert missing_embedding_units(_cfg(store), embedder.model_id, done) == []


def test_an_environmental_embedding_failure_is_retried(
    tiny_training, tmp_path, embedder, monkeypatch
):
    source = list_sources(str(tiny_training / "training_0000.tar"))[0]
    store = str(tmp_path / "store")
    outcome, _ = _processed(source, store, cameras="none")
    done = {outcome.segment: source}
    (unit,) = missing_embedding_units(_cfg(store), embedder.model_id, done)
    bad = image_sha256(_front_jpegs(source)[5])
    error = OSError(errno.EIO, "Input/output error")
    monkeypatch.setattr("pipelines.embedding.batch.decode_image", _failing_decode(bad, error))
    with pytest.raises(OSError):  # the DoFn makes it the unit's error, claiming nothing
        embed_unit(unit, embedder, store)
    assert missing_embedding_units(_cfg(store), embedder.model_id, done) == [unit]
    assert not os.path.exists(fstore.segment_file(store, schema.DEAD_LETTERS,
                                              letters_name(unit, embedder.model_id)))  # fmt: skip
