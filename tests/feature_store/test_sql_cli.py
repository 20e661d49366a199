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
from feature_store import catalog, store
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


def test_empty_store_queries_do_not_fail(tmp_path, capsys):
    rc, out, _ = sql(
        capsys, "SELECT count(*) AS n FROM ledger", "--store", str(tmp_path), "--format", "json"
    )
    assert rc == 0 and json.loads(out) == [{"n": 0}]


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": REPO, **(extra or {})}


def cli(
    *argv: str, stdin: str | None = None, env: dict | None = None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "drivecast.cli", "sql", *argv],
        input=stdin,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        env=_env(env),
    )


def test_subprocess_query_json(store_dir):
    proc = cli("SELECT count(*) AS n FROM objects", "--store", store_dir, "--format", "json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == [{"n": 3}]


def test_interactive_session_from_stdin(store_dir):
    proc = cli("--store", store_dir, stdin="SELECT 42 AS x;\n.quit\n")
    assert proc.returncode == 0, proc.stderr
    assert "42" in proc.stdout


def test_shell_multiline_dot_commands_errors_and_eof(store_dir, tmp_path):
    script = (
        "SELECT count(*)\n  AS n\nFROM objects;\n"
        "SELECT 'a;b' AS s; -- a ';' in a string or comment ends nothing\n"
        "SELECT nope;\n"
        ".tables\n"
        ".schema objects\n"
        ".mode csv\n"
        ".maxrows 2\n"
        ".bogus\n"
        "SELECT 7 AS seven"  # no ';' before end of input: still run
    )
    proc = cli("--store", store_dir, stdin=script, env={"XDG_CACHE_HOME": str(tmp_path)})
    assert proc.returncode == 2  # a failed statement in a script is an error
    out = proc.stdout
    assert out.splitlines()[2].split() == ["3"] and "(1 row)" in out
    assert "a;b" in out
    assert "objects  signals  images" in out and "columns" in out  # .tables
    assert "center_x_m" in out and "vehicle" in out  # .schema: columns with their frame
    assert out.endswith("seven\n7\n")  # .mode csv applied to the last statement
    assert "nope" in proc.stderr and "unknown command '.bogus'" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_statement_complete():
    from feature_store.sql_shell import statement_complete

    assert statement_complete("SELECT 1;")
    assert statement_complete("SELECT 1; -- done")
    assert not statement_complete("SELECT ';")
    assert not statement_complete("SELECT 1 /* ; */")
    assert statement_complete("SELECT 'it''s';")
    assert not statement_complete('SELECT "a;')


def test_interactive_session_on_a_terminal_keeps_history(store_dir, tmp_path):
    """Driven through a pty: prompts, a statement over two lines, history written on exit."""
    import pty
    import select

    history = tmp_path / "history"
    env = {
        **os.environ,
        "PYTHONPATH": REPO,
        "DRIVECAST_SQL_HISTORY": str(history),
        "XDG_CACHE_HOME": str(tmp_path),
        "TERM": "dumb",
    }
    pid, fd = pty.fork()
    if pid == 0:  # the child: the CLI on the pty
        os.chdir(REPO)
        os.execve(
            sys.executable, [sys.executable, "-m", "drivecast", "sql", "--store", store_dir], env
        )
    seen = b""

    def read_until(marker: bytes, timeout: float = 60) -> None:
        nonlocal seen
        import time

        end = time.monotonic() + timeout
        while marker not in seen and time.monotonic() < end:
            ready, _, _ = select.select([fd], [], [], 0.5)
            if ready:
                try:
                    seen += os.read(fd, 4096)
                except OSError:
                    break
        assert marker in seen, seen.decode(errors="replace")

    read_until(b"D ")
    os.write(fd, b"SELECT 40 + 2\r")
    read_until("· ".encode())
    os.write(fd, b"AS answer;\r")
    read_until(b"(1 row)")
    os.write(fd, b".quit\r")
    _, status = os.waitpid(pid, 0)
    os.close(fd)
    assert os.waitstatus_to_exitcode(status) == 0
    assert b"42" in seen and b"answer" in seen
    assert "AS answer;" in history.read_text()


# ------------------------------------------------------------------------- output limits


def test_table_output_caps_rows_and_says_so(store_dir, capsys):
    rc, out, _ = sql(capsys, "SELECT range AS i FROM range(1592)", "--store", store_dir)
    lines = out.splitlines()
    assert rc == 0 and len(lines) == 2 + 40 + 1
    assert lines[-1] == "(1,592 rows, 40 shown; --max-rows N for more)"
    rc, out, _ = sql(
        capsys, "SELECT range AS i FROM range(50)", "--store", store_dir, "--max-rows", "0"
    )
    assert out.splitlines()[-2].split() == ["49"] and out.splitlines()[-1] == "(50 rows)"
    rc, out, _ = sql(
        capsys, "SELECT range FROM range(1592)", "--store", store_dir, "--format", "csv"
    )
    assert len(out.splitlines()) == 1593  # csv and json are never capped


def test_long_values_are_cut_only_with_a_note(store_dir, capsys):
    query = "SELECT repeat('x', 100) AS long, 'short' AS s"
    rc, out, _ = sql(capsys, query, "--store", store_dir)
    row = out.splitlines()[2]
    assert "x" * 71 + "…" in row and "x" * 72 not in row
    assert out.splitlines()[-1] == "(1 row; values cut at 72 characters (…), --max-width N)"
    rc, out, _ = sql(capsys, query, "--store", store_dir, "--max-width", "0")
    assert "x" * 100 in out and "cut" not in out


# -------------------------------------------------------------------------- bad stores


def test_missing_store_is_an_error_naming_it_and_how_to_make_it(tmp_path, capsys):
    missing = str(tmp_path / "no-store")
    rc, out, err = sql(capsys, "SELECT count(*) FROM frames", "--store", missing)
    assert rc == 2 and out == ""
    assert missing in err and "make etl" in err and "drivecast etl" in err
    assert len(err.strip().splitlines()) == 1


def test_a_store_holding_no_tables_answers_with_a_note_saying_so(tmp_path, capsys):
    """An empty folder (e.g. left by an ETL that failed before any segment) answers its
    queries, but never silently: a count of 0 is not mistaken for an empty dataset."""
    rc, out, err = sql(capsys, "SELECT count(*) AS n FROM frames", "--store", str(tmp_path))
    assert rc == 0 and "0" in out
    assert str(tmp_path) in err and "no tables" in err and "drivecast etl" in err
    assert len(err.strip().splitlines()) == 1


def test_a_store_with_tables_gets_no_empty_store_note(store_dir, capsys):
    rc, _, err = sql(capsys, "SELECT count(*) FROM frames", "--store", store_dir)
    assert rc == 0 and err == ""


def test_store_naming_a_file_is_one_line(tmp_path, capsys):
    path = tmp_path / "file.txt"
    path.write_text("not a store")
    rc, out, err = sql(capsys, "SELECT 1", "--store", str(path))
    assert (
        rc == 2
        and out == ""
        and err.strip() == f"drivecast sql: --store {str(path)!r} is a file, not a store folder"
    )


# ---------------------------------------------------------------- nothing writes the store


@pytest.fixture
def writable_store(tmp_path) -> str:
    root = str(tmp_path / "store")
    store.write_table(root, OBJECTS, "s1", example_rows(OBJECTS, 3, segment="s1", split="training"))
    return root


def _snapshot(root: str) -> dict[str, bytes]:
    out = {}
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, root)] = f.read()
    return out


@pytest.mark.parametrize(
    "statement",
    [
        "COPY (SELECT * FROM objects) TO '{store}/objects/split=training/x.parquet'",
        "COPY (SELECT * FROM objects LIMIT 1) TO '{store}/objects' "
        "(FORMAT parquet, PARTITION_BY (split), OVERWRITE)",
        "COPY objects TO '{store}/objects/split=training/s1.parquet' (FORMAT parquet)",
        "COPY (SELECT 1 AS a) TO '{link}/objects/y.parquet'",  # through a symlink
        "COPY (SELECT 1 AS a) TO '{store}/../store/z.csv'",
        "COPY (SELECT 1 AS a) TO '{parent}' (FORMAT parquet, PARTITION_BY (a), OVERWRITE)",
        "COPY (SELECT 1 AS a) TO 'file://{store}/f.csv'",
        "COPY (SELECT 1 AS a) TO $${store}/d.csv$$",
        "COPY (SELECT 1 AS a, 2 AS b) TO '{parent}/out' "
        "(FORMAT csv, PARTITION_BY (a), FILENAME_PATTERN '../../store/x_{{i}}')",
        "COPY (SELECT 1 AS a) TO '{parent}/out2' (FORMAT csv, PER_THREAD_OUTPUT, "
        "FILE_EXTENSION '/../../store/y')",
        "ATTACH '{store}/x.duckdb' AS w",
        "EXPORT DATABASE '{store}/export'",
        "EXPLAIN ANALYZE COPY (SELECT 1) TO '{store}/e.csv'",
        "PREPARE p AS COPY (SELECT 1) TO '{store}/p.csv'",
        "SELECT 1; COPY (SELECT 1) TO '{store}/second.csv'",
    ],
)
def test_statements_writing_into_the_store_are_refused(writable_store, tmp_path, capsys, statement):
    link = tmp_path / "link"
    link.symlink_to(writable_store)
    before = _snapshot(writable_store)
    sql_text = statement.format(store=writable_store, link=link, parent=tmp_path)
    rc, out, err = sql(capsys, sql_text, "--store", writable_store)
    assert rc == 2
    assert err.startswith("refused:") and len(err.strip().splitlines()) == 1
    assert _snapshot(writable_store) == before
    assert catalog.query(writable_store, "SELECT count(*) AS n FROM objects").to_pylist() == [
        {"n": 3}
    ]


def test_settings_that_name_paths_are_locked(writable_store, capsys):
    for setting in ("temp_directory", "home_directory", "secret_directory", "profiling_output"):
        rc, _, err = sql(capsys, f"SET {setting} = '{writable_store}'", "--store", writable_store)
        assert rc == 2 and "locked" in err, setting
    rc, out, err = sql(
        capsys, "SET threads = 1; SELECT current_setting('threads') AS t", "--store", writable_store
    )
    assert rc == 0 and out.splitlines()[2].strip() == "1", err


def test_import_database_is_refused(writable_store, capsys):
    rc, _, err = sql(capsys, "PRAGMA import_database('/tmp')", "--store", writable_store)
    assert rc == 2 and err.startswith("refused: import_database")


def test_local_cli_may_still_export_outside_the_store_and_read_files(
    writable_store, tmp_path, capsys
):
    out_csv = tmp_path / "out" / "objects.csv"
    out_csv.parent.mkdir()
    other = tmp_path / "note.txt"
    other.write_text("hello")
    rc, _, err = sql(
        capsys, f"COPY (SELECT object_id FROM objects) TO '{out_csv}'", "--store", writable_store
    )
    assert rc == 0, err
    assert out_csv.read_text().splitlines() == [
        "object_id",
        "object_id-0",
        "object_id-1",
        "object_id-2",
    ]
    rc, out, _ = sql(capsys, f"SELECT content FROM read_text('{other}')", "--store", writable_store)
    assert rc == 0 and "hello" in out
    db = tmp_path / "scratch.duckdb"
    rc, _, err = sql(
        capsys,
        f"ATTACH '{db}' AS s; CREATE TABLE s.t AS SELECT * FROM objects",
        "--store",
        writable_store,
    )
    assert rc == 0 and db.exists(), err


# -------------------------------------------------------------------------------- speed


@pytest.mark.slow
def test_a_query_imports_no_beam_torch_pandas_or_pyarrow(store_dir, tmp_path):
    code = (
        "import sys\n"
        "from drivecast.cli import main\n"
        f"rc = main(['sql', 'SELECT count(*) FROM objects', '--store', {store_dir!r}])\n"
        "heavy = {'apache_beam', 'torch', 'pandas', 'pyarrow', 'numpy'}\n"
        "print(sorted(heavy & {m.split('.')[0] for m in sys.modules}), rc)\n"
    )
    for _ in range(2):  # the first run builds the views' cache, the second uses it
        proc = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
            env=_env({"XDG_CACHE_HOME": str(tmp_path)}),
        )
        assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "[] 0"


@pytest.mark.slow
def test_version_and_closed_pipe(store_dir, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "drivecast", "--version"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
        env=_env(),
    )
    assert proc.returncode == 0 and proc.stdout.startswith("drivecast ")
    # More output than a pipe holds, to a reader that stops after one line; the write after
    # the reader has gone raises (one large write just ends short).
    cmd = (
        f"{sys.executable} -m drivecast sql 'SELECT * FROM range(300000); SELECT 1 AS one' "
        f"--format csv --store {store_dir} | head -1"
    )
    proc = subprocess.run(
        ["bash", "-o", "pipefail", "-c", cmd],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        env=_env(),
    )
    assert proc.stdout == "range\n"
    assert proc.stderr == ""
    assert proc.returncode == 141  # as for `cat` ended by SIGPIPE


def test_unexpected_errors_are_one_line_unless_debug(store_dir, capsys, monkeypatch):
    from feature_store import sql_cli

    def boom(args):
        raise RuntimeError("something broke")

    monkeypatch.setattr(sql_cli, "run", boom)
    assert main(["sql", "SELECT 1", "--store", store_dir]) == 1
    err = capsys.readouterr().err
    assert err.strip() == (
        "drivecast sql: RuntimeError: something broke (drivecast --debug ... shows the traceback)"
    )
    with pytest.raises(RuntimeError):
        main(["--debug", "sql", "SELECT 1", "--store", store_dir])
