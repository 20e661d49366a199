"""Training-time benchmark: what the embedding cache saves.

On the same windows and for the same number of epochs (no early stopping), it times
``lstm_12``, ``lstm_front`` and ``lstm_all`` reading cached embeddings (tensors built once),
the one-off cost of filling the cache, and ``lstm_all`` in the ``--no-embedding-cache`` mode
(every image of every window re-embedded per batch, as a naive pipeline does). The no-cache
run is timed over ``--no-cache-batches`` batches and extrapolated to an epoch, since a full
epoch of ResNet passes takes minutes on a CPU.

    .venv/bin/python benchmarks/train.py --store data/store [--epochs 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from feature_store.schema import CAMERAS  # noqa: E402
from training.config import TrainingConfig  # noqa: E402
from training.data import build_tensors  # noqa: E402
from training.models import build_model  # noqa: E402
from training.session import TrainingSession  # noqa: E402
from training.train import FitConfig, fit  # noqa: E402
from training.trainers import arch_for  # noqa: E402


def timed_fit(name: str, t, o: TrainingConfig, cfg: FitConfig) -> dict:
    torch.manual_seed(0)
    model = build_model(name, **arch_for(name, t, o))
    _, hist = fit(model, t, cfg)
    per_epoch = sum(hist.epoch_seconds) / hist.epochs
    return {"seconds": hist.seconds, "epochs": hist.epochs, "seconds_per_epoch": per_epoch}


def time_steps(name: str, t, o: TrainingConfig, k: int, batch_size: int = 64) -> float:
    """Seconds per training step (batch fetch, forward, backward, update) over ``k`` steps."""
    from training.models import Normalizer

    torch.manual_seed(0)
    model = build_model(name, **arch_for(name, t, o))
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    y_norm = Normalizer().fit(t.splits["train"].y.numpy())
    perm = torch.randperm(len(t.splits["train"]))
    start = time.perf_counter()
    for i in range(k):
        b = t.batch("train", perm[i * batch_size : (i + 1) * batch_size], model.inputs)
        pred = model(**{n: b[n] for n in model.inputs})
        loss = torch.nn.functional.mse_loss(pred, y_norm.transform(b["y"]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - start) / k


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", default="data/store")
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--no-cache-batches", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--kind", default="resnet", choices=["resnet", "cnnenc"])
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    tmp = tempfile.mkdtemp(prefix="bench-train-")
    o = TrainingConfig(store=args.store, models_dir=tmp, threads=args.threads)
    session = TrainingSession(o)
    if args.kind == "cnnenc":
        session.train("cnn")
    cfg = FitConfig(epochs=args.epochs, patience=args.epochs + 1)
    out: dict = {"dataset_id": session.dataset.dataset_id, "epochs": args.epochs,
                 "threads": args.threads, "kind": args.kind,
                 "train_windows": len(session.tensors()[0].splits["train"])}  # fmt: skip
    out["lstm_12"] = timed_fit("lstm_12", session.tensors()[0], o, cfg)
    for name, cams in (("lstm_front", CAMERAS[:1]), ("lstm_all", CAMERAS)):
        t0 = time.perf_counter()
        t, emb_s, _ = session.tensors(cams, False, args.kind)
        build_s = time.perf_counter() - t0
        out[name] = timed_fit(name, t, o, cfg) | {
            "embedding_seconds_once": emb_s, "tensor_build_seconds": build_s - emb_s,
        }  # fmt: skip
    # No cache: the same model and windows, embeddings recomputed from previews per batch.
    mid, model = session.embedding_model(args.kind, CAMERAS)
    if model is None:  # ETL vectors in the store: the naive run embeds previews instead
        mid, model = session.embedding_model_preview()
    cached = session.tensors(CAMERAS, False, args.kind)[0]
    naive = build_tensors(session.dataset, args.store, mid, CAMERAS, embed_fn=model.embed_jpegs,
                          emb_prep=cached.emb_prep)  # fmt: skip
    n_batches = math.ceil(out["train_windows"] / cfg.batch_size)
    k = min(args.no_cache_batches, n_batches)
    per_batch = time_steps("lstm_all", naive, o, k)
    out["lstm_all_no_cache"] = {
        "batches_timed": k,
        "seconds_per_batch": per_batch,
        "seconds_per_batch_cached": time_steps("lstm_all", cached, o, k),
        # training batches only: a naive epoch would also re-embed the validation windows
        "seconds_per_epoch_extrapolated": per_batch * n_batches,
    }
    base = out["lstm_12"]["seconds_per_epoch"]
    out["ratio_lstm_all_to_lstm_12_cached"] = out["lstm_all"]["seconds"] / out["lstm_12"]["seconds"]
    out["ratio_lstm_all_to_lstm_12_no_cache"] = (
        out["lstm_all_no_cache"]["seconds_per_epoch_extrapolated"] / base
    )
    print(json.dumps(out, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
