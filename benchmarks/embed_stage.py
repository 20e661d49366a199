"""The ETL's embedding stage end to end against the model's forward pass alone (target >= 0.85).

End to end is ``embed_stage.embed_unit`` on (segment, FRONT) units of a synthetic world, as the
ETL's EmbedDoFn calls it: read the segment file from its tar, CRC-check and parse the frames,
hash and decode the JPEGs, preprocess, batched forward, write the embeddings Parquet file (the
unit's file is deleted before each repetition, so every image is embedded each time). The
forward pass alone runs the same model on the same images as ready, normalised tensors, in
batches of the same size (16). A middle leg, ``Embedder.embed_jpegs`` on the JPEG bytes already
in memory (what benchmarks/embed.py calls end to end), splits the gap into decode and the
stage's own reading and writing. Repetitions alternate the order of the legs so that load from
other processes hits all alike; medians are reported. Weights are RANDOM (seeded): throughput
does not depend on weight values, and no download is needed.

    .venv/bin/python benchmarks/embed_stage.py                  # resnet50 and resnet18, 1 unit
    .venv/bin/python benchmarks/embed_stage.py --quick          # 10-frame segments, 1 repeat
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

import torch
from etl import DEFAULT_CACHE, world_dir  # benchmarks/etl.py: the cached synthetic input

from feature_store import schema
from feature_store import store as fstore
from pipelines.embed_stage import EmbedUnit, camera_jpegs, embed_unit
from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.embedding.decode import preprocess_jpegs
from pipelines.waymo.records import segment_name_from_file
from pipelines.waymo.sources import list_sources


def front_units(world, n: int) -> list[EmbedUnit]:
    """The FRONT units of the first ``n`` segments of ``world``'s training tars."""
    units = []
    for tar in sorted(world.glob("training_*.tar")):
        for src in list_sources(str(tar)):
            units.append(EmbedUnit(src, segment_name_from_file(src.member), "FRONT"))
    return units[:n]


def bench_model(name: str, units: list[EmbedUnit], args, scratch: str) -> dict[str, float]:
    spec = EmbeddingSpec(name, "random", 0, args.image_size)
    emb = Embedder(spec, batch_size=args.batch)
    jpegs = [j for u in units for _, _, j in camera_jpegs(u, report=print)]
    # Ready tensors, in the batches embed_unit forms (one unit's images at a time).
    ready = []
    for u in units:
        unit_jpegs = [j for _, _, j in camera_jpegs(u, report=print)]
        for s in range(0, len(unit_jpegs), args.batch):
            batch = preprocess_jpegs(unit_jpegs[s : s + args.batch], args.image_size)
            ready.append(torch.from_numpy(batch).to(emb.device))
    store = os.path.join(scratch, f"store-{name}")
    emb_dir = fstore.table_dir(store, schema.EMBEDDINGS)

    def forward_alone() -> None:
        with torch.inference_mode():
            for x in ready:
                emb.model(x)  # (B, D)
        if emb.device.type == "cuda":
            torch.cuda.synchronize()

    def in_memory() -> None:
        emb.embed_jpegs(jpegs)

    def stage() -> None:
        shutil.rmtree(emb_dir, ignore_errors=True)
        for u in units:
            outcome, letters = embed_unit(u, emb, store)
            assert outcome.n_embedded == outcome.n_images and not letters, (outcome, letters)

    legs = {"forward": forward_alone, "in_memory": in_memory, "stage": stage}
    forward_alone()  # warm-up: oneDNN primitive creation, allocator, page cache
    stage()
    times: dict[str, list[float]] = {k: [] for k in legs}
    cpu: dict[str, list[float]] = {k: [] for k in legs}
    for rep in range(args.repeats):
        order = list(legs.items())
        for key, fn in order if rep % 2 == 0 else order[::-1]:
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            times[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)
    n = len(jpegs)
    rate = {k: n / statistics.median(v) for k, v in times.items()}
    best = {k: n / min(v) for k, v in times.items()}
    # CPU seconds of this process: the work each leg does, less sensitive to others' load
    # (though OpenMP threads that spin while preempted peers catch up count too).
    cpu_ratio = statistics.median(cpu["forward"]) / statistics.median(cpu["stage"])
    return {
        "images": n,
        **rate,
        **{f"{k}_best": v for k, v in best.items()},
        "cpu_ratio": cpu_ratio,
        "times": times,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default=DEFAULT_CACHE)
    p.add_argument("--model", default="resnet50,resnet18", help="comma-separated architectures")
    p.add_argument("--units", type=int, default=1, help="(segment, FRONT) units per repetition")
    p.add_argument("--frames", type=int, default=199, help="frames per synthetic segment")
    p.add_argument("--image-width", type=int, default=480, help="synthetic FRONT image width")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="smoke run: 10-frame segments, 1 repeat")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.repeats = 10, 1
    torch.set_num_threads(args.threads)

    world = world_dir(args.cache, 4, 2, args.frames, args.image_width)
    units = front_units(world, args.units)
    scratch = tempfile.mkdtemp(prefix="bench-embed-", dir=args.cache)
    print(
        f"input: {world}, {len(units)} FRONT unit(s) | weights RANDOM (seed 0; throughput does "
        f"not depend on weight values) | batch {args.batch} | {args.image_size} px | torch "
        f"threads {args.threads} | median of {args.repeats} | torch {torch.__version__} | "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    try:
        for name in args.model.split(","):
            r = bench_model(name, units, args, scratch)
            print(
                f"{name:>9} ({r['images']} images): forward alone {r['forward']:6.2f} img/s | "
                f"decode+model in memory {r['in_memory']:6.2f} img/s "
                f"(ratio {r['in_memory'] / r['forward']:.3f}) | embed_unit end to end "
                f"{r['stage']:6.2f} img/s, ratio {r['stage'] / r['forward']:.3f} "
                f"(target >= 0.85) | best of each: {r['forward_best']:.2f} / "
                f"{r['in_memory_best']:.2f} / {r['stage_best']:.2f} img/s, ratio "
                f"{r['stage_best'] / r['forward_best']:.3f} | cpu-time ratio {r['cpu_ratio']:.3f}"
            )
            print(
                "           runs (s): "
                + " | ".join(
                    f"{k} " + " ".join(f"{x:.2f}" for x in v) for k, v in r["times"].items()
                )
            )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
