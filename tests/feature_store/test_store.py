"""The store on disk: layout, atomic writes, schema validation, ledger, dead letters, hashes."""

from __future__ import annotations

import glob
import os
import re

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_rows import example_rows

from feature_store import store
from feature_store.schema import EMBEDDINGS, IMAGES, LEDGER, OBJECTS
from feature_store.store import SchemaError


def tmp_files(root) -> list[str]:
    return glob.glob(os.path.join(str(root), "**", "*.tmp-*"), recursive=True)


def test_layout_schema_and_metadata(tmp_path):
    root = str(tmp_path)
    rows = example_rows(OBJECTS, 3, segment="seg1", split="training")
    path = store.write_table(root, OBJECTS, "seg1", rows, metadata={"config": {"a": 1}})

    assert path == os.path.join(root, "objects", "split=training", "seg1.parquet")
    assert path == store.segment_file(root, OBJECTS, "seg1", {"split": "training"})
    schema = pq.read_schema(path)
    assert schema.names == [c.name for c in OBJECTS.file_columns()]  # split is in the path
    assert schema.field("center_x_m").metadata[b"unit"] == b"m"
    assert schema.field("center_x_m").metadata[b"frame"] == b"vehicle"
    assert store.read_metadata(path)["config"] == '{"a": 1}'
    assert store.read_metadata(path)["table"] == "objects"
    assert pq.ParquetFile(path).metadata.row_group(0).column(0).compression == "ZSTD"
    assert pq.read_table(path).num_rows == 3
    assert tmp_files(root) == []


def test_partitions_from_argument_and_encoded(tmp_path):
    root = str(tmp_path)
    rows = example_rows(EMBEDDINGS, 2)
    del rows["model_id"], rows["camera"]
    path = store.write_table(
        root, EMBEDDINGS, "seg/1", rows, partitions={"model_id": "r18/v1", "camera": "FRONT"}
    )
    assert path == os.path.join(
        root,
        "embeddings",
        "model_id=r18%2Fv1",
        "camera=FRONT",
        store.file_stem("seg/1") + ".parquet",
    )
    assert store.segment_files(root, EMBEDDINGS, "seg/1") == [path]


def test_failure_mid_write_leaves_no_file(tmp_path):
    root = str(tmp_path)
    good = example_rows(OBJECTS, 2, segment="seg1", split="training")

    def chunks():
        yield good
        raise RuntimeError("worker died")  # after the temp file has been created and written

    with pytest.raises(RuntimeError, match="worker died"):
        store.write_table(root, OBJECTS, "seg1", chunks())
    assert not os.path.exists(store.segment_file(root, OBJECTS, "seg1", {"split": "training"}))
    assert tmp_files(root) == []


def test_failed_rewrite_keeps_previous_file(tmp_path):
    root = str(tmp_path)
    first = store.write_table(root, OBJECTS, "s", example_rows(OBJECTS, 2, split="training"))

    def chunks():
        yield example_rows(OBJECTS, 5, split="training")
        yield {"no_such_column": [1]}

    with pytest.raises(SchemaError, match="no_such_column"):
        store.write_table(root, OBJECTS, "s", chunks())
    assert pq.read_table(first).num_rows == 2
    assert tmp_files(root) == []


def test_streamed_chunks_and_empty_file(tmp_path):
    root = str(tmp_path)
    parts = {"split": "training", "camera": "FRONT"}
    chunks = (pa.table(example_rows(IMAGES, 2, **parts)) for _ in range(3))
    path = store.write_table(root, IMAGES, "s", chunks)
    assert pq.read_table(path).num_rows == 6

    empty = store.write_table(root, IMAGES, "e", [], partitions=parts)
    assert pq.read_table(empty).num_rows == 0
    assert pq.read_schema(empty).names == [c.name for c in IMAGES.file_columns()]


def test_cleanup_temp(tmp_path):
    root = str(tmp_path)
    final = store.write_table(root, OBJECTS, "s", example_rows(OBJECTS, 1, split="training"))
    stale = final + ".tmp-deadbeef"
    with open(stale, "wb") as f:
        f.write(b"PAR1 half a file")
    assert store.cleanup_temp(root, older_than_s=3600) == []  # it may be a live writer's
    assert store.cleanup_temp(root) == [stale]
    assert os.path.exists(final) and tmp_files(root) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("heading_rad"), r"missing column\(s\) \['heading_rad'\]"),
        (lambda r: r.update(bogus=[1, 2]), r"no column\(s\) \['bogus'\]"),
        (lambda r: r.update(center_x_m=["a", "b"]), "objects.center_x_m"),
        (lambda r: r.update(type=[1.5, 2.0]), "objects.type"),
        (lambda r: r.update(object_id=["a", None]), "objects.object_id: 1 null"),
        (lambda r: r.update(split=["training", "validation"]), "objects.split must be constant"),
        (lambda r: r.pop("split"), "partition column 'split'"),
    ],
)
def test_schema_errors_name_the_column(tmp_path, change, message):
    rows = example_rows(OBJECTS, 2)
    rows["split"] = ["training"] * 2
    change(rows)
    with pytest.raises(SchemaError, match=message):
        store.write_table(str(tmp_path), OBJECTS, "s", rows)
    assert store.table_files(str(tmp_path), OBJECTS) == []


def test_arrow_input_is_type_checked_and_cast_safely(tmp_path):
    root = str(tmp_path)
    rows = example_rows(OBJECTS, 2, split="training")
    rows["type"] = pa.array([1, 2], pa.int64())  # int64 -> int32 is safe for these values
    rows["center_x_m"] = pa.array([1, 2], pa.int16())  # ints become floats
    path = store.write_table(root, OBJECTS, "s", pa.table(rows))
    back = pq.read_table(path)
    assert back.schema.field("type").type == pa.int32()
    assert back.column("center_x_m").to_pylist() == [1.0, 2.0]

    rows["type"] = pa.array([1, 2**40], pa.int64())
    with pytest.raises(SchemaError, match="objects.type: cannot cast"):
        store.write_table(root, OBJECTS, "s", pa.table(rows))
    rows["type"] = pa.array(["1", "2"])
    with pytest.raises(SchemaError, match="objects.type: expected int32, got string"):
        store.write_table(root, OBJECTS, "s", pa.table(rows))


def test_partition_argument_must_agree_with_rows(tmp_path):
    rows = example_rows(OBJECTS, 2, split="training")
    with pytest.raises(SchemaError, match="rows hold \\['training'\\]"):
        store.write_table(str(tmp_path), OBJECTS, "s", rows, partitions={"split": "validation"})
    with pytest.raises(SchemaError, match="not by \\['camera'\\]"):
        store.write_table(str(tmp_path), OBJECTS, "s", rows, partitions={"camera": "FRONT"})


def test_ledger_round_trip_and_overwrite(tmp_path):
    root = str(tmp_path)
    assert store.read_ledger(root) == {}
    row = {
        k: v[0] for k, v in example_rows(LEDGER, 1).items() if k not in ("files", "other_sources")
    }
    row.update(segment="seg1", status="ok", config_hash="c1", code_version="v1")
    row.update(files=["frames/split=training/seg1.parquet"], other_sources=[])
    path = store.write_ledger_row(root, row, metadata={"config": row["config_json"]})
    assert path == os.path.join(root, "ledger", "seg1.parquet")
    assert store.read_ledger(root) == {"seg1": row}

    store.write_ledger_row(root, {**row, "status": "failed", "error": "boom"})  # overwrites
    assert store.read_ledger(root)["seg1"]["error"] == "boom"
    assert len(store.table_files(root, LEDGER)) == 1


def test_dead_letter_names_are_file_stems():
    assert store.dead_letter_name("seg1") == "seg1"
    assert store.dead_letter_name("a/b") != store.dead_letter_name("a_b")


def test_pandas_dataframe_input(tmp_path):
    import pandas as pd

    frame = pd.DataFrame(example_rows(OBJECTS, 3, split="training"))
    path = store.write_table(str(tmp_path), OBJECTS, "s", frame)
    back = pq.read_table(path)
    assert back.num_rows == 3 and back.schema.field("segment").type == pa.string()


@pytest.mark.parametrize(
    "name",
    [
        "x" * 300,
        "a/b",
        "../../etc",
        "..",
        ".hidden",
        "ünï-cödé 名前",
        "seg.parquet.tmp-1",
        "a\x00b",
    ],
)
def test_any_segment_name_gives_a_safe_bounded_file_name(tmp_path, name):
    """Defect 1: a 300-character context name failed the write with ENAMETOOLONG."""
    root = str(tmp_path)
    stem = store.file_stem(name)
    assert len(stem) <= 81 and re.fullmatch(
        r"[A-Za-z0-9_][A-Za-z0-9_.~-]*|[A-Za-z0-9_.-]*~[0-9a-f]{16}", stem
    )
    rows = example_rows(OBJECTS, 2, segment=name, split="training")
    path = store.write_table(root, OBJECTS, name, rows)
    assert os.path.dirname(path) == os.path.join(root, "objects", "split=training")
    assert pq.read_table(path).column("segment").to_pylist() == [name, name]  # the real name
    assert store.segment_files(root, OBJECTS, name) == [path]
    assert store.cleanup_temp(root) == []


def test_file_stems_keep_plain_names_and_never_collide():
    assert store.file_stem("10017090168044687777_6380_000_6400_000") == (
        "10017090168044687777_6380_000_6400_000"
    )
    names = ["a/b", "a_b", "a?b", "x" * 300, "x" * 301, "a_b~" + "0" * 16]
    assert len({store.file_stem(n) for n in names}) == len(names)


def test_staged_files_appear_only_when_committed(tmp_path):
    root = str(tmp_path)
    first = store.write_table(root, OBJECTS, "s", example_rows(OBJECTS, 2, split="training"))
    staged = store.stage_table(root, OBJECTS, "s", example_rows(OBJECTS, 5, split="training"))
    assert staged.path == first and pq.read_table(first).num_rows == 2
    store.discard([staged])
    assert tmp_files(root) == [] and pq.read_table(first).num_rows == 2
    staged = store.stage_table(root, OBJECTS, "s", example_rows(OBJECTS, 5, split="training"))
    assert store.commit([staged]) == [first] and pq.read_table(first).num_rows == 5


def test_an_unreadable_ledger_file_costs_only_its_segment(tmp_path):
    root = str(tmp_path)
    row = {
        k: v[0] for k, v in example_rows(LEDGER, 1).items() if k not in ("files", "other_sources")
    }
    row.update(files=[], other_sources=[])
    for seg in ("a", "b"):
        store.write_ledger_row(root, {**row, "segment": seg})
    with open(store.ledger_file(root, "a"), "wb") as f:
        f.write(b"garbage")
    assert set(store.read_ledger(root)) == {"b"}
    assert store.remove_ledger_row(root, "b") and not store.remove_ledger_row(root, "b")


def test_a_file_staged_a_chunk_at_a_time_writes_whole_row_groups_or_nothing(tmp_path):
    """StagedFile (a motion shard's files, one segment at a time): chunks are buffered into
    row groups of at least ROW_GROUP_ROWS rows, a file with no rows is still a valid file of
    the schema, and an aborted one leaves nothing behind."""
    root = str(tmp_path)
    chunk = pa.table(example_rows(OBJECTS, store.ROW_GROUP_ROWS // 2 + 1))
    parts = {"split": chunk.column("split")[0].as_py()}
    chunk = chunk.drop_columns(["split"])
    staged = store.StagedFile(root, OBJECTS, "training.tfrecord-00000-of-00001", parts)
    for _ in range(3):
        staged.write(chunk)
    path = store.commit([staged.finish()])[0]
    meta = pq.ParquetFile(path).metadata
    assert meta.num_rows == 3 * chunk.num_rows and meta.num_row_groups == 2
    assert (
        pq.read_table(path).slice(0, chunk.num_rows).equals(store.conform(OBJECTS, chunk, parts)[0])
    )
    empty = store.StagedFile(root, OBJECTS, "empty", parts)
    assert pq.read_table(store.commit([empty.finish()])[0]).num_rows == 0
    gone = store.StagedFile(root, OBJECTS, "gone", parts)
    gone.write(chunk)
    gone.abort()
    assert not glob.glob(os.path.join(root, "**", "gone*"), recursive=True)
