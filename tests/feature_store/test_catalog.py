"""The DuckDB catalog: views over real Parquet files, empty-store views, partitions, pruning."""

from __future__ import annotations

import os

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_rows import example_rows

from feature_store import catalog, store
from feature_store.schema import EMBEDDINGS, IMAGES, OBJECTS, Table


def describe(con: duckdb.DuckDBPyConnection, view: str) -> list[tuple[str, str]]:
    return [(r[0], r[1]) for r in con.sql(f"DESCRIBE {view}").fetchall()]


def schema_columns(table: Table) -> list[tuple[str, str]]:
    types = catalog.duckdb_types(table)
    return [(n, types[n]) for n in table.names]


@pytest.fixture
def objects_store(tmp_path) -> str:
    root = str(tmp_path / "store")
    store.write_table(root, OBJECTS, "s1", example_rows(OBJECTS, 3, segment="s1", split="training"))
    store.write_table(root, OBJECTS, "s2", example_rows(OBJECTS, 2, segment="s2", split="2024"))
    return root


def test_every_schema_table_is_a_view():
    names = [t.name for t in catalog.tables()]
    assert {"objects", "images", "embeddings", "ledger", "dead_letters"} <= set(names)
    assert len(names) == len(set(names))


def test_empty_store_views_have_schema_columns(tmp_path):
    root = str(tmp_path / "nothing-here")
    with catalog.connect(root) as con:
        for table in catalog.tables():
            assert describe(con, table.name) == schema_columns(table)
            assert con.sql(f"SELECT count(*) FROM {table.name}").fetchall() == [(0,)]
    assert catalog.query(root, "SELECT * FROM embeddings").column_names == EMBEDDINGS.names


def test_views_over_files_have_schema_columns_in_order(objects_store):
    with catalog.connect(objects_store) as con:
        assert describe(con, "objects") == schema_columns(OBJECTS)  # split back in its place
        rows = con.sql(
            "SELECT split, typeof(split), count(*) FROM objects GROUP BY ALL ORDER BY 1"
        ).fetchall()
    # Partition values stay strings: '2024' is not auto-typed into an integer.
    assert rows == [("2024", "VARCHAR", 2), ("training", "VARCHAR", 3)]


def test_partition_filter_prunes_files(objects_store):
    with catalog.connect(objects_store) as con:
        plan = con.sql("EXPLAIN ANALYZE SELECT * FROM objects WHERE split = 'training'").fetchall()
        text = "\n".join(str(cell) for row in plan for cell in row)
        assert "Scanning Files: 1/2" in text
        got = con.sql("SELECT DISTINCT segment FROM objects WHERE split = 'training'").fetchall()
    assert got == [("s1",)]


def test_encoded_partition_values_round_trip(tmp_path):
    root = str(tmp_path)
    rows = example_rows(EMBEDDINGS, 2, model_id="resnet18/imagenet v1", camera="FRONT")
    store.write_table(root, EMBEDDINGS, "s1", rows)
    got = catalog.query(root, "SELECT DISTINCT model_id, camera, len(embedding) FROM embeddings")
    assert got.to_pylist() == [
        {"model_id": "resnet18/imagenet v1", "camera": "FRONT", "len(embedding)": 4}
    ]
    assert got.schema.field("model_id").type == pa.string()


def test_temp_files_are_invisible(objects_store):
    final = store.segment_file(objects_store, OBJECTS, "s1", {"split": "training"})
    with open(final + ".tmp-0123", "wb") as f:
        f.write(b"PAR1 half written")
    assert catalog.query(objects_store, "SELECT count(*) AS n FROM objects").to_pylist() == [
        {"n": 5}
    ]


def test_multi_partition_table_and_refresh(tmp_path):
    root = str(tmp_path)
    con = catalog.connect(root)
    assert con.sql("SELECT count(*) FROM images").fetchall() == [(0,)]
    for camera in ("FRONT", "SIDE_LEFT"):
        rows = example_rows(IMAGES, 2, split="validation", camera=camera)
        store.write_table(root, IMAGES, "s1", rows)
    catalog.create_views(con, root)  # the first files of a table need fresh views
    got = con.sql(
        "SELECT camera, count(*), sum(octet_length(preview_jpeg)) FROM images "
        "WHERE split = 'validation' GROUP BY 1 ORDER BY 1"
    ).fetchall()
    con.close()
    assert got == [("FRONT", 2, 20), ("SIDE_LEFT", 2, 20)]


def test_init_sql_runs_on_a_bare_connection(objects_store, tmp_path, monkeypatch):
    sql = catalog.init_sql(objects_store)
    monkeypatch.chdir(tmp_path)  # views use absolute paths, as the duckdb binary would need
    with duckdb.connect() as con:
        con.execute(sql)
        assert con.sql("SELECT count(*) FROM objects").fetchall() == [(5,)]
        assert con.sql("SELECT count(*) FROM ledger").fetchall() == [(0,)]


def test_query_returns_arrow_and_raises_duckdb_errors(objects_store):
    result = catalog.query(objects_store, "SELECT max(timestamp_micros) AS t FROM objects")
    assert isinstance(result, pa.Table) and result.schema.field("t").type == pa.int64()
    with pytest.raises(duckdb.Error, match="no_such_column"):
        catalog.query(objects_store, "SELECT no_such_column FROM objects")


def test_column_missing_from_older_files_is_null(objects_store):
    # A file written before a column was declared: the view still answers, with NULLs.
    old = pa.table(example_rows(OBJECTS, 1, segment="old")).drop_columns(
        ["split", "num_lidar_points_in_box"]
    )
    pq.write_table(old, os.path.join(objects_store, "objects", "split=training", "old.parquet"))
    got = catalog.query(
        objects_store,
        "SELECT segment, num_lidar_points_in_box AS n FROM objects WHERE segment IN ('old', 's1') "
        "ORDER BY segment, n LIMIT 2",
    ).to_pylist()
    assert got == [{"segment": "old", "n": None}, {"segment": "s1", "n": 0}]

    only_old = os.path.join(objects_store, "objects")
    for path in store.table_files(objects_store, OBJECTS):
        if not path.endswith("old.parquet"):
            os.remove(path)
    assert os.listdir(only_old)
    with catalog.connect(objects_store) as con:
        assert describe(con, "objects") == schema_columns(OBJECTS)
        assert con.sql("SELECT num_lidar_points_in_box FROM objects").fetchall() == [(None,)]
