"""The torch model zoo: recurrent encoder-decoders (the paper's LSTM) and the NN / CNN baselines.

Data contract (what the dataset builder hands over; B windows, T = 10 observed frames,
P = 5 predicted frames):

- ``x``   ``(B, T, F)`` float32: numeric features per observed frame, oldest first. F = 12 for
  the paper's features, 15 with the 3 past acceleration components the authors' code fed, or a
  recipe's own count. Normalised by a ``Normalizer`` fitted on the training split.
- ``emb`` ``(B, T, C, D)`` float32, optional: image embeddings per observed frame for C cameras
  in a fixed, named order (C = 1 FRONT, or 5 all); D = 512 / 2048 for the ResNets or a
  store-trained ``CNNEncoder``'s width. Standardised by its own ``Normalizer`` over D.
- ``img`` ``(B, 3, H, W)`` uint8 RGB (or float in [0, 1]): the FRONT preview image of the last
  observed frame, for the CNN baselines (e.g. 3 x 96 x 144; any size works).
- ``y``   ``(B, P, K)`` float32 targets: acceleration in m/s^2 of the next P frames, K = 2
  (x, y) or 3 (x, y, z), in whichever frame the recipe defines.

Each model names the inputs it reads in ``inputs`` (e.g. ``("x", "emb")``), so a training loop
calls ``model(**{k: batch[k] for k in model.inputs})`` and returns ``(B, P, K)``.
``build_model(name, **arch_args)`` builds one by name and records the resolved arguments in
``model.arch``, which checkpoint.py saves so a file alone rebuilds the model.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from training.specs import ROI_REGIONS

N_OBS = 10  # observed frames per window (the paper's)
N_PRED = 5  # predicted frames per window
_CELLS: dict[str, type[nn.RNNBase]] = {"lstm": nn.LSTM, "gru": nn.GRU}


class Normalizer:
    """Per-feature standardisation ``(x - mean) / std`` over the last axis of ``(..., F)`` arrays.

    Fit on the training split only; the statistics travel in the checkpoint. A feature that is
    constant in the training data (std below ``eps``, e.g. front-car features in a split with
    no front car) gets std 1, so it maps to a constant instead of dividing by zero.
    """

    def __init__(
        self, mean: np.ndarray | None = None, std: np.ndarray | None = None, eps: float = 1e-6
    ) -> None:
        self.mean = None if mean is None else np.asarray(mean, np.float64)
        self.std = None if std is None else np.asarray(std, np.float64)
        self.eps = float(eps)

    def fit(self, x: np.ndarray | Tensor) -> Normalizer:
        """Fit mean and std over every axis but the last; ``x`` (..., F). Returns self."""
        a = _as_numpy(x).astype(np.float64).reshape(-1, np.shape(x)[-1])  # (N, F)
        if len(a) == 0:
            raise ValueError("cannot fit a Normalizer on an empty array")
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=0)).tolist()
            raise ValueError(f"non-finite values in feature columns {bad}; clean them upstream")
        self.mean = a.mean(axis=0)
        std = a.std(axis=0)
        self.std = np.where(std < self.eps, 1.0, std)
        return self

    def transform(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """``(x - mean) / std``; numpy in → float32 numpy out, torch in → same dtype/device."""
        mean, std = self._stats(x)
        out = (x - mean) / std
        return out if isinstance(out, Tensor) else out.astype(np.float32, copy=False)

    def inverse_transform(self, x: np.ndarray | Tensor) -> np.ndarray | Tensor:
        """``x * std + mean``, the inverse of ``transform``."""
        mean, std = self._stats(x)
        out = x * std + mean
        return out if isinstance(out, Tensor) else out.astype(np.float32, copy=False)

    def _stats(self, x: np.ndarray | Tensor) -> tuple[Any, Any]:
        if self.mean is None or self.std is None:
            raise RuntimeError("Normalizer is not fitted")
        if x.shape[-1] != len(self.mean):
            raise ValueError(f"last axis has {x.shape[-1]} features, fitted on {len(self.mean)}")
        if isinstance(x, Tensor):
            return (torch.as_tensor(self.mean, dtype=x.dtype, device=x.device),
                    torch.as_tensor(self.std, dtype=x.dtype, device=x.device))  # fmt: skip
        if not np.issubdtype(np.asarray(x).dtype, np.floating):
            raise TypeError(f"expected a float array, got {np.asarray(x).dtype}")
        return self.mean.astype(np.float32), self.std.astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        """Plain lists and floats, safe for ``torch.load(weights_only=True)`` and JSON."""
        if self.mean is None or self.std is None:
            raise RuntimeError("Normalizer is not fitted")
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "eps": self.eps}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Normalizer:
        """Inverse of ``state_dict``."""
        return cls(np.asarray(state["mean"]), np.asarray(state["std"]), state["eps"])


def _as_numpy(x: np.ndarray | Tensor) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)


class Highway(nn.Module):
    """A linear map of the whole observed window to every output, added to a network's own.

    The autoregressive "highway" of LSTNet (Lai et al. 2018, "Modeling long- and short-term
    temporal patterns with deep neural networks"): ``(B, T, F)`` flattened frame-major →
    ``(B, P, K)``. It carries what a linear model does well here, extrapolating the recent
    trend of the (lagged, trailing-smoothed) accelerations, so the network only learns what is
    left. ``init_ridge`` sets it to the ridge-regression solution of the training windows and
    the trainer zeroes the network's output layer (training/trainers.py), so a fit starts from
    the linear model and early stopping can only keep or improve on it.
    """

    def __init__(self, n_obs: int, n_features: int, n_pred: int, n_targets: int) -> None:
        super().__init__()
        self.n_pred, self.n_targets = n_pred, n_targets
        self.linear = nn.Linear(n_obs * n_features, n_pred * n_targets)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(x.flatten(1)).view(-1, self.n_pred, self.n_targets)

    @torch.no_grad()
    def init_ridge(self, x: Tensor, y: Tensor, alpha: float = 1.0) -> None:
        """Set the weights to the ridge solution of ``x`` (W, T, F) → ``y`` (W, P, K) (the
        intercept unpenalised): ``(X'X + alpha I) w = X'y`` on centred data, in float64."""
        xf = x.flatten(1).double()
        yf = y.flatten(1).double()
        xm, ym = xf.mean(0), yf.mean(0)
        xc, yc = xf - xm, yf - ym
        gram = xc.T @ xc + alpha * torch.eye(xc.shape[1], dtype=xc.dtype)
        w = torch.linalg.solve(gram, xc.T @ yc)  # (T*F, P*K)
        self.linear.weight.copy_(w.T.float())
        self.linear.bias.copy_((ym - xm @ w).float())


def _final_hidden(rnn: nn.RNNBase, seq: Tensor) -> Tensor:
    """Run ``rnn`` over ``seq`` (B, T, I) and return the last layer's final hidden state (B, H)."""
    _, state = rnn(seq)
    h = state[0] if isinstance(state, tuple) else state  # LSTM returns (h, c); GRU h
    return h[-1]


class CameraEncoder(nn.Module):
    """One camera's channel: embeddings (B, T, D) → linear D→proj → ReLU → RNN → (B, H).

    The embeddings are expected standardised (a ``Normalizer`` fitted on the training split's
    (..., D) embeddings): ResNet features and a small trained encoder's differ in scale by
    orders of magnitude, and a fixed per-vector LayerNorm would discard their norm.
    """

    def __init__(
        self, emb_dim: int, proj: int, hidden: int, cell: str, dropout: float = 0.0
    ) -> None:
        super().__init__()
        # Dropout on the embedding's dimensions (training only): with a few dozen segments a
        # camera channel can memorise frames by their scenery, which dropout makes harder.
        # (No parameters, so checkpoints saved before it existed still load.)
        self.drop = nn.Dropout(dropout)
        self.proj = nn.Sequential(nn.Linear(emb_dim, proj), nn.ReLU())
        self.rnn = _CELLS[cell](proj, hidden, batch_first=True)

    def forward(self, emb: Tensor) -> Tensor:
        # (B, T, D) -> (B, T, proj) -> (B, H)
        return _final_hidden(self.rnn, self.proj(self.drop(emb)))


class Seq2Seq(nn.Module):
    """Recurrent encoder-decoder: observed window → P predicted accelerations.

    Encoder: one RNN over the numeric features, plus (if ``n_cameras`` > 0) one separate
    ``CameraEncoder`` per camera stream, as in the paper's figure. Their final hidden states are
    concatenated, repeated P times (the authors' ``RepeatVector``) and fed to the decoder RNN,
    whose outputs a linear layer maps to K accelerations per step. ``cell="gru"`` with
    ``hidden=128`` and no cameras is the authors' public model (GRU 128 → repeat 5 → GRU 128 →
    dense 3).
    """

    def __init__(
        self,
        n_features: int = 12,
        n_targets: int = 2,
        hidden: int = 128,
        cell: str = "lstm",
        n_cameras: int = 0,
        emb_dim: int = 2048,
        cam_proj: int = 64,
        cam_hidden: int = 64,
        n_pred: int = N_PRED,
        cam_dropout: float = 0.0,
        highway: bool = False,
        n_obs: int = N_OBS,
    ) -> None:
        super().__init__()
        if cell not in _CELLS:
            raise ValueError(f"cell must be one of {list(_CELLS)}, got {cell!r}")
        self.n_features, self.n_targets, self.n_pred = n_features, n_targets, n_pred
        self.n_cameras, self.emb_dim = n_cameras, emb_dim
        self.encoder = _CELLS[cell](n_features, hidden, batch_first=True)
        self.cameras = nn.ModuleList(
            CameraEncoder(emb_dim, cam_proj, cam_hidden, cell, cam_dropout)
            for _ in range(n_cameras)
        )
        self.decoder = _CELLS[cell](hidden + n_cameras * cam_hidden, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_targets)
        self.n_obs = n_obs
        self.highway = Highway(n_obs, n_features, n_pred, n_targets) if highway else None

    @property
    def inputs(self) -> tuple[str, ...]:
        return ("x", "emb") if self.n_cameras else ("x",)

    def forward(self, x: Tensor, emb: Tensor | None = None, steps: int | None = None) -> Tensor:
        """``x`` (B, T, F), ``emb`` (B, T, C, D) when the model has cameras → (B, P, K).

        ``steps``: only the first ``steps`` of the P predicted steps (B, steps, K). The decoder
        runs forward in time over a repeated code, so its first outputs do not depend on the
        later ones: they are the full forward's, for less work (a closed-loop simulation reads
        only the first step, and skips 4 of the decoder's 5 steps)."""
        _check_last(x, 3, self.n_features, "x")
        steps = self.n_pred if steps is None else steps
        if not 1 <= steps <= self.n_pred:
            raise ValueError(f"steps must be in [1, {self.n_pred}], got {steps}")
        codes = [_final_hidden(self.encoder, x)]  # [(B, H)]
        if self.n_cameras:
            if emb is None:
                raise ValueError(f"this model reads {self.n_cameras} camera(s): pass emb")
            if emb.dim() != 4 or emb.shape[2:] != (self.n_cameras, self.emb_dim):
                raise ValueError(
                    f"emb must be (B, T, {self.n_cameras}, {self.emb_dim}), got {tuple(emb.shape)}"
                )
            if emb.shape[:2] != x.shape[:2]:
                raise ValueError(f"emb {tuple(emb.shape)} and x {tuple(x.shape)} differ in (B, T)")
            codes += [enc(emb[:, :, c]) for c, enc in enumerate(self.cameras)]  # C x (B, Hc)
        elif emb is not None:
            raise ValueError("this model has no camera channel but emb was given")
        z = torch.cat(codes, dim=-1)  # (B, H + C*Hc)
        z = z.unsqueeze(1).expand(-1, steps, -1)  # (B, steps, H + C*Hc)
        out, _ = self.decoder(z)  # (B, steps, H)
        return _add_highway(self.head(out), self.highway, x)  # (B, steps, K)


class DenseNN(nn.Module):
    """The paper's NN baseline: the last observed frame's F features → 8 → 4 → P*K.

    ``window=True`` flattens all T observed frames (T*F inputs) instead; the paper's NN read one
    frame's 12 features, hence the default. ``highway=True`` adds a ``Highway`` over the
    ``n_obs`` observed frames beside the last frame's MLP.
    """

    inputs = ("x",)

    def __init__(
        self,
        n_features: int = 12,
        n_targets: int = 2,
        hidden: tuple[int, ...] = (8, 4),
        window: bool = False,
        n_obs: int = N_OBS,
        n_pred: int = N_PRED,
        highway: bool = False,
    ) -> None:
        super().__init__()
        self.n_features, self.n_targets, self.n_pred = n_features, n_targets, n_pred
        self.window, self.n_obs = window, n_obs
        self.body = _mlp(n_obs * n_features if window else n_features, hidden)
        self.head = nn.Linear(hidden[-1], n_pred * n_targets)
        self.highway = Highway(n_obs, n_features, n_pred, n_targets) if highway else None

    def features(self, x: Tensor) -> Tensor:
        """``x`` (B, T, F) → last hidden layer (B, hidden[-1])."""
        _check_last(x, 3, self.n_features, "x")
        if self.window and x.shape[1] != self.n_obs:
            raise ValueError(f"window NN expects T={self.n_obs} frames, got {x.shape[1]}")
        flat = x.flatten(1) if self.window else x[:, -1]  # (B, T*F) or (B, F)
        return self.body(flat)

    def forward(self, x: Tensor) -> Tensor:
        """``x`` (B, T, F) → (B, P, K)."""
        out = self.head(self.features(x)).view(-1, self.n_pred, self.n_targets)
        return _add_highway(out, self.highway, x)


class _AvgMaxPool(nn.Module):
    """Global average and global max pooling, concatenated on the channel axis."""

    def forward(self, x: Tensor) -> Tensor:  # (B, C, H, W) -> (B, 2C, 1, 1)
        return torch.cat([x.mean((2, 3), keepdim=True), x.amax((2, 3), keepdim=True)], 1)


_POOLS: dict[str, Any] = {
    "avg": lambda: nn.AdaptiveAvgPool2d(1),
    "max": lambda: nn.AdaptiveMaxPool2d(1),
    "avgmax": _AvgMaxPool,
}


def _mlp(n_in: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ReLU()]
        n_in = h
    return nn.Sequential(*layers)


class CNNEncoder(nn.Module):
    """Small image encoder: (B, 3, H, W) RGB → (B, D) embedding; the CNN baseline's body.

    Three conv → batch norm → ReLU → max-pool blocks, global pooling (any H, W) and a dense
    layer to ``embed_dim``. ``pool``: "avg" (global average), "max" (global max: a feature a
    few pixels wide, a brake light or a signal lamp, is not diluted by the rest of the image)
    or "avgmax" (both, concatenated). Separable from the head on purpose: once trained it can be
    saved alone (``build_model("cnn_encoder", ...)`` rebuilds it) and registered as an
    embedding model whose ``embed`` output is cached per image, like a ResNet's.
    uint8 input is scaled to [0, 1] here, so every caller feeds the same raw pixels.
    """

    def __init__(
        self, embed_dim: int = 64, channels: tuple[int, ...] = (16, 32, 64), pool: str = "avg"
    ) -> None:
        super().__init__()
        if pool not in _POOLS:
            raise ValueError(f"pool must be one of {list(_POOLS)}, got {pool!r}")
        self.embed_dim = embed_dim
        blocks: list[nn.Module] = []
        c_in = 3
        for c in channels:
            blocks += [nn.Conv2d(c_in, c, 3, padding=1, bias=False), nn.BatchNorm2d(c),
                       nn.ReLU(), nn.MaxPool2d(2)]  # fmt: skip
            c_in = c
        self.conv = nn.Sequential(*blocks, _POOLS[pool](), nn.Flatten())
        width = 2 * c_in if pool == "avgmax" else c_in
        self.dense = nn.Sequential(nn.Linear(width, embed_dim), nn.ReLU())

    def forward(self, img: Tensor) -> Tensor:
        """``img`` (B, 3, H, W) uint8 or float in [0, 1] → (B, D)."""
        if img.dim() != 4 or img.shape[1] != 3:
            raise ValueError(f"img must be (B, 3, H, W), got {tuple(img.shape)}")
        pixels = img.float() / 255.0 if img.dtype == torch.uint8 else img
        return self.dense(self.conv(pixels))  # (B, C_last) -> (B, D)

    @torch.no_grad()
    def embed(self, img: Tensor) -> Tensor:
        """Inference embedding (eval mode, no grad) of ``img`` (B, 3, H, W) → (B, D)."""
        was_training = self.training
        self.eval()
        try:
            return self(img)
        finally:
            self.train(was_training)


class CNN(nn.Module):
    """The paper's CNN baseline: ``CNNEncoder`` on the last frame's image → dense → (B, P, K)."""

    inputs = ("img",)

    def __init__(
        self,
        n_targets: int = 2,
        embed_dim: int = 64,
        channels: tuple[int, ...] = (16, 32, 64),
        n_pred: int = N_PRED,
        pool: str = "avg",
    ) -> None:
        super().__init__()
        self.n_targets, self.n_pred = n_targets, n_pred
        self.encoder = CNNEncoder(embed_dim, channels, pool)
        self.head = nn.Linear(embed_dim, n_pred * n_targets)

    def forward(self, img: Tensor) -> Tensor:
        """``img`` (B, 3, H, W) → (B, P, K)."""
        return self.head(self.encoder(img)).view(-1, self.n_pred, self.n_targets)


class NNCNN(nn.Module):
    """The paper's NN+CNN: the NN's last dense layer and the CNN's embedding, concatenated."""

    inputs = ("x", "img")

    def __init__(
        self,
        n_features: int = 12,
        n_targets: int = 2,
        hidden: tuple[int, ...] = (8, 4),
        window: bool = False,
        embed_dim: int = 64,
        channels: tuple[int, ...] = (16, 32, 64),
        n_obs: int = N_OBS,
        n_pred: int = N_PRED,
        pool: str = "avg",
    ) -> None:
        super().__init__()
        self.n_targets, self.n_pred = n_targets, n_pred
        self.nn = DenseNN(n_features, n_targets, hidden, window, n_obs, n_pred)
        del self.nn.head  # only its hidden layers are used
        self.encoder = CNNEncoder(embed_dim, channels, pool)
        self.head = nn.Linear(hidden[-1] + embed_dim, n_pred * n_targets)

    def forward(self, x: Tensor, img: Tensor) -> Tensor:
        """``x`` (B, T, F), ``img`` (B, 3, H, W) → (B, P, K)."""
        h = torch.cat([self.nn.features(x), self.encoder(img)], dim=-1)  # (B, hidden[-1] + D)
        return self.head(h).view(-1, self.n_pred, self.n_targets)


class RegionCNN(nn.Module):
    """The crop encoder's training model (training/crop_encoder.py): one ``CNNEncoder`` shared
    by every region (global pooling takes each region's crop size), each region's embedding
    zeroed where its crop is absent, and a dense head on them, their presence flags and the
    last observed frame's numeric features → (B, P, K). With the numbers beside the crops, the
    encoder is pushed to what the numbers do not say. Only ``encoder`` is kept once fitted."""

    inputs = ("x", "crops", "present")

    def __init__(
        self,
        n_features: int,
        n_targets: int,
        n_regions: int,
        embed_dim: int = 32,
        channels: tuple[int, ...] = (16, 32, 64),
        pool: str = "avgmax",
        hidden: int = 64,
        n_pred: int = N_PRED,
    ) -> None:
        super().__init__()
        self.n_targets, self.n_pred = n_targets, n_pred
        self.encoder = CNNEncoder(embed_dim, channels, pool)
        n_in = n_features + n_regions * (embed_dim + 1)
        self.head = nn.Sequential(
            nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, n_pred * n_targets)
        )

    def forward(self, x: Tensor, crops: Sequence[Tensor], present: Tensor) -> Tensor:
        """``x`` (B, T, F), ``crops`` R x (B, 3, h_r, w_r), ``present`` (B, R) → (B, P, K)."""
        codes = [self.encoder(c) * present[:, r : r + 1] for r, c in enumerate(crops)]
        h = torch.cat([x[:, -1], *codes, present], dim=-1)  # (B, F + R * (D + 1))
        return self.head(h).view(-1, self.n_pred, self.n_targets)


def _add_highway(out: Tensor, highway: Highway | None, x: Tensor) -> Tensor:
    """``out`` plus the highway's linear map of ``x`` (which must hold the model's ``n_obs``
    frames) when the model has one."""
    if highway is None:
        return out
    return out + highway(x)[:, : out.shape[1]]  # the steps ``out`` holds


def _check_last(t: Tensor, dim: int, size: int, name: str) -> None:
    if t.dim() != dim or t.shape[-1] != size:
        raise ValueError(f"{name} must have {dim} axes, last of size {size}; got {tuple(t.shape)}")


# name -> (class, arguments fixed by the name)
MODELS: dict[str, tuple[type[nn.Module], dict[str, Any]]] = {
    "lstm_12": (Seq2Seq, {"n_cameras": 0}),
    "lstm_front": (Seq2Seq, {"n_cameras": 1}),
    "lstm_all": (Seq2Seq, {"n_cameras": 5}),
    "lstm_front_roi": (Seq2Seq, {"n_cameras": len(ROI_REGIONS)}),
    "nn": (DenseNN, {}),
    "cnn": (CNN, {}),
    "nn_cnn": (NNCNN, {}),
    "cnn_encoder": (CNNEncoder, {}),
}


def has_highway(name: str) -> bool:
    """Whether model ``name`` can carry a ``Highway`` (its class takes ``highway``); False for
    a name that is not a torch model."""
    return name in MODELS and "highway" in inspect.signature(MODELS[name][0]).parameters


def build_model(name: str, **arch_args: Any) -> nn.Module:
    """Build model ``name`` (a key of ``MODELS``) with ``arch_args`` overriding its defaults.

    The fully resolved arguments (defaults included, so a later change of a default cannot
    change what an old checkpoint rebuilds) go into ``model.arch = {"name": name, ...}``.
    Tuples are stored as lists so the dict is plain JSON; they are converted back here.
    """
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; one of {list(MODELS)}")
    cls, fixed = MODELS[name]
    clash = sorted(k for k in set(arch_args) & set(fixed) if arch_args[k] != fixed[k])
    if clash:
        raise ValueError(f"{name} fixes {clash}; use another model name to change them")
    params = inspect.signature(cls).parameters
    unknown = sorted(set(arch_args) - set(params))
    if unknown:
        raise ValueError(f"unknown arguments for {name}: {unknown}; known: {list(params)}")
    kwargs = {k: p.default for k, p in params.items()} | fixed | arch_args
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in kwargs.items()}
    model = cls(**kwargs)
    model.arch = {"name": name} | {k: list(v) if isinstance(v, tuple) else v
                                   for k, v in kwargs.items()}  # fmt: skip
    return model
