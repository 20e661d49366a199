"""Latency of one ``drivecast sql`` query against bare DuckDB in Python, over the same files.

Legs, each a fresh interpreter (what a user waits for):

- ``drivecast sql``: ``python -m drivecast sql QUERY --store STORE``, table output to a pipe;
- ``bare duckdb``: ``python -c "import duckdb; duckdb.sql(...)..."`` reading the same
  Parquet files with a ``read_parquet`` glob (the baseline).

Repetitions alternate the two; medians and their ratio are reported (target <= 1.5x). Both
answers are checked to agree. Then ``python -X importtime`` of the CLI leg lists any of Beam,
torch, pandas, pyarrow and numpy it imported (there should be none).

    .venv/bin/python benchmarks/sql.py                      # data/store (make etl), 11 runs
    .venv/bin/python benchmarks/sql.py --store DIR --repeats 21
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

from feature_store.fsio import store_problem

HEAVY = ("apache_beam", "torch", "pandas", "pyarrow", "numpy")
QUERIES = {
    "frames": (
        "SELECT count(*) FROM frames",
        "SELECT count(*) FROM read_parquet('{store}/frames/**/*.parquet', hive_partitioning=true)",
    ),
    "objects": (
        "SELECT count(*) FROM objects WHERE split = 'training'",
        "SELECT count(*) FROM read_parquet('{store}/objects/**/*.parquet', "
        "hive_partitioning=true) WHERE split = 'training'",
    ),
}


def _run(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, proc.stdout


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", default="data/store", help="a store (make etl writes data/store)")
    p.add_argument("--query", choices=sorted(QUERIES), default="frames")
    p.add_argument("--repeats", type=int, default=11)
    args = p.parse_args(argv)
    problem = store_problem(args.store)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    store = os.path.abspath(args.store)
    ours, bare_sql = QUERIES[args.query]
    cli = [sys.executable, "-m", "drivecast", "sql", ours, "--store", store, "--format", "csv"]
    bare_code = (
        f"import duckdb; print(duckdb.sql({bare_sql.format(store=store)!r}).fetchall()[0][0])"
    )
    bare = [sys.executable, "-c", bare_code]
    _, cli_out = _run(cli)  # warm the page cache and the views' description cache
    _, bare_out = _run(bare)
    if cli_out.splitlines()[-1] != bare_out.strip():
        print(f"error: answers differ: {cli_out!r} against {bare_out!r}", file=sys.stderr)
        return 1
    times: dict[str, list[float]] = {"drivecast sql": [], "bare duckdb": []}
    for rep in range(args.repeats):
        order = [("drivecast sql", cli), ("bare duckdb", bare)]
        for name, cmd in order if rep % 2 == 0 else order[::-1]:
            times[name].append(_run(cmd)[0])
    importtime = [sys.executable, "-X", "importtime", *cli[1:]]
    imports = subprocess.run(importtime, capture_output=True, text=True, check=True).stderr
    loaded = sorted(
        {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in imports.splitlines()}
        & set(HEAVY)
    )
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = med["drivecast sql"] / med["bare duckdb"]
    print(
        f"query {ours!r} over {store} (answer {bare_out.strip()}) | median of {args.repeats} "
        f"alternating runs | load average {os.getloadavg()[0]:.2f}"
    )
    for name, seconds in med.items():
        print(f"  {name:14s} {seconds:.3f} s")
    print(f"  ratio {ratio:.2f}x (target <= 1.5x); heavy modules imported: {loaded or 'none'}")
    print(
        "  all runs (s): "
        + " | ".join(f"{k} " + " ".join(f"{x:.3f}" for x in v) for k, v in times.items())
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
