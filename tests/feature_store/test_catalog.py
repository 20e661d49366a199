"""The DuckDB catalog: views over real Parquet files, empty-store views, partitions, pruning."""

from __future__ import annotations

import os

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_rows import example_rows

from feature_store import catalog, store, views
from feature_store.schema import EMBEDDINGS, IMAGES, OBJECTS, Table
from feature_store.sql_safety import QueryRefused


def describe(con: duckdb.DuckDBPyConnection, view: str) -> list[tuple[str, str]]:
    return [(r[0], r[1]) for r in con.sql(f"DESCRIBE {view}").fetchall()]


def schema_columns(table: Table) -> list[tuple[str, str]]:
    types = views.duckdb_types(table)
    return [(n, types[n]) for n in table.names]


@pytest.fixture
def objects_store(tmp_path) -> str:
    root = str(tmp_path / "store")
    store.write_table(root, OBJECTS, "s1", example_rows(OBJECTS, 3, segment="s1", split="training"))
    store.write_table(root, OBJECTS, "s2", example_rows(OBJECTS, 2, segment="s2", split="2024"))
    return root


def test_every_schema_table_is_a_view():
    names = [t.name for t in views.tables()]
    assert {"objects", "images", "embeddings", "ledger", "dead_letters"} <= set(names)
    assert len(names) == len(set(names))


def test_empty_store_views_have_schema_columns(tmp_path):
    root = str(tmp_path / "nothing-here")
    with catalog.connect(root) as con:
        for table in views.tables():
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
    views.create_views(con, root)  # the first files of a table need fresh views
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


# ----------------------------------------------------------------- schema in SQL, enums


def test_duckdb_type_names_match_duckdbs_own_arrow_mapping():
    with duckdb.connect() as con:
        for table in views.tables():
            plain = [c for c in table.columns if not c.enum]
            empty = pa.schema([c.field() for c in plain]).empty_table()
            rel = con.from_arrow(empty)
            assert [str(t) for t in rel.types] == [views.arrow_to_duckdb(c.type) for c in plain]


def test_catalog_glob_lists_the_files_store_writes(objects_store):
    with duckdb.connect() as con:
        pattern = views.table_glob(objects_store, OBJECTS.name)
        globbed = sorted(
            r[0] for r in con.execute("SELECT file FROM glob(?)", [pattern]).fetchall()
        )
    assert globbed == store.table_files(objects_store, OBJECTS)


def test_columns_view_describes_every_schema_column(objects_store):
    with catalog.connect(objects_store) as con:
        rows = con.sql(
            "SELECT table_name, column_name, type, unit, frame, description, is_partition "
            "FROM columns"
        ).fetchall()
    expected = [
        (
            t.name,
            c.name,
            views.view_type(c),
            c.unit,
            c.frame,
            c.description,
            c.name in t.partition_by,
        )
        for t in views.tables()
        for c in t.columns
    ]
    assert rows == expected
    assert ("objects", "center_x_m", "DOUBLE", "m", "vehicle") in [r[:5] for r in rows]


def test_label_types_by_name(objects_store):
    # example rows have type codes 0, 1, 2 (s1) and 0, 1 (s2)
    with catalog.connect(objects_store) as con:
        got = con.sql(
            "SELECT type, count(*) FROM objects WHERE type IN ('VEHICLE', 'PEDESTRIAN') "
            "GROUP BY 1 ORDER BY 1"
        ).fetchall()
        assert got == [("VEHICLE", 2), ("PEDESTRIAN", 1)]
        assert con.sql("SELECT count(*) FROM objects WHERE type = 'CYCLIST'").fetchall() == [(0,)]
        assert con.sql("SELECT min(enum_code(type)) FROM objects").fetchall() == [(0,)]


def test_enum_code_without_a_name_is_an_error_not_null(tmp_path):
    root = str(tmp_path)
    rows = example_rows(OBJECTS, 1, segment="s9", split="training")
    rows["type"] = [7]
    store.write_table(root, OBJECTS, "s9", rows)
    with pytest.raises(duckdb.Error, match="type holds a code with no name in schema.py: 7"):
        catalog.query(root, "SELECT type FROM objects")


def test_a_table_added_to_schema_gets_a_view(tmp_path, monkeypatch):
    from feature_store import schema

    extra = schema.Table(
        name="predictions_test",
        description="a table another engineer adds",
        key=("segment",),
        columns=(schema.SEGMENT, schema.Column("horizon", pa.int32(), "frames ahead")),
    )
    monkeypatch.setattr(schema, "PREDICTIONS_TEST", extra, raising=False)
    with catalog.connect(str(tmp_path)) as con:
        assert describe(con, "predictions_test") == [("segment", "VARCHAR"), ("horizon", "INTEGER")]
        assert con.sql(
            "SELECT count(*) FROM columns WHERE table_name = 'predictions_test'"
        ).fetchall() == [(2,)]


def test_views_cache_is_current_and_rebuilt_when_damaged(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert views.describe() == views.describe_schema()
    (cache,) = (tmp_path / "drivecast").glob("views-*.json")
    cache.write_text("{ not json")
    assert views.describe() == views.describe_schema()
    assert cache.read_text().startswith("[")


# --------------------------------------------------------------------- the HTTP sandbox


@pytest.fixture
def sandbox(objects_store):
    with catalog.connect_sandboxed(objects_store) as con:
        yield con


def test_sandbox_answers_queries(sandbox, objects_store):
    assert catalog.execute_sandboxed(sandbox, "SELECT count(*) AS n FROM objects").to_pylist() == [
        {"n": 5}
    ]
    direct = f"SELECT count(*) AS n FROM read_parquet('{objects_store}/objects/**/*.parquet')"
    assert catalog.execute_sandboxed(sandbox, direct).to_pylist() == [{"n": 5}]
    for q in (
        "DESCRIBE objects",
        "SHOW TABLES",
        "SUMMARIZE objects",
        "EXPLAIN SELECT 1",
        "SELECT * FROM columns",
    ):
        assert catalog.execute_sandboxed(sandbox, q).num_rows > 0, q


@pytest.mark.parametrize(
    "statement",
    [
        "COPY (SELECT 1) TO '{out}/x.csv'",
        "COPY (SELECT * FROM objects) TO '{store}/objects/split=training/x.parquet'",
        "ATTACH '{out}/a.duckdb' AS a",
        "ATTACH ':memory:' AS m",
        "SELECT * FROM read_text('/etc/passwd')",
        "SELECT * FROM read_text('{store}/../secret.txt')",
        "SELECT * FROM read_text('{store}/link/secret.txt')",  # a symlink out of the store
        "SELECT * FROM read_text('{store}2/secret.txt')",  # a sibling sharing its prefix
        "SELECT * FROM glob('/etc/*')",
        "INSTALL httpfs",
        "LOAD json",
        "SET threads = 1",
        "SET enable_external_access = true",
        "PRAGMA threads = 1",
        "RESET memory_limit",
        "CALL pragma_version()",
        "CREATE TABLE t AS SELECT 1",
        "EXPLAIN ANALYZE COPY (SELECT 1) TO '{out}/y.csv'",
        "SELECT 1; COPY (SELECT 1) TO '{out}/z.csv'",
        "EXPORT DATABASE '{out}/e'",
    ],
)
def test_sandbox_refuses_writes_reads_outside_and_changes(
    sandbox, objects_store, tmp_path, statement
):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "secret.txt").write_text("secret")
    sibling = tmp_path / "store2"
    sibling.mkdir()
    (sibling / "secret.txt").write_text("secret")
    link = os.path.join(objects_store, "link")
    if not os.path.lexists(link):
        os.symlink(tmp_path, link)
    before = sorted(store.table_files(objects_store, OBJECTS))
    with pytest.raises(QueryRefused, match="^refused: ") as info:
        catalog.execute_sandboxed(sandbox, statement.format(store=objects_store, out=out))
    assert "\n" not in str(info.value)
    assert list(out.iterdir()) == []
    assert sorted(store.table_files(objects_store, OBJECTS)) == before
    assert catalog.execute_sandboxed(sandbox, "SELECT 1 AS still_open").num_rows


def test_sandbox_lets_sql_errors_through_as_duckdb_errors(sandbox):
    with pytest.raises(duckdb.Error, match="no_such_column"):
        catalog.execute_sandboxed(sandbox, "SELECT no_such_column FROM objects")


def test_sandbox_stops_reading_after_max_rows(sandbox):
    got = catalog.execute_sandboxed(sandbox, "SELECT * FROM range(100000000) t(i)", max_rows=41)
    assert got.num_rows == 41 and got.column("i").to_pylist()[-1] == 40
    small = catalog.execute_sandboxed(sandbox, "SELECT * FROM objects", max_rows=41)
    assert small.num_rows == 5 and small.column_names == OBJECTS.names
