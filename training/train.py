"""The torch training loop: minibatch Adam on standardised targets, early stopping, timing.

One loop serves every torch model: a batch is ``Tensors.batch(split, idx, model.inputs)`` (pure
indexing into tensors built once), the model is called with the inputs it names and predicts
standardised targets ``(B, P, K)``; the loss is ``FitConfig.loss`` of them (``mse``, the paper's;
``l1``, the report's MAE; ``huber`` with delta 1 standard deviation). After every epoch the
validation loss decides early stopping (``patience`` epochs without improvement of at least
``min_delta``), and the weights of the best epoch are restored at the end. The test split is
never read here.

Nothing is recorded silently: without validation windows the history says so
(``validation=False``, ``val_loss`` entries None, early stopping on the training loss, a
warning logged), and a non-finite training or validation loss stops the fit with
``TrainingDiverged`` instead of registering a model that learned NaN. ``on_epoch`` is called
after every epoch with the history so far (the trainer's progress line).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from training.data import Tensors
from training.models import Normalizer

log = logging.getLogger("drivecast.train")

# The torch losses of standardised targets: Huber's delta is 1 (one training standard deviation).
LOSSES = {
    "mse": nn.functional.mse_loss,
    "l1": nn.functional.l1_loss,
    "huber": lambda pred, y: nn.functional.huber_loss(pred, y, delta=1.0),
}


SCHEDULES = ("constant", "cosine")


def learning_rate(cfg: FitConfig, epoch: int) -> float:
    """The learning rate of ``epoch`` (0-based) under ``cfg.schedule``."""
    if cfg.schedule == "constant" or cfg.epochs == 1:
        return cfg.lr
    floor = cfg.lr / 100
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * epoch / (cfg.epochs - 1)))


class TrainingDiverged(RuntimeError):
    """A training or validation loss became NaN or infinite."""


@dataclass(frozen=True)
class FitConfig:
    """Optimisation settings (``quick``: a few epochs, for tests and smoke runs)."""

    epochs: int = 150
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    patience: int = 15
    min_delta: float = 1e-4
    seed: int = 0
    max_batches: int | None = None  # per epoch; None: all (the benchmark caps no-cache runs)
    loss: str = "mse"  # one of LOSSES, on standardised targets
    # "constant" (the paper's Adam), or "cosine": the learning rate falls from ``lr`` to
    # ``lr`` / 100 along a half cosine over ``epochs``.
    schedule: str = "constant"

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; one of {', '.join(LOSSES)}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; one of {', '.join(SCHEDULES)}")

    @classmethod
    def quick(cls, **kw) -> FitConfig:
        return cls(**({"epochs": 3, "patience": 3} | kw))


@dataclass
class History:
    """Per-epoch losses (the fit's loss of standardised targets) and wall seconds. ``best_epoch`` is
    0-based (-1 before the first epoch); ``val_loss`` holds None for every epoch when there is
    no validation split (``validation`` False). ``max_epochs`` is the configured limit."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float | None] = field(default_factory=list)
    epoch_seconds: list[float] = field(default_factory=list)
    best_epoch: int = -1
    stopped_early: bool = False
    seconds: float = 0.0
    validation: bool = True
    max_epochs: int = 0

    @property
    def epochs(self) -> int:
        return len(self.train_loss)

    def to_dict(self) -> dict:
        return asdict(self) | {"epochs": self.epochs}


def predict(
    model: nn.Module, t: Tensors, split: str, y_norm: Normalizer, batch_size: int = 512
) -> np.ndarray:
    """Predictions of ``model`` over ``split``, in m/s^2: (W, P, K) float32."""
    model.eval()
    n = len(t.splits[split])
    out = []
    with torch.no_grad():
        for s in range(0, n, batch_size):
            idx = torch.arange(s, min(s + batch_size, n))
            b = t.batch(split, idx, model.inputs)
            out.append(y_norm.inverse_transform(model(**{k: b[k] for k in model.inputs})))
    if not out:
        k = t.splits[split].y.shape[1:]
        return np.zeros((0, *k), np.float32)
    return torch.cat(out).numpy()


def _loss(model: nn.Module, b: dict[str, Tensor], y_norm: Normalizer, loss: str) -> Tensor:
    pred = model(**{k: b[k] for k in model.inputs})  # (B, P, K) standardised
    return LOSSES[loss](pred, y_norm.transform(b["y"]))


def _val_loss(model: nn.Module, t: Tensors, y_norm: Normalizer, loss: str) -> float:
    n = len(t.splits["val"])
    model.eval()
    total = 0.0
    with torch.no_grad():
        for s in range(0, n, 512):
            idx = torch.arange(s, min(s + 512, n))
            b = t.batch("val", idx, model.inputs)
            total += _loss(model, b, y_norm, loss).item() * len(idx)
    return total / n


def fit(
    model: nn.Module,
    t: Tensors,
    cfg: FitConfig,
    on_epoch: Callable[[History], None] | None = None,
    init: Callable[[nn.Module, Tensors, Normalizer], None] | None = None,
) -> tuple[Normalizer, History]:
    """Train ``model`` on ``t``'s train split, early-stopped on val; returns the target
    normaliser (fitted on train targets) and the history. The model ends with its best
    validation weights (the best training-loss epoch's when there is no validation split).
    ``init(model, t, y_norm)``, when given, sets the starting weights once the target
    normaliser is known (the highway's ridge start, training/trainers.py)."""
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    y_norm = Normalizer().fit(t.splits["train"].y.numpy())
    if init is not None:
        init(model, t, y_norm)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    hist = History(validation=len(t.splits["val"]) > 0, max_epochs=cfg.epochs)
    if not hist.validation:
        log.warning("no validation windows: early stopping on the training loss")
    best, best_state, bad = float("inf"), None, 0
    n = len(t.splits["train"])
    start = time.perf_counter()
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = learning_rate(cfg, epoch)
        model.train()
        perm = torch.randperm(n, generator=g)
        total, seen = 0.0, 0
        for i, s in enumerate(range(0, n, cfg.batch_size)):
            if cfg.max_batches is not None and i >= cfg.max_batches:
                break
            idx = perm[s : s + cfg.batch_size]
            loss = _loss(model, t.batch("train", idx, model.inputs), y_norm, cfg.loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, seen = total + loss.item() * len(idx), seen + len(idx)
        hist.train_loss.append(total / max(seen, 1))
        val = _val_loss(model, t, y_norm, cfg.loss) if hist.validation else None
        hist.val_loss.append(val)
        hist.epoch_seconds.append(time.perf_counter() - t0)
        score = hist.train_loss[-1] if val is None else val
        if not math.isfinite(hist.train_loss[-1]) or not math.isfinite(score):
            which = "training" if not math.isfinite(hist.train_loss[-1]) else "validation"
            raise TrainingDiverged(f"{which} loss is {score} at epoch {epoch + 1}: the fit "
                                   "diverged (nothing registered)")  # fmt: skip
        improved = score < best - cfg.min_delta
        if improved:
            best, bad, hist.best_epoch = score, 0, epoch
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        if on_epoch is not None:
            on_epoch(hist)
        if not improved and bad >= cfg.patience:
            hist.stopped_early = True
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    hist.seconds = time.perf_counter() - start
    return y_norm, hist
