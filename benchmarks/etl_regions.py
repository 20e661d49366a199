"""The ETL's cost of cutting regions (``--regions lead,ahead,next_left,next_right``): FRONT
images per second with regions against the same code without them.

Two pairs of legs on the same cached synthetic world of FRONT images ``--image-width`` wide,
each into a fresh store, ``cameras="none"`` with previews on (every FRONT image is decoded,
none embedded); the baseline of each pair is its leg without regions:

- ``etl``: ``etl.run`` in this process (FnApiRunner): what a user's run costs, with Beam's
  fixed cost per run;
- ``stage``: ``process_segment`` in a plain loop, no Beam: the segment stage's own cost, where
  the decode and the cut are.

A first, untimed run warms Beam and the imports. Repetitions alternate which leg of a pair goes
first, so that load from other processes hits both alike; medians and the median of the
per-repetition ratios are reported, of wall time and of this process's CPU time (user +
system, ``getrusage``: less sensitive to other processes' load). The ``etl`` legs' ``images``
tables must be equal (a held image is previewed from the decode its regions are cut from).

    .venv/bin/python benchmarks/etl_regions.py            # 4 x 100 frames, FRONT 480 px
    .venv/bin/python benchmarks/etl_regions.py --quick    # 4 x 20 frames, 1 repeat
    .venv/bin/python benchmarks/etl_regions.py --embed --repeats 3

``--embed``: the ``etl`` legs only, embedding too (``--cameras FRONT``, the seeded random
ResNet18: whole images at 224 px, and in the leg with regions every crop at its own size),
what a run that feeds ``lstm_front-roi`` costs against one that feeds ``lstm_front``.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time

from etl import DEFAULT_CACHE, world_dir  # benchmarks/etl.py: the cached synthetic input


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def run_leg(
    kind: str, inputs: list[str], store: str, regions: list[str], embed: bool = False
) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one ``kind`` (etl | stage) run into a fresh ``store``;
    ``embed``: with the seeded random ResNet18 on FRONT (and the crops)."""
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.segment_stage import process_segment
    from pipelines.waymo.sources import list_sources

    embedding = {"cameras": "FRONT", "embedding_model": "resnet18", "weights": "random"}
    cfg = ETLConfig(input=inputs, store=store, regions=regions,
                    **(embedding if embed else {"cameras": "none"}))  # fmt: skip
    sources = list_sources(inputs)
    c0, t0 = _cpu(), time.perf_counter()
    if kind == "etl":
        complete = etl.run(cfg).complete
    else:
        stage = etl.stage_config(cfg)
        complete = all(process_segment(src, stage).status == "ok" for src in sources)
    seconds, cpu = time.perf_counter() - t0, _cpu() - c0
    if not complete:
        raise RuntimeError(f"{kind} regions={regions}: the run did not complete")
    return seconds, cpu


def table(store: str, name: str) -> list[tuple]:
    from feature_store.catalog import connect

    return connect(store).execute(f"SELECT * FROM {name} ORDER BY segment, frame_index").fetchall()


def main(argv: list[str] | None = None) -> int:
    from feature_store.regions import REGIONS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE)
    p.add_argument("--frames", type=int, default=100, help="frames per segment (4 segments)")
    p.add_argument("--image-width", type=int, default=480)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="smoke run: 4 x 20 frames, 1 repeat")
    p.add_argument("--embed", action="store_true", help="the etl legs, embedding too")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats = 20, 1
    world = world_dir(args.cache, 1, 2, args.frames, args.image_width, cameras="FRONT")
    inputs = [str(world / "*.tar")]
    images = 4 * args.frames
    with_regions = {"without": [], "with": list(REGIONS)}
    kinds = ("etl",) if args.embed else ("etl", "stage")
    legs = [(kind, leg) for kind in kinds for leg in with_regions]
    scratch = tempfile.mkdtemp(prefix="bench-etl-regions-", dir=args.cache)
    times: dict[tuple[str, str], list[float]] = {leg: [] for leg in legs}
    cpus: dict[tuple[str, str], list[float]] = {leg: [] for leg in legs}
    crops = 0
    try:
        run_leg("etl", inputs, os.path.join(scratch, "warm"), with_regions["with"], args.embed)
        for rep in range(args.repeats):
            for kind in kinds:
                order = list(with_regions) if rep % 2 == 0 else list(reversed(with_regions))
                for leg in order:
                    store = os.path.join(scratch, f"{kind}-{leg}-{rep}")
                    seconds, cpu = run_leg(kind, inputs, store, with_regions[leg], args.embed)
                    times[(kind, leg)].append(seconds)
                    cpus[(kind, leg)].append(cpu)
            with_store, without_store = (os.path.join(scratch, f"etl-{g}-{rep}") for g in
                                         ("with", "without"))  # fmt: skip
            if table(with_store, "images") != table(without_store, "images"):
                raise RuntimeError("the images tables differ with and without regions")
            crops = len(table(with_store, "regions"))
            for kind, leg in legs:
                shutil.rmtree(os.path.join(scratch, f"{kind}-{leg}-{rep}"), ignore_errors=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(
        f"input: {world} (4 segments x {args.frames} frames, FRONT at {args.image_width} px, "
        f"{images} images; with regions {','.join(with_regions['with'])}: {crops} crops; "
        f"{'embedded: resnet18 random' if args.embed else 'not embedded'}) | "
        f"load average {os.getloadavg()[0]:.2f} | {args.repeats} repetitions, alternating"
    )
    for kind in kinds:
        for what, values in (("wall", times), ("CPU", cpus)):
            for leg in with_regions:
                ts = values[(kind, leg)]
                rate = images / statistics.median(ts)
                runs = " ".join(f"{t:.2f}" for t in ts)
                print(f"  {kind:<5} {what:<4} {leg:<7} regions {statistics.median(ts):6.2f} s "
                      f"median ({runs}), {rate:6.1f} images/s")  # fmt: skip
            pairs = zip(values[(kind, "with")], values[(kind, "without")], strict=True)
            ratios = [b / a for a, b in pairs]
            each = " ".join(f"{r:.3f}" for r in ratios)
            ratio = statistics.median(ratios)
            print(f"  {kind:<5} {what:<4} images/s with / without  {ratio:.3f} "
                  f"(median of per-repetition ratios {each})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
