"""A motion shard is one unit of work and one file per table (pipelines/ledger.py,
``commit_shard``), while identity, the ledger, dead letters and resume stay per segment.

Four synthetic shards of three scenarios (two training, two validation), run with
``--followers all`` so each shard holds scenario and follower segments: the layout (one file
per table per shard, one ledger file of a row per segment), a rerun that does nothing, a
corrected shard that rewrites only itself, a scenario that moves to another shard, a store
written one file per segment taken over, the states a kill leaves (cut at each commit step,
and a real ``kill -9``), a shard the environment fails (left wholly pending), and the views
and datasets that see every segment.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivecast.cli import main
from feature_store import schema
from feature_store import store as fstore
from feature_store.datasets import build_dataset
from pipelines.config import ETLConfig
from pipelines.plan import plan
from pipelines.segment_stage import process_segment
from pipelines.synthetic.writer import write_world
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from tests.pipelines.conftest import store_files, store_snapshot
from tests.pipelines.test_womd import rows, shard_records, write_records
from tests.pipelines.test_womd_followers import run

ROOT = Path(__file__).resolve().parents[2]
TABLES = (schema.FRAMES, schema.OBJECTS, schema.SIGNALS)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    splits = ("training", "validation")
    write_world(out, splits=splits, layout="womd", tars=2, segments_per_tar=3, frames=40,
                seed=21, image_width=64, cameras="FRONT")  # fmt: skip
    return out


@pytest.fixture(scope="module")
def shards(world) -> list[Path]:
    found = sorted(world.glob("*.tfrecord-*"))
    assert len(found) == 4
    return found


@pytest.fixture(scope="module")
def store(shards, tmp_path_factory) -> Path:
    """An uninterrupted ``--followers all`` run over the four shards."""
    out = tmp_path_factory.mktemp("shards_store") / "store"
    assert run(shards, out, followers="all").complete
    return out


def _copy(shards, folder: Path) -> list[Path]:
    folder.mkdir(parents=True)
    out = []
    for s in shards:
        out.append(folder / s.name)
        shutil.copy2(s, out[-1])
    return out


def _segments_of(store: Path, shard: Path) -> set[str]:
    sql = f"SELECT segment FROM ledger WHERE source LIKE '%{shard.name}'"
    return {seg for (seg,) in rows(store, sql)}


def _split(shard: Path) -> str:
    return shard.name.split(".", 1)[0]


def test_one_file_per_table_per_shard_and_a_ledger_row_per_segment(shards, store):
    ledger = fstore.read_ledger(str(store))
    assert len(ledger) > 4 * 3 + 10, "the world has too few followers to say much"
    for table in TABLES:
        want = sorted(
            str(store / table.name / f"split={_split(s)}" / f"{s.name}.parquet") for s in shards
        )
        assert fstore.table_files(str(store), table) == want, table.name
    want = sorted(str(store / "ledger" / f"{s.name}.parquet") for s in shards)
    assert fstore.table_files(str(store), schema.LEDGER) == want
    for shard in shards:
        segments = _segments_of(store, shard)
        assert len(segments) > 3 and sum("/" not in s for s in segments) == 3
        files = sorted(f"{t.name}/split={_split(shard)}/{shard.name}.parquet" for t in TABLES)
        assert {tuple(ledger[s]["files"]) for s in segments} == {tuple(files)}
        frames = pq_segments(store / "frames" / f"split={_split(shard)}" / f"{shard.name}.parquet")
        assert frames == segments  # every segment of the shard in its one frames file
    assert rows(store, "SELECT DISTINCT status FROM ledger") == [("ok",)]
    # The views see each segment once, with its split from its shard's file name.
    got = rows(store, "SELECT segment, split, count(*) FROM frames GROUP BY ALL")
    assert {seg for seg, _, _ in got} == set(ledger) and len(got) == len(ledger)
    assert all(split == ledger[seg]["split"] for seg, split, _ in got)


def pq_segments(path: Path) -> set[str]:
    import pyarrow.parquet as pq

    return set(pq.read_table(path, columns=["segment"]).column("segment").to_pylist())


def test_a_rerun_with_nothing_new_does_no_work(shards, store):
    before = store_files(store)
    again = run(shards, store, followers="all")
    assert again.plan.nothing_to_do and not again.plan.units and not again.processed
    assert store_files(store) == before
    sdc = run(shards, store)  # the scenarios alone: done, and the followers are left
    assert sdc.plan.nothing_to_do and store_files(store) == before


def test_a_corrected_shard_rewrites_only_itself(shards, store, tmp_path):
    inputs = _copy(shards, tmp_path / "in")
    mine = tmp_path / "store"
    run(inputs, mine, followers="all")
    before = store_files(mine)
    changed = inputs[1]
    records = shard_records(changed)
    first = wpb.Scenario.FromString(records[0])
    dropped = wpb.Scenario.FromString(records[-1]).scenario_id
    first.tracks[first.sdc_track_index].states[5].velocity_x += 1.0  # a corrected value
    write_records(changed, [first.SerializeToString(), *records[1:-1]])
    summary = run(inputs, mine, followers="all")
    processed = {r["segment"] for r in summary.processed}
    assert first.scenario_id in processed and all(
        r["source"] == str(changed) for r in summary.processed
    )
    after = store_files(mine)
    for path, mtime in before.items():
        if changed.name not in path and not path.startswith(".etl"):
            assert after.get(path) == mtime, f"{path} was rewritten"
    assert {p for p in after if changed.name in p} == {p for p in before if changed.name in p}
    ledger = fstore.read_ledger(str(mine))
    assert dropped not in ledger and not any(s.startswith(dropped + "/") for s in ledger)
    assert not rows(mine, f"SELECT 1 FROM frames WHERE segment LIKE '{dropped}%'")
    sql = f"SELECT * FROM frames WHERE segment = '{first.scenario_id}' ORDER BY timestamp_micros"
    assert rows(mine, sql) != rows(store, sql)  # the corrected value is in the store
    assert run(inputs, mine, followers="all").plan.nothing_to_do


def test_a_scenario_read_from_another_shard_leaves_the_first(shards, tmp_path):
    """The same scenario in a second shard whose name sorts first: it is read from there now,
    and its rows, row and letters leave the shard it was read from (no view holds it twice)."""
    (one,) = _copy(shards[2:3], tmp_path / "in")
    mine = tmp_path / "store"
    run([one], mine)
    moved = wpb.Scenario.FromString(shard_records(one)[0]).scenario_id
    early = write_records(tmp_path / "in" / "aaa.tfrecord-00000-of-00001", shard_records(one)[:1])
    summary = run([early, one], mine)
    assert [r["segment"] for r in summary.processed] == [moved]
    ledger = fstore.read_ledger(str(mine))
    assert ledger[moved]["source"] == str(early)
    assert rows(mine, f"SELECT count(*) FROM ledger WHERE segment = '{moved}'") == [(1,)]
    counts = rows(mine, "SELECT segment, count(DISTINCT filename) FROM read_parquet("
                  f"'{mine}/frames/*/*.parquet', filename = true) GROUP BY 1")  # fmt: skip
    assert all(n == 1 for _, n in counts) and len(counts) == 3
    assert moved not in pq_segments(mine / "frames" / "split=validation" / f"{one.name}.parquet")
    assert run([early, one], mine).plan.nothing_to_do


def test_a_store_of_one_file_per_segment_is_taken_over_whole(shards, store, tmp_path):
    """A store an earlier drivecast wrote one file per scenario (each segment committed alone,
    as perception segments still are): a forced run writes the shard files and leaves none of
    the old files, rows or ledger files behind."""
    mine = tmp_path / "store"
    cfg = ETLConfig(input=[str(s) for s in shards], store=str(mine), cameras="none",
                    previews=False, followers="all")  # fmt: skip
    from pipelines.etl import stage_config

    work = plan(cfg)
    for w in work.work:
        assert process_segment(w, stage_config(cfg)).status == "ok"
    n = len(work.work)
    assert len(fstore.table_files(str(mine), schema.FRAMES)) == n
    assert run(shards, mine, followers="all").plan.nothing_to_do  # done as it is
    assert run(shards, mine, followers="all", force=True).complete
    for table in (*TABLES, schema.LEDGER):
        names = [os.path.relpath(p, root) for root in (mine, store)
                 for p in fstore.table_files(str(root), table)]  # fmt: skip
        assert names[: len(names) // 2] == names[len(names) // 2 :], table.name
    assert len(fstore.table_files(str(mine), schema.LEDGER)) == len(shards)
    assert len(fstore.read_ledger(str(mine))) == n
    assert store_snapshot(mine) == store_snapshot(store)


def test_a_run_cut_at_any_commit_step_resumes_to_the_uninterrupted_store(shards, store, tmp_path):
    """The states a kill leaves (ledger.py's commit order): a shard whose tables are in place
    but whose ledger file is not, one with no file at all, one whose rows list a file that is
    gone, and one segment's row taken out of its shard's ledger file. The rerun does exactly
    those shards and equals the uninterrupted run."""
    cut = tmp_path / "store"
    run(shards, cut, followers="all")
    no_row, nothing, half, fine = shards
    os.remove(fstore.ledger_file(str(cut), no_row.name))
    for table in (*TABLES, schema.LEDGER, schema.DEAD_LETTERS):
        for path in fstore.segment_files(str(cut), table, nothing.name):
            os.remove(path)
    for path in fstore.segment_files(str(cut), schema.OBJECTS, half.name):
        os.remove(path)
    one = sorted(_segments_of(store, fine))[-1]
    assert fstore.remove_ledger_row(str(cut), one) and one not in fstore.read_ledger(str(cut))
    summary = run(shards, cut, followers="all")
    want = _segments_of(store, no_row) | _segments_of(store, nothing) | _segments_of(store, half)
    assert {r["segment"] for r in summary.processed} == want | {one}
    assert store_snapshot(cut) == store_snapshot(store)
    assert set(fstore.read_ledger(str(cut))) == set(fstore.read_ledger(str(store)))
    assert run(shards, cut, followers="all").plan.nothing_to_do


@pytest.mark.slow
def test_kill_9_mid_run_then_a_rerun_equals_an_uninterrupted_run(shards, store, tmp_path):
    cut = tmp_path / "store"
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", *map(str, shards), "--store",
           str(cut), "--cameras", "none", "--no-previews", "--followers", "all"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 120
    frames = cut / "frames"
    while time.time() < deadline and proc.poll() is None:
        if frames.is_dir() and any(frames.rglob("*.parquet")):
            break
        time.sleep(0.005)
    killed = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(fstore.read_ledger(str(cut)))
    assert killed and done < len(fstore.read_ledger(str(store))), "finished before the kill"
    assert run(shards, cut, followers="all").complete
    assert store_snapshot(cut) == store_snapshot(store)
    assert run(shards, cut, followers="all").plan.nothing_to_do


def test_sql_and_dataset_build_see_every_segment(store, capsys):
    ledger = fstore.read_ledger(str(store))
    assert main(["sql", "--store", str(store), "SELECT count(DISTINCT segment) FROM frames"]) == 0
    assert str(len(ledger)) in capsys.readouterr().out
    built = build_dataset(str(store), "corrected", out_dir=str(store.parent / "datasets"))
    segments = {seg for split in ("train", "val", "test") for seg in built.split_segments(split)}
    assert segments == set(ledger)


def test_an_environment_failure_leaves_the_whole_shard_pending(shards, store, tmp_path):
    """A shard whose files cannot be written (here a file where its partition folder must go:
    an OSError, as a full disk's) writes nothing and claims none of its segments; the other
    shards are stored, and the rerun does that shard alone, to the uninterrupted store."""
    mine = tmp_path / "store"
    blocked = mine / "objects" / "split=validation"
    blocked.parent.mkdir(parents=True)
    blocked.write_bytes(b"in the way")
    summary = run(shards, mine, followers="all")
    validation = set().union(*(_segments_of(store, p) for p in shards[2:]))
    assert not summary.complete
    assert {w.segment for w in summary.pending} == validation
    assert not validation & set(fstore.read_ledger(str(mine)))
    assert not list((mine / "frames").glob("split=validation/*.parquet"))
    blocked.unlink()
    again = run(shards, mine, followers="all")
    assert again.complete and {r["segment"] for r in again.processed} == validation
    assert store_snapshot(mine) == store_snapshot(store)
