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
  computed: pipelines/stages.py filters by type and ends in one leaf.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence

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


def finish(result) -> None:
    """Wait for a pipeline result; close the dask client a DaskRunner result holds (it would
    otherwise try to reconnect to a stopped scheduler at exit)."""
    try:
        result.wait_until_finish()
    finally:
        client = getattr(result, "client", None)
        if client is not None:
            client.close()
