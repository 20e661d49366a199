"""Throughput of image embedding: end to end (JPEG bytes -> vectors) against the forward alone.

The forward-alone figure runs the same model on ready, normalised tensors of the same batch
size; the end-to-end figure is ``Embedder.embed_jpegs`` on JPEG bytes (decode on worker threads
overlapped with the forward). Repetitions alternate the two so that load from other processes
hits both alike; medians are reported, and the best repetition of each (less sensitive to
bursts of load from others on a shared machine). Weights are random (seeded): throughput does
not depend on weight values, and no download is needed.

    .venv/bin/python benchmarks/embed.py --model resnet50,resnet18 --batch 16 --threads 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np
import torch

from pipelines.embedding import Embedder, EmbeddingSpec
from pipelines.embedding.decode import preprocess_jpegs


def scene_jpegs(n: int, width: int, height: int) -> list[bytes]:
    """``n`` distinct structured scenes (gradients, a road, cars, lights) as JPEG bytes, q 95."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        img = np.zeros((height, width, 3), np.uint8)
        img[:, :, 0] = np.linspace(40, 220, height, dtype=np.uint8)[:, None]
        img[:, :, 1] = np.linspace(0, 160, width, dtype=np.uint8)[None, :]
        img[:, :, 2] = (k * 7) % 64
        horizon = height * 2 // 5
        road = np.array([[0, height], [width, height], [width * 3 // 5, horizon]], np.int32)
        cv2.fillPoly(img, [road, road[[0, 2]] - [width // 5, 0]], (90, 90, 90))
        for _ in range(4):
            x, y = int(rng.integers(0, width - 60)), int(rng.integers(horizon, height - 30))
            w, h = int(rng.integers(30, 120)), int(rng.integers(20, 80))
            colour = tuple(int(c) for c in rng.integers(0, 255, 3))
            cv2.rectangle(img, (x, y), (x + w, y + h), colour, -1)
            cv2.rectangle(img, (x + 3, y + h // 3), (x + 12, y + h // 3 + 6), (0, 0, 255), -1)
        cv2.circle(img, (width * 5 // 6, height // 10), max(3, width // 60), (0, 255, 0), -1)
        noise = rng.integers(-8, 9, img.shape, dtype=np.int16)  # sensor noise: realistic entropy
        img = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        out.append(buf.tobytes())
    return out


def bench_model(name: str, args: argparse.Namespace, jpegs: list[bytes]) -> dict[str, float]:
    """Images/s (median, best) of the forward alone and of end to end, for one architecture."""
    spec = EmbeddingSpec(name, "random", 0, args.image_size)
    emb = Embedder(spec, batch_size=args.batch, device=args.device)
    ready = [
        torch.from_numpy(preprocess_jpegs(jpegs[s : s + args.batch], args.image_size)).to(
            emb.device
        )
        for s in range(0, len(jpegs), args.batch)
    ]

    def forward_alone() -> None:
        with torch.inference_mode():
            for x in ready:
                emb.model(x)
        if emb.device.type == "cuda":
            torch.cuda.synchronize()

    def end_to_end() -> None:
        emb.embed_jpegs(jpegs)

    forward_alone()  # warm-up: oneDNN primitive creation, allocator
    end_to_end()
    times: dict[str, list[float]] = {"forward": [], "end_to_end": []}
    cpu: dict[str, list[float]] = {"forward": [], "end_to_end": []}
    for rep in range(args.repeats):
        order = [("forward", forward_alone), ("end_to_end", end_to_end)]
        for key, fn in order if rep % 2 == 0 else order[::-1]:
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            times[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)
    t0 = time.perf_counter()
    for s in range(0, len(jpegs), args.batch):
        preprocess_jpegs(jpegs[s : s + args.batch], args.image_size)
    decode_s = time.perf_counter() - t0
    n = len(jpegs)
    fwd = n / statistics.median(times["forward"])
    e2e = n / statistics.median(times["end_to_end"])
    fwd_best, e2e_best = n / min(times["forward"]), n / min(times["end_to_end"])
    return {
        "forward": fwd,
        "end_to_end": e2e,
        "ratio": e2e / fwd,
        "forward_best": fwd_best,
        "end_to_end_best": e2e_best,
        "ratio_best": e2e_best / fwd_best,
        "decode": n / decode_s,
        # CPU seconds of this process: what decode adds to the work, whatever others run.
        "ratio_cpu": statistics.median(cpu["forward"]) / statistics.median(cpu["end_to_end"]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="resnet50,resnet18", help="comma-separated architectures")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--images", type=int, default=64, help="JPEGs per repetition")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--shape", default="480x320", help="JPEG WIDTHxHEIGHT (synthetic FRONT)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.shape.split("x"))
    jpegs = scene_jpegs(args.images, width, height)
    kb = sum(map(len, jpegs)) / len(jpegs) / 1024
    print(
        f"weights: random (seed 0; throughput does not depend on weight values) | "
        f"{args.images} JPEGs {width}x{height} (~{kb:.0f} KiB) -> {args.image_size}px | "
        f"batch {args.batch} | torch threads {args.threads} | median of {args.repeats} | "
        f"torch {torch.__version__} | load average {os.getloadavg()[0]:.2f}"
    )
    for name in args.model.split(","):
        r = bench_model(name, args, jpegs)
        print(
            f"{name:>9}: median: forward alone {r['forward']:6.2f} img/s, end to end "
            f"{r['end_to_end']:6.2f} img/s, ratio {r['ratio']:.3f} | best: "
            f"{r['forward_best']:6.2f} / {r['end_to_end_best']:6.2f} img/s, "
            f"ratio {r['ratio_best']:.3f} | cpu-time ratio {r['ratio_cpu']:.3f} | "
            f"decode+preprocess alone (1 thread) "
            f"{r['decode']:5.0f} img/s"
        )
    # Other processes' load skews both figures; shown so a reader can judge the run.
    print("load average (1, 5, 15 min) at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
