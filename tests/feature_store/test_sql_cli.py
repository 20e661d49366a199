"""``drivecast sql``: table, csv and json output, query errors, the interactive session."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys

import pytest
from store_rows import example_rows

from drivecast.cli import main
from feature_store import store
from feature_store.schema import EMBEDDINGS, IMAGES, OBJECTS

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory) -> str:
    root = str(tmp_path_factory.mktemp("store"))
    store.write_table(root, OBJECTS, "s1", example_rows(OBJECTS, 3, segment="s1", split="training"))
    images = example_rows(IMAGES, 2, segment="s1", split="training", camera="FRONT")
    images["preview_jpeg"] = [b"\xff\xd8" + bytes(1000), b"\xff\xd8"]
    store.write_table(root, IMAGES, "s1", images)
    emb = example_rows(EMBEDDINGS, 2, segment="s1", model_id="m1", camera="FRONT")
    emb["embedding"] = [[0.25] * 512, [0.5] * 3]
    store.write_table(root, EMBEDDINGS, "s1", emb)
    return root


def sql(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["sql", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_table_format(store_dir, capsys):
    rc, out, _ = sql(
        capsys,
        "SELECT object_id, frame_index, center_x_m FROM objects ORDER BY frame_index",
        "--store",
        store_dir,
    )
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split() == ["object_id", "frame_index", "center_x_m"]
    assert lines[2].split() == ["object_id-0", "0", "0.5"]
    assert len({len(line) for line in lines[1:5]}) == 1  # aligned: same width every row
    assert lines[-1] == "(3 rows)"


def test_table_format_abbreviates_binary_and_long_lists(store_dir, capsys):
    rc, out, _ = sql(
        capsys,
        "SELECT i.preview_jpeg, e.embedding FROM images i JOIN embeddings e USING "
        "(segment, timestamp_micros, camera) ORDER BY i.timestamp_micros",
        "--store",
        store_dir,
    )
    assert rc == 0
    assert "<1002 bytes>" in out and "<2 bytes>" in out
    assert "… (512 items)]" in out and "[0.5, 0.5, 0.5]" in out
    assert max(len(line) for line in out.splitlines()) < 120


def test_csv_format(store_dir, capsys):
    rc, out, _ = sql(
        capsys,
        "SELECT segment, split, count(*) AS n FROM objects GROUP BY ALL",
        "--store",
        store_dir,
        "--format",
        "csv",
    )
    assert rc == 0
    assert list(csv.reader(io.StringIO(out))) == [
        ["segment", "split", "n"],
        ["s1", "training", "3"],
    ]


def test_json_format(store_dir, capsys):
    rc, out, _ = sql(
        capsys,
        "SELECT camera, image_sha256, embedding FROM embeddings ORDER BY timestamp_micros",
        "--store",
        store_dir,
        "--format",
        "json",
    )
    assert rc == 0
    rows = json.loads(out)
    assert isinstance(rows, list) and len(rows) == 2
    assert all(set(r) == {"camera", "image_sha256", "embedding"} for r in rows)
    assert rows[1] == {"camera": "FRONT", "image_sha256": "image_sha256-1", "embedding": [0.5] * 3}
    assert len(rows[0]["embedding"]) == 512  # json is for machines: nothing abbreviated


def test_json_binary_and_nan(store_dir, capsys):
    rc, out, _ = sql(
        capsys,
        "SELECT 'nan'::DOUBLE AS x, '\\x41'::BLOB AS b",
        "--store",
        store_dir,
        "--format",
        "json",
    )
    assert rc == 0 and json.loads(out) == [{"x": None, "b": "QQ=="}]


def test_query_error_exits_2(store_dir, capsys):
    rc, out, err = sql(capsys, "SELECT no_such_column FROM objects", "--store", store_dir)
    assert rc == 2 and out == ""
    assert "no_such_column" in err and "Binder Error" in err


def test_fresh_store_queries_do_not_fail(tmp_path, capsys):
    rc, out, _ = sql(
        capsys, "SELECT count(*) AS n FROM ledger", "--store", str(tmp_path), "--format", "json"
    )
    assert rc == 0 and json.loads(out) == [{"n": 0}]


def cli(*argv: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "drivecast.cli", "sql", *argv],
        input=stdin,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


def test_subprocess_query_json(store_dir):
    proc = cli("SELECT count(*) AS n FROM objects", "--store", store_dir, "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [{"n": 3}]


def test_interactive_session_from_stdin(store_dir):
    proc = cli("--store", store_dir, stdin="SELECT 42 AS x;\n.quit\n")
    assert proc.returncode == 0, proc.stderr
    assert "42" in proc.stdout


def test_python_shell_multiline_errors_and_eof(store_dir):
    script = (
        "SELECT count(*)\n  AS n\nFROM objects;\n"
        "SELECT nope;\n"
        ".tables\n"
        "SELECT 7 AS seven"  # no ';' before end of input: still run
    )
    proc = cli("--store", store_dir, "--shell", "python", "--format", "csv", stdin=script)
    assert proc.returncode == 2  # a failed statement in a script is an error
    assert proc.stdout.split("\n")[:2] == ["n", "3"]
    assert "objects" in proc.stdout and "seven\n7\n" in proc.stdout
    assert "nope" in proc.stderr
