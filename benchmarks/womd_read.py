"""Reading a Waymo Motion dataset (WOMD) shard: drivecast's reader against a bare loop, same run.

Input: one shard of ``--scenarios`` synthetic Scenario records (default 500 of 91 steps, WOMD's
9.1 s; ``drivecast synth --format womd``'s writer, numbers only: the layout has no images),
written once under ``--cache`` and reused (``--rebuild`` writes it again, as after a change to
the synthetic writer).

Legs, scenarios/s, each a full pass over the shard, the same fields touched after parsing
(scenario id, SDC index, number of tracks):

- ``bare loop``: ``open``, ``struct``, ``crc32c`` of both CRCs, ``Scenario.FromString``, over
  the file in one pass: the least any reader of the shard must do (the baseline);
- ``etl read``: what the ETL does to get a scenario: ``layouts.list_shard`` (one source per
  record from the 12-byte headers), then ``scenarios.read_scenario`` on each source (opens
  the shard, seeks, frames, both CRCs, parses, checks it is a Scenario). Target >= 0.9x;
- ``etl read + records``: the same, then ``scenario_to_records``: the SDC's frames and the
  other tracks' labels as the ``SegmentRecords`` every feature is computed from (the numbers
  path up to the features). No target: it does strictly more than the loop; printed so that
  the conversion's share is seen.

Repetitions alternate the legs' order; rates are medians over repetitions, a ratio the median
of per-repetition ratios. ``--etl N`` then runs the ETL (numbers only, in-process) on the first
N scenarios into a fresh store and prints the store's bytes per scenario (every file under the
store, ledger included) and the run's time.

    .venv/bin/python benchmarks/womd_read.py               # 500 scenarios, 7 repetitions, --etl 500
    .venv/bin/python benchmarks/womd_read.py --quick       # 40 scenarios, 3 repetitions
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

# The checkout this script is in, first: run as a script, its folder would be sys.path[0], and
# the shared virtual environment's editable install would supply another checkout's packages.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_CACHE = "data/bench"
STEPS = 91  # a WOMD scenario: 9.1 s at 10 Hz


def write_shard(folder: Path, scenarios: int, seed: int) -> Path:
    """The synthetic world's training split as one motion shard of ``scenarios`` records."""
    from pipelines.synthetic.writer import write_world

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    paths = write_world(
        folder,
        tars=1,
        segments_per_tar=scenarios,
        frames=STEPS,
        seed=seed,
        image_width=64,
        cameras="FRONT",
        splits=("training",),
        layout="womd",
    )
    return paths[0]


def touch(scenario) -> int:
    return len(scenario.scenario_id) + scenario.sdc_track_index + len(scenario.tracks)


def bare_loop(path: Path) -> int:
    """reader.py's bare_records (open, struct, crc32c of both CRCs), Scenario.FromString,
    touch."""
    from benchmarks.reader import bare_records
    from pipelines.waymo.protos.drivecast_waymo_pb2 import Scenario

    n = 0
    for data in bare_records(path):
        touch(Scenario.FromString(data))
        n += 1
    return n


def _raise(e):
    raise e


def etl_read(shard_source, records: bool = False) -> int:
    from pipelines.waymo.layouts import list_shard
    from pipelines.waymo.scenarios import read_scenario, scenario_to_records

    n = 0
    for source in list_shard(shard_source):
        index, scenario = read_scenario(source, _raise)
        touch(scenario)
        if records:
            scenario_to_records(scenario.scenario_id, index, scenario)
        n += 1
    return n


def _timed(fn, *args) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = fn(*args)
    return time.perf_counter() - t0, n


def _alternate(legs: dict, repeats: int, want: int) -> dict[str, list[float]]:
    """Each leg once to warm the page cache and imports, then ``repeats`` alternating
    repetitions; seconds per leg per repetition."""
    for fn in legs.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in legs}
    names = list(legs)
    for rep in range(repeats):
        for name in names if rep % 2 == 0 else names[::-1]:
            seconds, n = legs[name]()
            if n != want:
                raise SystemExit(f"{name} read {n} scenarios, not {want}")
            times[name].append(seconds)
    return times


def store_bytes(shard: Path, n: int) -> tuple[dict[str, list[int]], float]:
    """ETL (numbers only, in-process) of the shard's first ``n`` scenarios into a fresh store:
    ({table folder: [bytes, files]} of every file under the store, seconds)."""
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.waymo.tfrecord import TFRecordWriter, iter_records

    with tempfile.TemporaryDirectory(dir=shard.parent) as tmp:
        part = Path(tmp) / shard.name
        with open(shard, "rb") as src, open(part, "wb") as dst:
            writer = TFRecordWriter(dst)
            for i, data in enumerate(iter_records(src, str(shard))):
                if i >= n:
                    break
                writer.write(bytes(data))
        store = Path(tmp) / "store"
        t0 = time.perf_counter()
        summary = etl.run(
            ETLConfig(input=[str(part)], store=str(store), cameras="none", previews=False)
        )
        seconds = time.perf_counter() - t0
        if len(summary.processed) != n:
            raise SystemExit(f"the ETL processed {len(summary.processed)} scenarios, not {n}")
        files = [Path(r) / f for r, _, fs in os.walk(store) for f in fs]
        by_table: dict[str, list[int]] = {}
        for f in files:
            table = f.relative_to(store).parts[0]
            by_table.setdefault(table, [0, 0])
            by_table[table][0] += f.stat().st_size
            by_table[table][1] += 1
        return by_table, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE, help="where the shard is written")
    p.add_argument("--scenarios", type=int, default=500, help="scenarios in the shard")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--etl", type=int, default=None, help="scenarios to ETL (default: all)")
    p.add_argument("--rebuild", action="store_true", help="write the shard again")
    p.add_argument("--quick", action="store_true", help="smoke run: 40 scenarios, 3 repetitions")
    args = p.parse_args(argv)
    if args.quick:
        args.scenarios, args.repeats = 40, 3
    n_etl = args.scenarios if args.etl is None else min(args.etl, args.scenarios)

    folder = Path(args.cache) / f"womd_read_{args.scenarios}x{STEPS}_seed{args.seed}"
    shard = folder / "training.tfrecord-00000-of-00001"
    if args.rebuild or not shard.exists():
        print(f"writing {args.scenarios} x {STEPS}-step scenarios to {folder}", file=sys.stderr)
        shard = write_shard(folder, args.scenarios, args.seed)

    from pipelines.waymo.sources import list_sources

    (shard_source,) = list_sources(str(shard))
    legs = {
        "bare loop": lambda: _timed(bare_loop, shard),
        "etl read": lambda: _timed(etl_read, shard_source),
        "etl read + records": lambda: _timed(etl_read, shard_source, True),
    }
    times = _alternate(legs, args.repeats, args.scenarios)
    size = shard.stat().st_size

    def ratio(leg: str) -> float:
        return statistics.median(b / x for x, b in zip(times[leg], times["bare loop"], strict=True))

    print(
        f"{args.scenarios} scenarios of {STEPS} steps, {size / args.scenarios / 1e3:.1f} KB each "
        f"| median of {args.repeats} alternating runs | load average {os.getloadavg()[0]:.2f}"
    )
    for name, seconds in times.items():
        rate = args.scenarios / statistics.median(seconds)
        target = " (target >= 0.9)" if name == "etl read" else ""
        print(f"  {name:20s} {rate:8.1f} scenarios/s  {ratio(name):5.3f}x bare{target}")
    print(
        "  all runs (s): "
        + " | ".join(f"{k} " + " ".join(f"{x:.3f}" for x in v) for k, v in times.items())
    )
    if n_etl > 0:
        by_table, seconds = store_bytes(shard, n_etl)
        total = sum(b for b, _ in by_table.values())
        files = sum(n for _, n in by_table.values())
        print(
            f"store after the ETL of {n_etl} scenarios (numbers only, in-process, "
            f"{seconds:.1f} s): {total:,} bytes in {files} files, {total / n_etl:,.0f} bytes "
            f"per scenario (the shard: {size / args.scenarios:,.0f})"
        )
        for table, (nbytes, nfiles) in sorted(by_table.items(), key=lambda kv: -kv[1][0]):
            print(f"    {table:14s} {nbytes / n_etl:9,.0f} bytes per scenario in {nfiles} files")
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
