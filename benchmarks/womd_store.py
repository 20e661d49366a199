"""A WOMD store of 10,000 scenarios, one file per table per shard: ``drivecast sql``'s
exploration queries on it against the same rows in one Parquet file per table, same run.

Input: ``--shards`` motion shards (default 100) of ``--per-shard`` scenarios (default 100, a
real shard's ~100) of 91 steps (WOMD's 9.1 s). Writing 10,000 synthetic scenarios takes ~40
min here (0.25 s each), so ``--per-shard`` real synthetic scenarios (``write_world(...,
layout="womd")``, lanes and signal states included) are written once, and every shard holds
those same drives, each under a scenario id of its own (16 hex digits, as WOMD's): 100
distinct drives, each 100 times. Cached under ``--cache``.

Store: the ETL (``etl.run``, in-process, numbers only, ``--followers sdc``) of the first
``--etl-shards`` shards, timed: the per-shard ETL time. An ETL of all 10,000 would take ~25
min on these 2 cores, so each other shard's files are the first shard's files with its own
scenario ids, source and file names, written by the store's own writer
(``store.StagedFile``, a segment at a time): what the ETL would write for it.

Legs, each a fresh ``python -m drivecast sql QUERY --store S --format csv`` (what a user
waits for), alternating, medians over ``--repeats``:

- ``store``: the shard store (one file per table per shard);
- ``single file``: the same rows copied into one Parquet file per table (DuckDB ``COPY``,
  zstd), the baseline. Target: store / single file <= 2.

Also printed: the store's file count, its listing time (``store.table_files`` of every table,
what the ETL's plan and the views list), locally and after an upload to a local S3 server
(``moto_server`` on loopback, the tests' launcher), and its bytes per scenario per table;
the same for the old layout, one file per scenario per table (``--old`` scenarios committed
one segment at a time by ``segment_stage.process_segment``, the perception path, without
Beam), its query time against its own single-file copy.

    .venv/bin/python benchmarks/womd_store.py              # 100 x 100 scenarios, --old 500
    .venv/bin/python benchmarks/womd_store.py --quick      # 10 x 20, --old 40, 3 repeats
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The checkout this script is in, first (see womd_read.py); and the tests' S3 server launcher.
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "helpers"))

STEPS = 91
SHARD_TABLES = ("frames", "objects", "signals", "ledger", "dead_letters")
# docs/feature-store.md's three explorations (the README's `drivecast sql` reference).
QUERIES = {
    "by time of day": "SELECT time_of_day, count(*) AS frames, round(avg(speed_long_mps), 2) "
    "AS speed_mps, round(avg(front_found::INT), 2) AS with_front FROM frames GROUP BY 1 "
    "ORDER BY 1",
    "accel by gap": "SELECT least(floor(front_gap_m / 10) * 10, 60) AS gap_m, "
    "round(avg(-front_rel_speed_long_mps), 2) AS closing_mps, round(avg(accel_long_mps2), 2) "
    "AS accel_mps2, count(*) AS frames FROM frames WHERE front_found GROUP BY 1 ORDER BY 1",
    "front changes": "SELECT segment, count(*) FILTER (WHERE front_id <> prev_id) AS "
    "front_changes, round(avg((paper_front_id <> front_id)::INT), 2) AS paper_disagrees FROM "
    "(SELECT *, lag(front_id) OVER (PARTITION BY segment ORDER BY frame_index) AS prev_id "
    "FROM frames) GROUP BY 1 ORDER BY 1",
}


def scenario_id(shard: int, k: int) -> str:
    return hashlib.sha256(f"{shard}/{k}".encode()).hexdigest()[:16]


def write_inputs(folder: Path, shards: int, per_shard: int, seed: int) -> list[Path]:
    """``shards`` shards of the same ``per_shard`` synthetic scenarios, ids of their own."""
    from pipelines.synthetic.womd import shard_name
    from pipelines.synthetic.writer import write_world
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Scenario
    from pipelines.waymo.tfrecord import encode_record, iter_records

    done = folder / "complete"
    paths = [folder / shard_name("training", j, shards) for j in range(shards)]
    if done.exists():
        return paths
    shutil.rmtree(folder, ignore_errors=True)
    base_dir = folder / "base"
    write_world(base_dir, tars=1, segments_per_tar=per_shard, frames=STEPS, seed=seed,
                image_width=64, cameras="FRONT", splits=("training",), layout="womd")  # fmt: skip
    (base,) = base_dir.glob("training.tfrecord-*")
    with open(base, "rb") as f:
        scenarios = [Scenario.FromString(bytes(r)) for r in iter_records(f, str(base))]
    for j, path in enumerate(paths):
        with open(path, "wb") as out:
            for k, s in enumerate(scenarios):
                s.scenario_id = scenario_id(j, k)
                out.write(encode_record(s.SerializeToString()))
    shutil.rmtree(base_dir)
    done.write_text("")
    return paths


def etl_config(inputs: list[Path], store: str):
    from pipelines.config import ETLConfig

    return ETLConfig(input=[str(p) for p in inputs], store=store, cameras="none", previews=False)


def replicate(store: str, model: Path, model_j: int, target: Path, j: int, n: int) -> None:
    """Write shard ``j``'s files as the ETL would: shard ``model_j``'s with ids, source and file
    names of its own (the store's writer; the rows of each file in their segments' order)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from feature_store import fsio, schema
    from feature_store import store as fstore

    ids = {scenario_id(model_j, k): scenario_id(j, k) for k in range(n)}
    old, new = model.name, target.name

    def remap(t: pa.Table, col: str, fn) -> pa.Table:
        i = t.schema.get_field_index(col)
        return t.set_column(i, col, pa.array([fn(v) for v in t.column(col).to_pylist()],
                                             t.schema.field(col).type))  # fmt: skip

    for table in (schema.FRAMES, schema.OBJECTS, schema.SIGNALS, schema.LEDGER):
        for path in fstore.segment_files(store, table, old):
            t = fsio.read_table(path)
            t = t.select([c for c in t.column_names if c not in table.partition_by])
            t = remap(t, "segment", ids.__getitem__)
            for col in ("source",):
                if col in t.column_names:
                    t = remap(t, col, lambda v: v.replace(old, new))
            if table is schema.LEDGER:
                t = remap(t, "source_fingerprint", lambda v: v.replace(old, new))
                t = remap(t, "files", lambda fs: [f.replace(old, new) for f in fs])
            parts = dict(p.split("=", 1) for p in Path(path).parent.relative_to(
                Path(fstore.table_dir(store, table))).parts)  # fmt: skip
            meta = fstore.read_metadata(path)
            meta = {k: v for k, v in meta.items() if k not in fstore.RESERVED_METADATA}
            if table is schema.LEDGER:
                order = pc.sort_indices(t, [("segment", "ascending")])
                fstore.write_table(store, table, new, t.take(order), parts, meta)
                continue
            # As the ETL writes it: a segment at a time, in the segments' order.
            staged = fstore.StagedFile(store, table, new, parts, meta)
            segments = t.column("segment")
            for seg in sorted(set(segments.to_pylist())):
                staged.write(t.filter(pc.equal(segments, seg)))
            fstore.commit([staged.finish()])


def single_file_copy(store: str, out: str) -> None:
    """The same rows in one Parquet file per table (partition columns as plain columns)."""
    import duckdb

    con = duckdb.connect()
    for table in SHARD_TABLES:
        files = Path(store, table)
        if not files.is_dir() or not any(files.rglob("*.parquet")):
            continue
        os.makedirs(os.path.join(out, table))
        src = f"read_parquet('{store}/{table}/**/*.parquet', hive_partitioning = true, " \
              "hive_types_autocast = false, union_by_name = true)"  # fmt: skip
        con.execute(f"COPY (SELECT * FROM {src}) TO '{out}/{table}/all.parquet' "
                    "(FORMAT parquet, COMPRESSION zstd)")  # fmt: skip


def listing(store: str, repeats: int) -> tuple[int, float]:
    """(files, median seconds) of ``store.table_files`` over every table of the schema."""
    from feature_store import schema
    from feature_store import store as fstore

    tables = [t.name for t in vars(schema).values() if isinstance(t, schema.Table)]
    times, n = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = sum(len(fstore.table_files(store, t)) for t in tables)
        times.append(time.perf_counter() - t0)
    return n, statistics.median(times)


def store_bytes(store: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for path in Path(store).rglob("*.parquet"):
        table = path.relative_to(store).parts[0]
        out[table] = out.get(table, 0) + path.stat().st_size
    return out


def sql(store: str, query: str) -> tuple[float, str]:
    cmd = [sys.executable, "-m", "drivecast", "sql", query, "--store", store, "--format", "csv"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    return time.perf_counter() - t0, proc.stdout


def query_legs(stores: dict[str, str], repeats: int) -> dict[str, dict[str, float]]:
    """query -> leg -> median seconds; the legs' answers checked equal."""
    out = {}
    for name, query in QUERIES.items():
        answers = {leg: sql(s, query)[1] for leg, s in stores.items()}  # warm-up, and checked
        if len(set(answers.values())) != 1:
            raise SystemExit(f"{name}: the legs answer differently")
        times: dict[str, list[float]] = {leg: [] for leg in stores}
        legs = list(stores.items())
        for r in range(repeats):
            for leg, s in legs if r % 2 == 0 else legs[::-1]:
                times[leg].append(sql(s, query)[0])
        out[name] = {leg: statistics.median(ts) for leg, ts in times.items()}
        rows = answers[legs[0][0]].count("\n") - 1
        print(f"  {name:<15} ({rows:>6} rows) " + "  ".join(
            f"{leg} {m:6.2f} s" for leg, m in out[name].items()) +  # fmt: skip
              f"  ratio {out[name][legs[0][0]] / out[name][legs[1][0]]:.2f}")  # fmt: skip
    return out


def s3_listing(stores: dict[str, str], root: str, repeats: int) -> dict[str, tuple[int, float]]:
    """Upload each store to a local moto_server and time its listing there."""
    import s3fs
    from s3_server import moto_server

    out = {}
    servers = moto_server(os.path.join(root, "moto.log"))
    server = next(servers)
    try:
        fs = s3fs.S3FileSystem()
        for name, store in stores.items():
            remote = f"{server.bucket()}/{name}"
            t0 = time.perf_counter()
            fs.put(store + "/", remote.removeprefix("s3://") + "/", recursive=True)
            print(f"  uploaded {name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            out[name] = listing(remote, repeats)
    finally:
        servers.close()
    return out


def old_layout(inputs: list[Path], store: str) -> tuple[int, float]:
    """One file per scenario per table: each segment committed alone (segments, seconds)."""
    from pipelines.etl import stage_config
    from pipelines.plan import plan
    from pipelines.segment_stage import process_segment

    cfg = etl_config(inputs, store)
    t0 = time.perf_counter()
    work = plan(cfg)
    stage = stage_config(cfg)
    for w in work.work:
        if process_segment(w, stage).status != "ok":
            raise SystemExit(f"{w.source.display}: not ok")
    return len(work.work), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="data/bench")
    p.add_argument("--shards", type=int, default=100)
    p.add_argument("--per-shard", type=int, default=100)
    p.add_argument("--etl-shards", type=int, default=3, help="shards run through the ETL")
    p.add_argument("--old", type=int, default=500, help="scenarios of the old layout (0: none)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-s3", action="store_true")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.shards, args.per_shard, args.etl_shards, args.old, args.repeats = 10, 20, 2, 40, 3
    from pipelines import etl

    n = args.shards * args.per_shard
    folder = Path(args.cache) / f"womd_store_{args.shards}x{args.per_shard}x{STEPS}_s{args.seed}"
    print(f"{n} scenarios: {args.shards} shards x {args.per_shard} of {STEPS} steps; load "
          f"average {os.getloadavg()[0]:.1f}")  # fmt: skip
    t0 = time.perf_counter()
    inputs = write_inputs(folder, args.shards, args.per_shard, args.seed)
    print(f"inputs: {time.perf_counter() - t0:.0f} s ({folder})", file=sys.stderr)
    root = tempfile.mkdtemp(prefix="womd-store-", dir=args.cache)
    try:
        store = os.path.join(root, "store")
        k = max(1, min(args.etl_shards, args.shards))
        t0 = time.perf_counter()
        summary = etl.run(etl_config(inputs[:k], store))
        etl_s = time.perf_counter() - t0
        assert summary.complete and len(summary.processed) == k * args.per_shard
        print(f"ETL of {k} shards ({k * args.per_shard} scenarios, in-process, numbers only): "
              f"{etl_s:.1f} s, {etl_s / k:.1f} s per shard, "
              f"{1000 * etl_s / (k * args.per_shard):.0f} ms per scenario (one Beam start-up "
              "included)")  # fmt: skip
        t0 = time.perf_counter()
        for j in range(k, args.shards):
            replicate(store, inputs[0], 0, inputs[j], j, args.per_shard)
        print(f"  {args.shards - k} shards replicated in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)  # fmt: skip
        single = os.path.join(root, "single")
        single_file_copy(store, single)
        stores = {"store": store, "single file": single}
        old = old_single = None
        if args.old:
            old_inputs = inputs[: max(1, -(-args.old // args.per_shard))]
            old = os.path.join(root, "old")
            segs, old_s = old_layout(old_inputs, old)
            print(f"old layout: {segs} scenarios committed one by one in {old_s:.1f} s, "
                  f"{1000 * old_s / segs:.0f} ms per scenario (no Beam)")  # fmt: skip
            old_single = os.path.join(root, "old-single")
            single_file_copy(old, old_single)
        print("files, listing (store.table_files of every table, median):")
        local = {name: listing(s, args.repeats) for name, s in
                 {"store": store, **({"old": old} if old else {})}.items()}  # fmt: skip
        for name, (files, secs) in local.items():
            print(f"  {name:<6} local: {files:>6} files, {secs * 1000:8.1f} ms")
        if not args.no_s3:
            remote = s3_listing({n: s for n, s in (("store", store), ("old", old)) if s}, root,
                                args.repeats)  # fmt: skip
            for name, (files, secs) in remote.items():
                print(f"  {name:<6} S3 (moto): {files:>6} files, {secs * 1000:8.1f} ms")
        print("bytes per scenario (every Parquet file of the store):")
        for name, s, count in (("store", store, n), ("old", old, segs if old else 0)):
            if not s:
                continue
            b = store_bytes(s)
            per = ", ".join(f"{t} {v / count:,.0f}" for t, v in sorted(b.items()))
            print(f"  {name:<6} {sum(b.values()) / count:>9,.0f} ({per})")
        print(f"drivecast sql, median of {args.repeats} (target: store / single file <= 2):")
        result = query_legs(stores, args.repeats)
        worst = max(r["store"] / r["single file"] for r in result.values())
        print(f"  worst ratio {worst:.2f}: {'met' if worst <= 2 else 'NOT met'}")
        if old:
            print(f"old layout ({segs} scenarios, one file per scenario per table):")
            query_legs({"old": old, "single file": old_single}, args.repeats)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
