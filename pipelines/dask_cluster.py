"""A local ``dask.distributed`` cluster of processes: one scheduler and N workers.

The project starts it three ways, always with the real ``dask scheduler`` / ``dask worker``
programs of the running Python (so workers import this checkout, as ``PYTHONPATH`` says):

- ``drivecast etl --runner dask`` without ``--dask-address`` starts one for the run and stops it;
- ``make cluster`` (``python -m pipelines.dask_cluster up``) leaves one running, its address,
  process ids and logs under ``--dir``; ``make cluster-down`` (``down``) stops it;
- the tests' session fixture (tests/helpers/dask_cluster.py).

Workers run one thread each (a unit of the ETL is CPU-bound Python) without a nanny, so a
killed worker stays dead (the scheduler reschedules its tasks on the others). Their logs show
the ETL's progress lines (``DASK_LOGGING__DRIVECAST=info``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 5.0  # a worker's graceful shutdown, then SIGKILL
STATE_FILE = "cluster.json"


class ClusterError(RuntimeError):
    """The cluster could not be started (the message names the log to read)."""


class ClusterLost(RuntimeError):
    """A run lost its scheduler, or every worker, midway (the message names what was lost and
    says to rerun: the store keeps what finished before, pipelines/ledger.py)."""


def _dask(*args: str) -> list[str]:
    # The CLI modules of the running interpreter, not whatever ``dask`` is first on PATH.
    return [sys.executable, "-m", *args]


def worker_env() -> dict[str, str]:
    """The environment of the scheduler and workers: this one, with the ETL's log lines on."""
    env = dict(os.environ)
    env.setdefault("DASK_LOGGING__DRIVECAST", "info")
    return env


@dataclass
class LocalCluster:
    """A scheduler and ``workers`` worker processes on ``host``; logs under ``directory``."""

    workers: int = 2
    directory: str = ""
    host: str = "127.0.0.1"
    address: str = ""
    processes: list[subprocess.Popen] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"a cluster needs at least one worker, got {self.workers}")
        self.directory = self.directory or tempfile.mkdtemp(prefix="drivecast-dask-")
        os.makedirs(self.directory, exist_ok=True)

    @property
    def scheduler_file(self) -> str:
        return os.path.join(self.directory, "scheduler.json")

    def log(self, name: str) -> str:
        return os.path.join(self.directory, f"{name}.log")

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        with open(self.log(name), "ab") as out:
            proc = subprocess.Popen(
                args, stdout=out, stderr=subprocess.STDOUT, env=worker_env(),
                start_new_session=True,  # Ctrl-C of the caller is handled by stop()
            )  # fmt: skip
        self.processes.append(proc)
        return proc

    def start(self) -> LocalCluster:
        """Start the scheduler, then the workers; return once all workers are connected."""
        with contextlib.suppress(FileNotFoundError):
            os.remove(self.scheduler_file)
        self._spawn("scheduler", _dask(
            "distributed.cli.dask_scheduler", "--host", self.host, "--port", "0",
            "--dashboard-address", f"{self.host}:0", "--scheduler-file", self.scheduler_file,
        ))  # fmt: skip
        deadline = time.monotonic() + START_TIMEOUT_S
        while not os.path.exists(self.scheduler_file):
            self._check_alive("scheduler", deadline)
            time.sleep(0.1)
        time.sleep(0.1)  # the file is written in one go, but give it a moment to be closed
        self.address = json.loads(Path(self.scheduler_file).read_text())["address"]
        for i in range(self.workers):
            self._spawn(f"worker-{i}", _dask(
                "distributed.cli.dask_worker", "--scheduler-file", self.scheduler_file,
                "--nthreads", "1", "--no-nanny", "--name", f"worker-{i}",
                "--host", self.host, "--dashboard-address", f"{self.host}:0",
                "--local-directory", os.path.join(self.directory, f"worker-{i}"),
            ))  # fmt: skip
        self.wait_for_workers(self.workers, deadline)
        return self

    def _check_alive(self, name: str, deadline: float) -> None:
        dead = [p for p in self.processes if p.poll() is not None]
        if dead or time.monotonic() > deadline:
            self.stop()
            why = "exited" if dead else f"did not start in {START_TIMEOUT_S:.0f} s"
            raise ClusterError(f"the dask {name} {why}; see {self.log(name)}")

    def wait_for_workers(self, n: int, deadline: float | None = None) -> None:
        from distributed import Client

        deadline = deadline or time.monotonic() + START_TIMEOUT_S
        with Client(self.address, timeout=START_TIMEOUT_S) as client:
            while len(client.scheduler_info(n_workers=-1)["workers"]) < n:
                self._check_alive("workers", deadline)
                time.sleep(0.2)

    def worker_pids(self) -> list[int]:
        return [p.pid for p in self.processes[1:]]

    def stop(self) -> None:
        """Stop every process this object started (workers first), each by its own id."""
        for proc in reversed(self.processes):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.processes):
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.processes.clear()

    def __enter__(self) -> LocalCluster:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------ make cluster / cluster-down


def up(directory: str, workers: int) -> dict:
    """Start a cluster that outlives this process; its state in ``directory``/cluster.json."""
    state_path = os.path.join(directory, STATE_FILE)
    if os.path.exists(state_path):
        state = json.loads(Path(state_path).read_text())
        if all(_alive(pid) for pid in state["pids"]):
            return state
        down(directory)
    cluster = LocalCluster(workers=workers, directory=directory).start()
    state = {"address": cluster.address, "pids": [p.pid for p in cluster.processes]}
    Path(state_path).write_text(json.dumps(state))
    cluster.processes.clear()  # left running on purpose: ``down`` stops them by their ids
    return state


def down(directory: str) -> list[int]:
    """Stop the cluster ``up`` started in ``directory``; the process ids stopped."""
    state_path = os.path.join(directory, STATE_FILE)
    if not os.path.exists(state_path):
        return []
    pids = json.loads(Path(state_path).read_text())["pids"]
    stopped = []
    for pid in reversed(pids):  # workers first, the scheduler last
        if _alive(pid):
            os.kill(pid, signal.SIGTERM)
            stopped.append(pid)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    while any(_alive(p) for p in stopped) and time.monotonic() < deadline:
        time.sleep(0.1)
    for pid in stopped:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    # SIGKILL is delivered asynchronously: wait (briefly) until the killed are gone.
    deadline = time.monotonic() + STOP_TIMEOUT_S
    while any(_alive(p) for p in stopped) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.remove(state_path)
    return stopped


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (our own exited child) counts as gone.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.dask_cluster", description=__doc__)
    parser.add_argument("action", choices=["up", "down"])
    parser.add_argument("--dir", default="data/cluster", help="state and logs (data/cluster)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if args.action == "up":
        try:
            state = up(args.dir, args.workers)
        except (ClusterError, ValueError) as exc:
            print(f"dask cluster: {exc}", file=sys.stderr)
            return 2
        print(state["address"])
        print(
            f"dask cluster: {args.workers} workers, logs in {args.dir}/; run the ETL with "
            f"--runner dask --dask-address {state['address']}",
            file=sys.stderr,
        )
        return 0
    stopped = down(args.dir)
    print(f"dask cluster: stopped {len(stopped)} processes", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
