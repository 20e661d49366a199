"""Frozen torchvision ResNet backbones: their spec, weights, model id and per-process cache.

The embedding is the penultimate layer: layer4's output after global average pooling, i.e. the
vector the classifier (``fc``) would read; 512-d for resnet18, 2048-d for resnet50/152. The
``fc`` layer is replaced by an identity, so the model returns (B, D) directly.

Weights:
- ``imagenet``: torchvision's recommended ImageNet weights (the enum's DEFAULT, e.g.
  ``ResNet50_Weights.IMAGENET1K_V2``), fetched through torchvision's weights API, which reads
  ``<torch.hub.get_dir()>/checkpoints/<file>`` and downloads (hash-checked) only when absent.
- ``random``: torchvision's own initialisation under ``torch.manual_seed(seed)``; for tests and
  benchmarks, and labelled ``random-seed<N>`` in the model id so it never poses as pretrained.
- any other value: a path to a state dict file (``torch.save(model.state_dict(), PATH)``), keyed
  by the SHA-256 of its bytes. ``fc.*`` entries are ignored (so fine-tuned heads of any size
  load); every backbone tensor must match.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import torch
import torchvision
from torch import nn

from pipelines.embedding.ids import (  # noqa: F401 (re-exported)
    FEATURE_DIMS,
    IMAGENET_WEIGHTS,
    PREPROCESS_VERSION,
    EmbeddingSpec,
    WeightsUnavailable,
    file_sha256,
    model_id,
    preprocess_tag,
    weights_tag,
)


def imagenet_weights(model: str) -> torchvision.models.WeightsEnum:
    """torchvision's recommended ImageNet weights for ``model`` (its enum's DEFAULT)."""
    weights = torchvision.models.get_model_weights(model).DEFAULT
    if weights.name != IMAGENET_WEIGHTS[model]:
        raise AssertionError(
            f"torchvision's default {model} weights are {weights.name}, ids.py names "
            f"{IMAGENET_WEIGHTS[model]}: update IMAGENET_WEIGHTS"
        )
    return weights


def imagenet_cache_path(model: str) -> Path:
    """Where torchvision looks for (and would download) ``model``'s ImageNet weights."""
    url = imagenet_weights(model).url
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(url)


def _offline_message(spec: EmbeddingSpec, exc: BaseException) -> str:
    w = imagenet_weights(spec.model)
    return (
        f"ImageNet weights {type(w).__name__}.{w.name} for {spec.model} are not in the torch "
        f"cache and could not be downloaded ({type(exc).__name__}: {exc}). Alternatives: "
        f"pre-seed the torch cache by copying {os.path.basename(w.url)} (from {w.url}) to "
        f"{imagenet_cache_path(spec.model)} (torch.hub.get_dir() is {torch.hub.get_dir()}; "
        "set TORCH_HOME to move it); or pass --weights PATH to a state dict file; or "
        "--weights random --seed N (seeded, labelled random in the model id; "
        "not pretrained, for tests and benchmarks only)."
    )


def _backbone_state_dict(spec: EmbeddingSpec) -> dict[str, torch.Tensor]:
    """The backbone tensors (no ``fc.*``) for an imagenet or path spec, on the CPU."""
    if spec.weights_kind == "imagenet":
        try:
            # torchvision's own path: cached file if present, else hash-checked download.
            state = imagenet_weights(spec.model).get_state_dict(
                progress=True, check_hash=True, weights_only=True, map_location="cpu"
            )
        except (OSError, RuntimeError) as exc:  # URLError is an OSError; bad hash RuntimeError
            raise WeightsUnavailable(_offline_message(spec, exc)) from exc
    else:
        try:
            state = torch.load(spec.weights, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError) as exc:
            raise WeightsUnavailable(f"cannot read state dict {spec.weights!r}: {exc}") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsUnavailable(
            f"{spec.weights!r} is not a state dict (save one with torch.save(model.state_dict()))"
        )
    return {k: v for k, v in state.items() if not k.startswith("fc.")}


def load_backbone(spec: EmbeddingSpec, device: torch.device | str = "cpu") -> nn.Module:
    """Build ``spec``'s ResNet, fc replaced by identity, eval mode, no grad: (B,3,H,W) -> (B,D).

    Always builds a fresh model; ``cached_backbone`` is the once-per-process entry point.
    """
    # fork_rng: seeding (and torchvision's init draws) must not disturb the caller's RNG.
    with torch.random.fork_rng(devices=[]):
        if spec.weights_kind == "random":
            torch.manual_seed(spec.seed)
            model = torchvision.models.get_model(spec.model, weights=None)
            model.fc = nn.Identity()
        else:
            state = _backbone_state_dict(spec)
            # Build on the meta device: no wasted random init, tensors come from the file.
            with torch.device("meta"):
                model = torchvision.models.get_model(spec.model, weights=None)
            model.fc = nn.Identity()
            try:
                model.load_state_dict(state, strict=True, assign=True)
            except RuntimeError as exc:
                raise WeightsUnavailable(
                    f"{spec.weights!r} does not fit {spec.model}: {exc}"
                ) from exc
    model.eval().requires_grad_(False)
    return model.to(device)


_MODELS: dict[tuple[str, str, str], nn.Module] = {}
_MODELS_LOCK = threading.Lock()


def cached_backbone(spec: EmbeddingSpec, device: torch.device | str = "cpu") -> nn.Module:
    """``load_backbone`` once per process per (architecture, weights, device).

    Beam calls ``DoFn.setup`` per DoFn instance, several per worker process; they share one
    model (eval-mode inference is safe to call from several threads). The lock keeps two
    threads from loading the same weights at once.
    """
    key = (spec.model, weights_tag(spec), str(torch.device(device)))
    with _MODELS_LOCK:
        if key not in _MODELS:
            _MODELS[key] = load_backbone(spec, device)
        return _MODELS[key]


def clear_model_cache() -> None:
    """Forget every cached model (tests; freeing GPU memory)."""
    with _MODELS_LOCK:
        _MODELS.clear()


def default_device() -> torch.device:
    """The GPU when one is present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
