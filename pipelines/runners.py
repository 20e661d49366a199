"""Which Beam runner an ETL run uses, and the options that make it correct there.

``--runner local`` (the default): Beam's in-process FnApiRunner, or whatever ``-- --runner=...``
names. ``--runner dask``: Beam's DaskRunner on a ``dask.distributed`` cluster, the one at
``--dask-address`` or, without one, a local cluster of ``--dask-workers`` processes started for
the run (pipelines/dask_cluster.py). What the DaskRunner needs from us (Beam 2.78):

- its full class path (``--runner=DaskRunner`` is not a known runner name);
- ``--dask_partition_size=1``: ``Reshuffle`` is a no-op there and ``Create`` puts up to 128
  elements in one partition, so without it every segment runs on one worker;
- no runner metrics (``DaskRunnerResult.metrics`` raises): the summary is read from the
  store and its ledger (pipelines/etl.py), never from Beam's counters;
- a consumer of a multi-output ParDo gets all its outputs, and only the graph's last leaf is
  computed: pipelines/stages.py filters by type and ends in one leaf;
- its result reports success when the client lost the scheduler (dask cancels every future,
  and a cancelled future is no error) and waits without end on a cluster with no workers:
  ``finish`` watches the cluster and raises ClusterLost (one line) for either.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Sequence

from pipelines.dask_cluster import ClusterLost

log = logging.getLogger("drivecast.etl")

DASK_RUNNER = "apache_beam.runners.dask.dask_runner.DaskRunner"


def dask_beam_args(address: str) -> list[str]:
    """The Beam options that run a pipeline on the dask scheduler at ``address``."""
    return [f"--runner={DASK_RUNNER}", f"--dask_client_address={address}",
            "--dask_partition_size=1"]  # fmt: skip


@contextlib.contextmanager
def beam_args_for(
    runner: str, beam_args: Sequence[str], address: str | None = None, workers: int = 2
) -> Iterator[list[str]]:
    """The Beam options of a run on ``runner`` (``local`` or ``dask``), with a local dask
    cluster started for the run, and stopped after it, when ``address`` is None."""
    if runner != "dask":
        yield list(beam_args)
        return
    from pipelines.dask_cluster import LocalCluster

    if address:  # checked by etl.check_runner before the run
        yield [*beam_args, *dask_beam_args(address)]
        return

    with LocalCluster(workers=workers) as cluster:
        log.info("a local dask cluster of %d workers at %s (logs in %s)", workers,
                 cluster.address, cluster.directory)  # fmt: skip
        yield [*beam_args, *dask_beam_args(cluster.address)]


CONNECT_TIMEOUT_S = 10  # a busy scheduler may take seconds to answer


def check_reachable(address: str) -> None:
    """ClusterError (one line) unless a dask scheduler answers at ``address``."""
    from distributed import Client

    from pipelines.dask_cluster import ClusterError

    try:
        with Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False) as client:
            n = len(client.scheduler_info(n_workers=-1)["workers"])
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"--dask-address {address}: no dask scheduler answers ({exc})") from exc
    if n == 0:
        raise ClusterError(f"--dask-address {address}: the scheduler has no workers")


# A run on dask watches its cluster while it waits (``finish``): a lost worker is logged and its
# tasks rerun on the others (the scheduler's doing); a lost scheduler, or a cluster left with no
# workers, ends the run with one line (ClusterLost) instead of a wait that never ends.
WATCH_INTERVAL_S = 1.0
SCHEDULER_TIMEOUT_S = 30  # a scheduler that does not answer for this long is lost
NO_WORKERS_TIMEOUT_S = 60  # workers may rejoin (a nanny, an autoscaler) within this


def finish(result) -> None:
    """Wait for a pipeline result; on dask, watch the cluster meanwhile (ClusterLost when the
    scheduler or every worker is lost) and close the client the result holds (it would
    otherwise try to reconnect to a stopped scheduler at exit)."""
    client = getattr(result, "client", None)
    if client is None:
        result.wait_until_finish()
        return
    lost = False
    try:
        watch(client, list(result.futures))
        result.wait_until_finish()  # raises a task's own error, as Beam's runner does
    except ClusterLost:
        lost = True
        raise
    finally:
        # Closing a client that lost its scheduler cancels its reconnect loop, which logs
        # "Failed to reconnect ..." and the cancellation's traceback: ClusterLost's one line
        # says it all.
        with _silenced("distributed.client") if lost else contextlib.nullcontext():
            client.close()


@contextlib.contextmanager
def _silenced(logger: str) -> Iterator[None]:
    """No record of ``logger`` while the block runs."""
    target = logging.getLogger(logger)

    def drop(_record: logging.LogRecord) -> bool:
        return False

    target.addFilter(drop)
    try:
        yield
    finally:
        target.removeFilter(drop)


def watch(client, futures: list) -> None:
    """Return once every future is done; log each worker that leaves meanwhile.

    Raises ClusterLost (one line naming what was lost) when the client loses the scheduler
    (dask cancels every future: a plain wait would then report success), when the scheduler
    does not answer for SCHEDULER_TIMEOUT_S, when no worker is left for NO_WORKERS_TIMEOUT_S,
    or when a task outlived ``distributed.scheduler.allowed-failures`` workers (KilledWorker).
    """
    from distributed import wait
    from distributed.client import CancelledError
    from distributed.scheduler import KilledWorker

    address = client.scheduler.address
    workers = _workers(client, address)
    lost: dict[str, str] = {}
    alone_since = None
    while True:
        try:
            wait(futures, timeout=WATCH_INTERVAL_S)
        except (TimeoutError, CancelledError):
            pass
        if any(f.cancelled() for f in futures) or client.status in ("closing", "closed"):
            raise ClusterLost(
                f"the dask scheduler {address} was lost mid-run (the client's connection "
                "closed); the segments finished before it are in the store: start a cluster "
                "and rerun the same command to finish it"
            )
        if all(f.done() for f in futures):
            break
        now = _workers(client, address)
        for addr in workers.keys() - now.keys():
            lost[addr] = workers[addr]
            log.warning("dask worker %s (%s) left the cluster mid-run: the scheduler reruns "
                        "its tasks on the workers left (%d)", workers[addr], addr,
                        len(now))  # fmt: skip
        workers = now
        alone_since = None if now else (alone_since or time.monotonic())
        if alone_since is not None and time.monotonic() - alone_since > NO_WORKERS_TIMEOUT_S:
            names = ", ".join(f"{n} ({a})" for a, n in sorted(lost.items())) or "unknown"
            raise ClusterLost(
                f"the dask scheduler {address} has had no workers for "
                f"{NO_WORKERS_TIMEOUT_S} s (lost: {names}); the segments finished before are "
                "in the store: start workers and rerun the same command to finish it"
            )
    for f in futures:
        exc = f.exception() if f.status == "error" else None
        if isinstance(exc, KilledWorker):
            worker = exc.last_worker
            name = getattr(worker, "name", None) or lost.get(worker.address, "")
            raise ClusterLost(
                f"dask worker {name} ({worker.address}) was lost mid-run, the last of "
                f"{exc.allowed_failures + 1} workers that died running one task; the segments "
                "finished before are in the store: rerun the same command to finish it"
            )


def _workers(client, address: str) -> dict[str, str]:
    """The scheduler's workers now, address -> name (ClusterLost if it does not answer)."""
    try:
        info = client.sync(
            client.scheduler.identity, n_workers=-1, callback_timeout=SCHEDULER_TIMEOUT_S
        )
    except (OSError, TimeoutError) as exc:
        raise ClusterLost(
            f"the dask scheduler {address} was lost mid-run (no answer: "
            f"{type(exc).__name__}: {exc}); the segments finished before it are in the store: "
            "start a cluster and rerun the same command to finish it"
        ) from exc
    return {addr: str(w.get("name", addr)) for addr, w in info["workers"].items()}
