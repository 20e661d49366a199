"""Faults of a real dask cluster mid-ETL: ``kill -9`` of one worker process, then of the
scheduler, each while `drivecast etl --runner dask` (a process of its own) is writing the store.

A lost worker costs only its tasks: the scheduler reruns them on the surviving worker and the
run completes. A lost scheduler ends the run with one line naming it (exit 1, no traceback)
instead of a success or a wait without end. Either way the store, rerun, equals an
uninterrupted run's: the ledger (pipelines/ledger.py) keeps what finished, nothing else counts.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from dask_cluster import store_digests

from drivecast.cli import main
from feature_store import store as fstore
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.dask_cluster import LocalCluster
from pipelines.synthetic.womd import no_images
from pipelines.synthetic.writer import write_world

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SEGMENTS = 8  # enough that the first segment done leaves most of the run to kill
NUMBERS = ["--cameras", "none", "--no-previews"]
RUN_TIMEOUT_S = 120  # a run that outlives this after the kill hangs


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """Eight segments of 40 frames in one tar, their camera images empty (numbers only)."""
    out = tmp_path_factory.mktemp("faults_world")
    write_world(out, tars=1, segments_per_tar=SEGMENTS, frames=40, seed=5, image_width=64,
                cameras="FRONT", splits=("training",), render=no_images)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def uninterrupted(world, tmp_path_factory) -> dict:
    """The digests of the in-process store of ``world``: what every rerun must equal."""
    store = tmp_path_factory.mktemp("faults_reference") / "store"
    cfg = ETLConfig(input=[str(world / "*.tar")], store=str(store), cameras="none",
                    previews=False)  # fmt: skip
    assert etl.run(cfg).complete
    return store_digests(str(store))


@pytest.fixture
def cluster(tmp_path, monkeypatch):
    """A scheduler and two worker processes importing this checkout; stopped after the test
    (whatever of it the test left alive)."""
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    with LocalCluster(workers=2, directory=str(tmp_path / "dask")) as c:
        yield c


def ledger_rows(store: Path) -> int:
    return len(fstore.table_files(str(store), "ledger")) if store.is_dir() else 0


def etl_killing(world: Path, store: Path, address: str, victim: subprocess.Popen):
    """`drivecast etl` on the cluster at ``address`` in a process of its own; ``victim`` is
    killed (-9) once the first segment's ledger row is written. (returncode, stderr, segments
    done when the victim was killed)."""
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", str(world / "*.tar"),
           "--store", str(store), *NUMBERS, "--runner", "dask",
           "--dask-address", address]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while ledger_rows(store) == 0 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    done = ledger_rows(store)
    try:
        _, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the ETL still waits {RUN_TIMEOUT_S} s after the kill")
    return proc.returncode, err, done


def error_lines(err: str) -> list[str]:
    """stderr less the ETL's progress lines (``[drivecast etl] ...``)."""
    return [line for line in err.splitlines() if not line.startswith("[drivecast etl]")]


def test_a_worker_killed_mid_run_costs_only_its_tasks(world, uninterrupted, tmp_path, cluster):
    store = tmp_path / "store"
    worker = cluster.processes[1]  # worker-0; processes[0] is the scheduler
    code, err, done = etl_killing(world, store, cluster.address, worker)
    assert 0 < done < SEGMENTS, f"killed with {done} of {SEGMENTS} segments done: not mid-run"
    # Completed on the surviving worker (the scheduler reran the lost worker's tasks).
    assert code == 0 and error_lines(err) == [], err
    assert store_digests(str(store)) == uninterrupted
    rerun = ["etl", "--input", str(world / "*.tar"), "--store", str(store), *NUMBERS,
             "--runner", "dask", "--dask-address", cluster.address]  # fmt: skip
    assert main(rerun) == 0  # nothing left to do, on the one worker left
    assert store_digests(str(store)) == uninterrupted


def test_a_scheduler_killed_mid_run_is_one_line_and_a_rerun_finishes(
    world, uninterrupted, tmp_path, cluster, capsys
):
    store = tmp_path / "store"
    scheduler = cluster.processes[0]
    started = time.monotonic()
    code, err, done = etl_killing(world, store, cluster.address, scheduler)
    assert 0 < done < SEGMENTS, f"killed with {done} of {SEGMENTS} segments done: not mid-run"
    assert time.monotonic() - started < RUN_TIMEOUT_S
    lines = error_lines(err)
    assert code == 1 and len(lines) == 1, err
    assert lines[0].startswith(f"drivecast etl: the dask scheduler {cluster.address} was lost")
    assert "rerun" in lines[0]
    cluster.stop()  # its workers end after their current segment; wait for them
    assert main(["etl", "--input", str(world / "*.tar"), "--store", str(store), *NUMBERS]) == 0
    assert store_digests(str(store)) == uninterrupted


def test_a_cluster_left_without_workers_is_one_line_not_a_wait_without_end(
    world, uninterrupted, tmp_path, monkeypatch, capsys
):
    from pipelines import runners

    monkeypatch.setattr(runners, "NO_WORKERS_TIMEOUT_S", 1)
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    store, outcome = tmp_path / "store", {}
    args = ["etl", "--input", str(world / "*.tar"), "--store", str(store), *NUMBERS]
    with LocalCluster(workers=1, directory=str(tmp_path / "dask")) as cluster:
        run = threading.Thread(target=lambda: outcome.update(code=main(
            [*args, "--runner", "dask", "--dask-address", cluster.address])))  # fmt: skip
        run.start()
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while ledger_rows(store) == 0 and run.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        worker = cluster.processes[1]
        worker.send_signal(signal.SIGKILL)
        worker.wait()
        done = ledger_rows(store)
        run.join(RUN_TIMEOUT_S)
        assert not run.is_alive(), f"the ETL still waits {RUN_TIMEOUT_S} s after the kill"
    assert 0 < done < SEGMENTS, f"killed with {done} of {SEGMENTS} segments done: not mid-run"
    lines = error_lines(capsys.readouterr().err)
    assert outcome["code"] == 1 and len(lines) == 1, lines
    assert "has had no workers for 1 s (lost: worker-0 (tcp://" in lines[0]
    assert main(args) == 0
    assert store_digests(str(store)) == uninterrupted
