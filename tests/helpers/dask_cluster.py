"""A real dask.distributed cluster for the tests: a scheduler and two worker processes on
loopback (pipelines/dask_cluster.py), and a digest of a store's tables to compare runs."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

from pipelines.dask_cluster import LocalCluster

# Ledger columns that say when, not what: two runs of the same input differ there.
WHEN_COLUMNS = {"ledger": ("finished_at",)}


def store_digests(store: str) -> dict[str, tuple[int, str]]:
    """Each table's (row count, sha256 of its rows sorted) as the store's views show them.

    Every column of every table of schema.py except those of ``WHEN_COLUMNS``, so two stores
    with the same content (whatever wrote them, in whatever order) compare equal.
    """
    from feature_store import catalog, views

    out = {}
    with catalog.connect(store) as con:
        for table in views.tables():
            cols = [c for c in table.names if c not in WHEN_COLUMNS.get(table.name, ())]
            rows = con.execute(f"SELECT {', '.join(cols)} FROM {table.name}").fetchall()
            lines = sorted(repr(r) for r in rows)
            out[table.name] = (len(rows), hashlib.sha256("\n".join(lines).encode()).hexdigest())
    return out


def two_workers(tmp_path_factory) -> Iterator[LocalCluster]:
    """A scheduler and two single-thread workers, each its own process (a fixture's body)."""
    cluster = LocalCluster(workers=2, directory=str(tmp_path_factory.mktemp("dask")))
    with cluster:
        yield cluster
