"""The store on object storage: every command on ``s3://`` against a real local S3 server
(``moto_server``) and on ``gs://`` against a local GCS emulator (``gcp-storage-emulator``), from
the same code, each server its own process on a loopback port (the standard variables point at
it: tests/helpers/object_storage.py).

ETL → sql → dataset build → train (predictions) on ``s3://bucket/store`` (``gs://``) give what
they give on a local folder; a killed ETL resumes without duplicates; the lock is a lease
object; no query writes into the store.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from dask_cluster import store_digests
from object_storage import BACKENDS, bucket_server, needs_the_refusal

from drivecast.cli import main
from feature_store import fsio
from feature_store import store as fstore
from feature_store.datasets import build_dataset, list_datasets
from feature_store.recipes import DATASET_SPLITS
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world

pytestmark = pytest.mark.slow

WORLD = dict(tars=1, segments_per_tar=2, frames=40, seed=5, image_width=64, cameras="FRONT")
EMBED = dict(cameras="FRONT", embedding_model="resnet18", weights="random", batch_size=8)


@pytest.fixture(scope="module", params=BACKENDS)
def server(request, tmp_path_factory):
    log = str(tmp_path_factory.mktemp(request.param) / "server.log")
    yield from bucket_server(request.param, log)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Four segments of 40 frames (windows of 10 → 5 fit) and a file that is not a tar."""
    out = tmp_path_factory.mktemp("s3world")
    write_world(out, **WORLD)
    (out / "training_0009.tar").write_bytes(b"not a tar")
    return out


def etl_config(world, store, **kw) -> ETLConfig:
    return ETLConfig(input=[str(world / "*.tar")], store=str(store), **kw)


def etl_numbers(world, store) -> str:
    summary = etl.run(etl_config(world, store, cameras="none"))
    assert summary.complete and len(summary.processed) == 4
    return store


@pytest.fixture(scope="module")
def stores(world, server, tmp_path_factory):
    """The same ETL (numbers and previews) into a local folder and into a bucket; a local one
    per backend, since training writes predictions into both."""
    local = str(tmp_path_factory.mktemp("local") / "store")
    return etl_numbers(world, local), etl_numbers(world, server.bucket() + "/stores/one")


def test_etl_there_writes_what_it_writes_locally(stores, world):
    local, remote = stores
    digests = store_digests(remote)
    assert digests == store_digests(local)
    assert digests["frames"][0] == 160 and digests["dead_letters"][0] == 1  # the non-tar
    assert not [p for p in fsio.find(remote) if fstore.TMP_MARK in p or p.endswith(fstore.LEASE)]
    again = etl.run(etl_config(world, remote, cameras="none"))
    assert again.plan.nothing_to_do  # the ledger in the bucket says it is all done


def test_sql_there_answers_as_on_a_local_store(stores, capsys):
    query = "SELECT segment, count(*) AS n, round(sum(speed_long_mps), 6) AS v FROM frames " \
            "GROUP BY 1 ORDER BY 1"  # fmt: skip
    answers = []
    for store in stores:
        assert main(["sql", "--store", store, "--format", "json", query]) == 0
        answers.append(capsys.readouterr().out)
    assert answers[0] == answers[1] and answers[0].count("segment") == 4


def test_no_query_writes_into_the_bucket_store(stores, capsys):
    _, remote = stores
    before = fsio.find(remote)
    target = f"{remote}/frames/split=training/evil.parquet"
    code = main(["sql", "--store", remote, f"COPY (SELECT 1 AS a) TO '{target}'"])
    assert code != 0 and "refused" in capsys.readouterr().err.lower()
    assert fsio.find(remote) == before


def test_dataset_train_and_serve_there(stores, tmp_path):
    local, remote = stores
    built = [build_dataset(store, "corrected") for store in stores]
    for split in DATASET_SPLITS:
        for a, b in zip(built[0].numpy(split), built[1].numpy(split), strict=True):
            np.testing.assert_array_equal(a, b)
    assert built[0].counts == built[1].counts and built[0].counts["test"] > 0
    assert built[1].path.startswith(remote + "/datasets/")
    assert [d.dataset_id for d in list_datasets(remote)] == [built[1].dataset_id]
    for i, store in enumerate(stores):
        assert (
            main(
                [
                    "train",
                    "--store",
                    store,
                    "--model",
                    "persist,lstm_12",
                    "--quick",
                    "--models-dir",
                    str(tmp_path / f"models{i}"),
                    "--threads",
                    "1",
                ]
            )
            == 0
        )
    query = "SELECT model, version, segment, timestamp_micros, horizon, target, " \
            "round(predicted, 5), round(actual, 5) FROM predictions ORDER BY ALL"  # fmt: skip
    from feature_store.catalog import query as sql

    rows = [sql(store, query).to_pylist() for store in stores]
    assert rows[0] == rows[1] and {r["model"] for r in rows[1]} == {"persist", "lstm_12"}
    assert fsio.glob(f"{remote}/predictions/**/*.parquet")
    serve_from_the_bucket(remote, str(tmp_path / "models1"))


def serve_from_the_bucket(store: str, models: str) -> None:
    """A real uvicorn server on the bucket's store: models load, pages read the store's ledger and
    predictions there; SQL over HTTP (DuckDB's sandbox) is refused in one line."""
    import httpx
    from serving_server import running

    from serving.settings import Settings

    with running(Settings(store=store, models_dir=models, models=("lstm_12",))) as url:
        assert httpx.get(f"{url}/readyz", timeout=60).status_code == 200
        page = httpx.get(f"{url}/", timeout=60)
        assert page.status_code == 200 and "lstm_12" in page.text
        refused = httpx.get(f"{url}/sql", params={"q": "SELECT 1", "format": "json"}, timeout=60)
        assert refused.status_code == 400 and "needs a local store" in refused.text


def embedded(world, store) -> ETLConfig:
    """The training tar's two segments with FRONT embeddings (half the world: embedding is
    the slow part)."""
    return ETLConfig(input=[str(world / "training_0000.tar")], store=str(store), **EMBED)


@pytest.fixture(scope="module")
def embedded_local(world, tmp_path_factory):
    store = str(tmp_path_factory.mktemp("emb") / "store")
    assert etl.run(embedded(world, store)).complete
    return store


def test_killed_etl_there_resumes_to_the_uninterrupted_store(world, server, embedded_local):
    remote = server.bucket() + "/killed"
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", str(world / "training_0000.tar"),
           "--store", remote, "--cameras", "FRONT", "--embedding-model", "resnet18",
           "--weights", "random", "--batch-size", "8"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        # The first ledger row: its segment's embedded previews are still to be written.
        if fsio.glob(f"{remote}/ledger/*.parquet"):
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert fsio.exists(f"{remote}/{fstore.LEASE}")  # a killed writer's lease stays ...
    cfg = embedded(world, remote)
    assert len(etl.plan(cfg).done) < 2, "the run finished before it could be killed"
    summary = etl.run(cfg)  # ... and is taken over: its process is gone
    assert summary.complete
    assert store_digests(remote) == store_digests(embedded_local)
    assert not fsio.exists(f"{remote}/{fstore.LEASE}")


def test_the_lock_there_is_a_lease_object(server, request):
    store = server.bucket() + "/locked"
    needs_the_refusal(store, request)  # a second lease is refused by its exclusive create
    lease = f"{store}/{fstore.LEASE}"
    with fstore.store_lock(store):
        assert json.loads(fsio.read_bytes(lease))["pid"] == os.getpid()
        with pytest.raises(fstore.StoreBusy, match="another drivecast etl"):
            with fstore.store_lock(store):
                pass
    assert not fsio.exists(lease)
    other = {"host": "elsewhere-" + socket.gethostname(), "pid": 1, "since": 0}
    fsio.write_bytes(lease, json.dumps(other).encode())
    with pytest.raises(fstore.StoreBusy, match="delete it if none runs"):
        with fstore.store_lock(store):
            pass
    assert json.loads(fsio.read_bytes(lease)) == other  # another host's lease is left alone


def test_retraining_runs_rows_there_read_back_and_answer_sql(server, capsys):
    from retraining.runs import Run, new_run_id, read_runs, write_run

    store = server.bucket() + "/stores/runs"
    first = Run(new_run_id(), "manual", "2026-12-16T00:00:00+00:00", "{}", "test")
    first.finish("skipped")
    second = Run(
        new_run_id(),
        "schedule",
        "2026-12-16T03:00:00+00:00",
        "{}",
        "test",
        decision="rejected",
        reason="within noise",
        metrics={"lstm_12": {"mae": 0.2}},
    )
    for run in (first, second):
        write_run(store, run)
    second.finish("ok")
    write_run(store, second)  # replaces its own row, as a cycle does at its end
    back = read_runs(store)
    assert [(r.run_id, r.status, r.metrics) for r in back] == sorted([
        (first.run_id, "skipped", {}), (second.run_id, "ok", {"lstm_12": {"mae": 0.2}})
    ])  # fmt: skip
    assert not [p for p in fsio.find(store) if fstore.TMP_MARK in p or p.endswith(fstore.LEASE)]
    query = "SELECT trigger, status, decision FROM runs ORDER BY trigger"
    assert main(["sql", "--store", store, "--format", "csv", query]) == 0
    assert capsys.readouterr().out.split() == [
        "trigger,status,decision", "manual,skipped,", "schedule,ok,rejected"
    ]  # fmt: skip


def test_womd_shards_there_are_one_file_per_table_and_resume(server, tmp_path):
    """A motion shard on object storage is one object per table and one ledger object of a
    row per segment, uploaded together (no rename there); a shard whose ledger object is
    missing (the run killed before its last upload) is done again, alone, to the uninterrupted
    store."""
    write_world(tmp_path / "womd", splits=("training",), layout="womd", **{**WORLD, "tars": 2})
    shards = sorted(str(p) for p in (tmp_path / "womd").glob("training.tfrecord-*"))
    local, remote = str(tmp_path / "local"), server.bucket() + "/womd"

    def run(store):
        cfg = ETLConfig(input=shards, store=store, cameras="none", previews=False,
                        followers="all")  # fmt: skip
        return etl.run(cfg)

    for store in (local, remote):
        assert run(store).complete
    assert store_digests(remote) == store_digests(local)
    names = sorted(p.rsplit("/", 1)[-1] for p in fstore.table_files(remote, "frames"))
    assert names == [os.path.basename(s) + ".parquet" for s in shards]
    assert len(fstore.table_files(remote, "ledger")) == 2
    assert len(fstore.read_ledger(remote)) > 4  # the scenarios and their followers
    fsio.remove(fstore.ledger_file(remote, os.path.basename(shards[0])))
    summary = run(remote)
    assert {r["source"] for r in summary.processed} == {shards[0]}
    assert store_digests(remote) == store_digests(local)
    assert run(remote).plan.nothing_to_do
