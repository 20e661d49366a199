"""Each model-registry operation on object storage against the same on local disk.

The object store is the local S3 server the tests use (``moto_server``, its own process on a
loopback port: tests/helpers/s3_server.py), so the figure is the protocol's cost (requests,
round trips, conditional writes), not a network's: a real bucket adds its latency to each
request. The legs alternate (local, S3, local, ...) so that load from other processes hits both
alike; each operation's median over the repeats is printed with its ratio to the local disk's.

    register  draft + a checkpoint, predictions and metrics + commit (S3: claim, uploads, marker)
    list      names() and versions() of a registry of --versions versions
    resolve   resolve("champion"): the alias and its target's marker
    promote   promote(NAME:VERSION): the compare-and-swap of the alias
    poll      alias_stamp(): what a server does every reload_interval_s (one stat / one HEAD)
    load      resolve the champion, its checkpoint as a local file (S3: a cold cache, so a
              download) read whole, and its meta.json

    .venv/bin/python benchmarks/registry.py             # 1 MB checkpoints, 7 repeats
    .venv/bin/python benchmarks/registry.py --quick     # 3 repeats
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [REPO, os.path.join(REPO, "tests", "helpers")]  # the tests' S3 server, reused

OPS = ("register", "list", "resolve", "promote", "poll", "load")


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def register(reg, name: str, checkpoint: bytes, predictions: bytes):
    with reg.draft(name) as d:
        with open(d.checkpoint, "wb") as f:
            f.write(checkpoint)
        with open(os.path.join(d.path, "predictions.npz"), "wb") as f:
            f.write(predictions)
        with open(os.path.join(d.path, "metrics.json"), "w") as f:
            f.write('{"mae": 0.25}\n')
        return reg.commit(d, {"dataset_id": "bench"})


def one_leg(root: str, args, checkpoint: bytes, predictions: bytes) -> dict[str, float]:
    """Every operation once on a registry at ``root`` that already holds ``--versions``."""
    from feature_store import fsio
    from training.registry import CHAMPION, Registry

    reg = Registry(root)
    out = {"register": timed(lambda: register(reg, "lstm_12", checkpoint, predictions))}
    out["list"] = timed(lambda: [reg.versions(n) for n in reg.names()])
    n = len(reg.versions("lstm_12"))
    out["promote"] = timed(lambda: reg.promote(f"lstm_12:{n}"))
    out["resolve"] = timed(lambda: reg.resolve(CHAMPION))
    out["poll"] = timed(reg.alias_stamp)
    with tempfile.TemporaryDirectory() as cache:
        os.environ["XDG_CACHE_HOME"] = cache  # a cold cache: the load downloads

        def load() -> None:
            e = reg.resolve(CHAMPION)
            with open(e.checkpoint, "rb") as f:
                f.read()
            e.meta()

        out["load"] = timed(load)
    assert fsio.read_json(reg.alias_path())["version"] == f"v{n:04d}"
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--versions", type=int, default=20, help="versions registered beforehand")
    p.add_argument("--checkpoint-kb", type=int, default=1024)
    p.add_argument("--quick", action="store_true", help="3 repeats, 5 versions")
    args = p.parse_args(argv)
    if args.quick:
        args.repeats, args.versions = 3, 5
    from s3_server import moto_server

    from training.registry import Registry

    rng = os.urandom
    checkpoint, predictions = rng(args.checkpoint_kb * 1024), rng(100 * 1024)
    with tempfile.TemporaryDirectory() as tmp:
        servers = moto_server(os.path.join(tmp, "moto.log"))
        s3 = next(servers)
        roots = {"local": os.path.join(tmp, "models"), "s3": s3.bucket() + "/models"}
        for root in roots.values():
            reg = Registry(root)
            for _ in range(args.versions):
                register(reg, "lstm_12", checkpoint, predictions)
            register(reg, "persist", b"x", b"x")
            reg.promote("lstm_12:1")
        times: dict[str, dict[str, list[float]]] = {k: {op: [] for op in OPS} for k in roots}
        for _ in range(args.repeats):
            for kind, root in roots.items():  # alternating legs
                for op, s in one_leg(root, args, checkpoint, predictions).items():
                    times[kind][op].append(s)
        servers.close()
    print(f"registry operations, median of {args.repeats} (ms); {args.versions}+ versions, "
          f"{args.checkpoint_kb} KB checkpoints; S3 = the local moto server")  # fmt: skip
    print(f"{'operation':<10} {'local disk':>11} {'S3':>9} {'S3 / local':>11}")
    for op in OPS:
        loc, rem = (statistics.median(times[k][op]) * 1e3 for k in ("local", "s3"))
        print(f"{op:<10} {loc:>11.2f} {rem:>9.2f} {rem / loc:>10.1f}x")
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
