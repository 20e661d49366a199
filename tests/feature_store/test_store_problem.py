"""Every verb that opens a store says what is wrong with it in the same words
(feature_store.fsio.store_problem): one line on stderr, exit 2."""

from __future__ import annotations

import signal

import pytest

from drivecast.cli import main
from feature_store.fsio import bucket_problem, store_problem

VERBS = {
    "sql": ["sql", "SELECT 1"],
    "dataset build": ["dataset", "build"],
    "dataset list": ["dataset", "list"],
    "train": ["train", "--quick"],
    "evaluate": ["evaluate"],
    "report": ["report"],
    "serve": ["serve", "--port", "0"],
    "visualize": ["visualize", "--segment", "s", "--out", "x.mp4"],
    "retrain": ["retrain", "--input", "none/*.tar", "--quick"],
    "simulate": ["simulate", "--model", "idm"],
}
MAKES_ITS_STORE = {"retrain"}  # a missing store is made by the cycle's ETL


def run(argv: list[str], capsys) -> tuple[int, str]:
    handler = signal.getsignal(signal.SIGTERM)  # retrain sets its own
    try:
        code = main(argv)
    finally:
        signal.signal(signal.SIGTERM, handler)
    return code, capsys.readouterr().err


CASES = [
    (verb, what)
    for verb in sorted(VERBS)
    for what in ("missing", "a file")
    if not (what == "missing" and verb in MAKES_ITS_STORE)
]


@pytest.mark.parametrize(("verb", "what"), CASES)
def test_every_verb_names_a_bad_store_in_the_same_words(verb, what, tmp_path, capsys):
    store = str(tmp_path / "store")
    if what == "a file":
        (tmp_path / "store").write_text("not a store")
    argv = [*VERBS[verb], "--store", store]
    if verb not in ("sql", "dataset build", "dataset list", "visualize"):
        argv += ["--models", str(tmp_path / "models")]
    code, err = run(argv, capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert store_problem(store) in err


def test_the_problems():
    assert store_problem("s3://bucket/store", local_only=True).startswith(
        "the store s3://bucket/store is on object storage"
    )
    # A verb that makes the store (etl) makes its prefix, never its bucket: here no server and
    # no credentials are named, so that is the line (it was None, then NoCredentialsError).
    made = store_problem("s3://bucket/store", create=True)
    assert made is not None and made == bucket_problem("s3://bucket/store")


def test_an_endpoint_that_does_not_answer_is_one_line(monkeypatch):
    """AWS_ENDPOINT_URL naming a port nobody listens on: the line says so (it was botocore's
    EndpointConnectionError, uncaught)."""
    import socket

    import s3fs

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "x",
           "AWS_SECRET_ACCESS_KEY": "x", "AWS_REGION": "us-east-1"}  # fmt: skip
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    s3fs.S3FileSystem.clear_instance_cache()
    try:
        line = bucket_problem("s3://bucket/store")
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
    assert line.startswith("cannot reach the object storage of s3://bucket") and "\n" not in line


@pytest.mark.slow  # gcsfs retries a refused connection 6 times, ~35 s of back-off per call
def test_a_gcs_emulator_that_does_not_answer_is_one_line_and_exit_2(monkeypatch, capsys):
    """STORAGE_EMULATOR_HOST naming a port nobody listens on: gcsfs retries, logging each
    failure with a traceback, and Google's credential search logs warnings; the verb still
    says it in one line, naming the variable to check."""
    from object_storage import forget_clients
    from s3_server import free_port

    monkeypatch.setenv("STORAGE_EMULATOR_HOST", f"http://127.0.0.1:{free_port()}")
    forget_clients()
    try:
        code = main(["sql", "SELECT 1", "--store", "gs://bucket/store"])
    finally:
        forget_clients()
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "cannot reach the object storage of gs://bucket" in err
    assert "check STORAGE_EMULATOR_HOST" in err


def test_a_table_holding_no_files_is_named(tmp_path):
    store = tmp_path / "st[or]e"  # glob characters are taken as they are
    (store / "frames" / "split=training").mkdir(parents=True)
    assert "holds no frames" in store_problem(str(store), "frames")
    (store / "frames" / "split=training" / "a.parquet").write_bytes(b"")
    assert store_problem(str(store), "frames") is None
    assert store_problem(f"file://{store}", "frames") is None
    assert store_problem(str(tmp_path / "nothing"), create=True) is None
