"""The embedding cache: missing images by content, vectors reused by content, merges."""

import numpy as np
import pyarrow.parquet as pq
from store_rows import example_rows

from feature_store import embeddings as emb
from feature_store import store
from feature_store.schema import EMBEDDINGS, IMAGES

MODEL = "resnet18-avgpool_random/seed0"  # a "/" so the partition value must be encoded


def write_images(root, segment, camera, shas):
    rows = example_rows(IMAGES, len(shas), segment=segment, camera=camera, split="training")
    rows["timestamp_micros"] = [100 * i for i in range(len(shas))]
    rows["image_sha256"] = list(shas)
    store.write_table(root, IMAGES, segment, rows)


def vec(v):
    return np.full(4, v, np.float32)


def test_missing_images_are_keyed_by_content_and_merges_keep_the_rest(tmp_path):
    root = str(tmp_path)
    write_images(root, "s1", "FRONT", ["a", "b", "c"])
    write_images(root, "s2", "FRONT", ["a", "d"])
    assert emb.missing_units(root, MODEL) == [("s1", "FRONT"), ("s2", "FRONT")]
    assert emb.counts(root, MODEL) == (0, 5)
    emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [0, 100],
                      "image_sha256": ["a", "b"], "embedding": [vec(1), vec(2)]})  # fmt: skip
    miss = emb.missing_images(root, MODEL)
    assert list(zip(miss.column("segment").to_pylist(), miss.column("image_sha256").to_pylist(),
                    strict=True)) == [("s1", "c"), ("s2", "a"), ("s2", "d")]  # fmt: skip
    # Same bytes, same vector: s2's "a" is served from s1's file, "d" is unknown.
    known = emb.known_vectors(root, MODEL, {"a", "d"})
    assert set(known) == {"a"} and (known["a"] == 1).all()
    # A merge adds c and keeps a, b; rows in time order.
    path = emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [200],
                             "image_sha256": ["c"], "embedding": [vec(3)]})  # fmt: skip
    assert "model_id=resnet18-avgpool_random%2Fseed0" in path
    t = pq.read_table(path)
    assert t.column("image_sha256").to_pylist() == ["a", "b", "c"]
    assert emb.counts(root, MODEL, segments=["s1"]) == (3, 3)
    assert emb.missing_units(root, MODEL) == [("s2", "FRONT")]
    assert emb.model_ids(root) == [MODEL]
    assert emb.missing_units(root, "other-model", cameras=["SIDE_LEFT"]) == []


def test_a_vector_of_other_bytes_is_stale(tmp_path):
    root = str(tmp_path)
    write_images(root, "s1", "FRONT", ["a", "b"])
    emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [0, 100],
                      "image_sha256": ["a", "b"], "embedding": [vec(1), vec(2)]})  # fmt: skip
    write_images(root, "s1", "FRONT", ["a", "b2"])  # the segment re-read: image 2 changed
    assert emb.missing_images(root, MODEL).column("image_sha256").to_pylist() == ["b2"]
    emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [100],
                      "image_sha256": ["b2"], "embedding": [vec(5)]})  # fmt: skip
    t = pq.read_table(emb.vector_file(root, MODEL, "s1", "FRONT"))
    assert t.column("image_sha256").to_pylist() == ["a", "b2"]  # the stale row replaced
    assert emb.missing_units(root, MODEL) == []


def test_merge_without_keeping_writes_exactly_the_rows(tmp_path):
    root = str(tmp_path)
    emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [0, 100],
                      "image_sha256": ["a", "b"], "embedding": [vec(1), vec(2)]})  # fmt: skip
    path = emb.merge_vectors(root, MODEL, "s1", "FRONT", {"timestamp_micros": [300],
                             "image_sha256": ["z"], "embedding": [vec(9)]},
                             keep_existing=False)  # fmt: skip
    assert pq.read_table(path).column("image_sha256").to_pylist() == ["z"]


def test_known_hashes(tmp_path):
    root = str(tmp_path)
    assert emb.known_hashes(root, "m1") == set()
    for model, camera, seg, hashes in [
        ("m1", "FRONT", "s1", ["a", "b"]),
        ("m1", "SIDE_LEFT", "s1", ["c"]),
        ("m1", "FRONT", "s2", ["a", "d"]),
        ("m2", "FRONT", "s1", ["x"]),
    ]:
        rows = example_rows(EMBEDDINGS, len(hashes), model_id=model, camera=camera, segment=seg)
        rows["image_sha256"] = hashes
        store.write_table(root, EMBEDDINGS, seg, rows)
    assert emb.known_hashes(root, "m1") == {"a", "b", "c", "d"}
    assert emb.known_hashes(root, "m2") == {"x"}
    assert emb.known_hashes(root, "m3") == set()
