"""The ETL on a real dask.distributed cluster (a scheduler and two worker processes).

Beam's DaskRunner hands every consumer of a multi-output ParDo all its outputs, computes only
the graph's last leaf, has no metrics, and puts up to 128 elements in one partition: the
store must still equal the in-process run's, with both workers doing units.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from dask_cluster import store_digests, two_workers

from drivecast.cli import main
from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.dask_cluster import LocalCluster

pytestmark = pytest.mark.slow

EMBED = dict(cameras="FRONT", embedding_model="resnet18", weights="random", batch_size=8)
NUMBERS = dict(cameras="none", previews=False)


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    yield from two_workers(tmp_path_factory)


def run(world: Path, store: Path, **kw) -> etl.RunSummary:
    cfg = ETLConfig(input=[str(world / "*.tar")], store=str(store), **kw)
    return etl.run(cfg)


def segments_by_worker(cluster: LocalCluster) -> dict[str, set[str]]:
    """The segments each worker's log says it processed (the ETL's progress lines)."""
    out = {}
    for i in range(cluster.workers):
        text = Path(cluster.log(f"worker-{i}")).read_text()
        out[f"worker-{i}"] = set(re.findall(r"segment (\S+): (?:ok|partial|failed)", text))
    return out


@pytest.fixture(scope="module")
def in_process(tiny_world, tmp_path_factory):
    """The in-process (FnApiRunner) store of the tiny world, with FRONT embeddings."""
    store = tmp_path_factory.mktemp("inproc") / "store"
    run(tiny_world, store, **EMBED)
    return store


def test_dask_store_equals_in_process_with_embeddings(
    tiny_world, tmp_path, in_process, dask_cluster
):
    before = segments_by_worker(dask_cluster)
    store = tmp_path / "store"
    summary = run(tiny_world, store, runner="dask", dask_address=dask_cluster.address, **EMBED)
    assert summary.complete and len(summary.processed) == 4
    assert summary.frames == 48 and summary.embedded == 48  # from the store, not metrics
    digests = store_digests(str(store))
    assert digests == store_digests(str(in_process))
    assert digests["embeddings"][0] == 48 and digests["images"][0] == 48
    after = segments_by_worker(dask_cluster)
    did = {w: after[w] - before[w] for w in after}
    assert all(did.values()), f"a worker did no segment: {did}"
    assert set().union(*did.values()) == {r["segment"] for r in summary.processed}


def test_numbers_only_on_dask_equals_in_process(tiny_world, tmp_path, dask_cluster):
    local, remote = tmp_path / "local", tmp_path / "dask"
    run(tiny_world, local, **NUMBERS)
    code = main(["etl", "--input", str(tiny_world / "*.tar"), "--store", str(remote),
                 "--cameras", "none", "--no-previews", "--runner", "dask",
                 "--dask-address", dask_cluster.address])  # fmt: skip
    assert code == 0
    assert store_digests(str(remote)) == store_digests(str(local))
    with connect(str(remote)) as con:
        assert con.execute("SELECT count(*) FROM frames").fetchone()[0] == 48


def test_a_bad_file_on_dask_costs_only_itself(tiny_world, tmp_path, inputs, dask_cluster):
    world = tmp_path / "in"
    world.mkdir()
    (tar,) = tiny_world.glob("training_*.tar")
    (name, data), good = inputs.members(tar)
    records = inputs.records(data)
    inputs.tar(world / tar.name, {name: inputs.encode(records[:5]) + b"\x00" * 7, good[0]: good[1]})
    (world / "validation_0000.tar").write_bytes(b"not a tar at all")
    summary = run(world, tmp_path / "store", runner="dask",
                  dask_address=dask_cluster.address, **NUMBERS)  # fmt: skip
    assert summary.complete
    with connect(str(tmp_path / "store")) as con:
        frames = dict(con.execute("SELECT segment, count(*) FROM frames GROUP BY 1").fetchall())
        letters = con.execute("SELECT source, record_index FROM dead_letters").fetchall()
    assert sorted(frames.values()) == [5, 12]  # the cut segment keeps its 5 good frames
    assert any(s.endswith(name) and i == 5 for s, i in letters)
    assert any(s.endswith("validation_0000.tar") and i == -1 for s, i in letters)


def test_no_scheduler_at_the_address_is_one_line(tiny_world, tmp_path, capsys, monkeypatch):
    from pipelines import runners

    monkeypatch.setattr(runners, "CONNECT_TIMEOUT_S", 2)
    code = main(["etl", "--input", str(tiny_world / "*.tar"), "--store", str(tmp_path / "s"),
                 "--cameras", "none", "--runner", "dask",
                 "--dask-address", "tcp://127.0.0.1:9"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no dask scheduler answers" in err[0]
    assert not (tmp_path / "s").exists()  # refused before the store is touched


def test_runner_dask_beside_a_beam_runner_is_refused(tiny_world, tmp_path, capsys):
    code = main(["etl", "--input", str(tiny_world / "*.tar"), "--store", str(tmp_path / "s"),
                 "--runner", "dask", "--", "--runner=FnApiRunner"])  # fmt: skip
    assert code == 2 and "give one runner" in capsys.readouterr().err


def test_make_cluster_starts_a_cluster_that_cluster_down_stops(tmp_path):
    from pipelines import dask_cluster, runners

    state = dask_cluster.up(str(tmp_path), workers=1)
    try:
        runners.check_reachable(state["address"])  # a scheduler with a worker answers
        assert dask_cluster.up(str(tmp_path), workers=1) == state  # a second up reuses it
    finally:
        stopped = dask_cluster.down(str(tmp_path))
    assert sorted(stopped) == sorted(state["pids"])
    assert not any(dask_cluster._alive(pid) for pid in stopped)
    assert dask_cluster.down(str(tmp_path)) == []


def test_without_an_address_the_run_starts_and_stops_its_own_cluster(tiny_world, tmp_path):
    from pipelines import dask_cluster

    started = []
    original = dask_cluster.LocalCluster.start

    def start(self):
        started.append(original(self))
        return started[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dask_cluster.LocalCluster, "start", start)
        local, remote = tmp_path / "local", tmp_path / "dask"
        run(tiny_world, local, **NUMBERS)
        summary = run(tiny_world, remote, runner="dask", dask_workers=2, **NUMBERS)
    assert summary.complete and store_digests(str(remote)) == store_digests(str(local))
    (cluster,) = started
    assert cluster.workers == 2 and not cluster.processes  # stopped after the run
    assert any(segments_by_worker(cluster).values())  # its workers did the segments


def test_womd_shards_on_dask_equal_in_process(tmp_path, dask_cluster):
    """A motion shard is one unit there too (a ShardWork pickled to a worker), one file per
    table per shard, and the store equals the in-process run's."""
    from pipelines.synthetic.writer import write_world

    world = tmp_path / "womd"
    write_world(world, layout="womd", tars=2, segments_per_tar=2, frames=30, seed=3,
                image_width=64, cameras="FRONT")  # fmt: skip
    shards = sorted(str(p) for p in world.glob("*.tfrecord-*"))
    before = segments_by_worker(dask_cluster)
    stores = {}
    for leg, kw in (("local", {}), ("dask", {"runner": "dask",
                                             "dask_address": dask_cluster.address})):  # fmt: skip
        stores[leg] = str(tmp_path / leg)
        cfg = ETLConfig(input=shards, store=stores[leg], followers="all", **NUMBERS, **kw)
        summary = etl.run(cfg)
        assert summary.complete and len(summary.processed) > len(shards) * 2
    assert store_digests(stores["dask"]) == store_digests(stores["local"])
    with connect(stores["dask"]) as con:
        files = con.execute(
            "SELECT count(DISTINCT filename) FROM read_parquet("
            f"'{stores['dask']}/frames/*/*.parquet', filename = true)"
        ).fetchone()
    assert files == (len(shards),)
    after = segments_by_worker(dask_cluster)
    did = set().union(*(after[w] - before[w] for w in after))
    assert did == {r["segment"] for r in summary.processed}
