"""Self-describing checkpoints: one file rebuilds the model, its normalisers and its provenance.

A checkpoint is a ``torch.save`` dict, readable with ``torch.load(weights_only=True)``:

- ``format`` / ``format_version``: ``"drivecast-checkpoint"`` / 1.
- ``kind`` (training/kinds.py): ``"torch"`` (a ``build_model`` model), ``"tree"`` (a
  ``TreeBaseline``), ``"idm"`` or ``"trivial"`` (a ``TrivialBaseline``: persist or zero).
- ``arch``: the model's resolved constructor arguments, ``{"name": ..., ...}``; for torch
  models ``build_model(**arch)`` rebuilds the module, so no outside config is needed.
- ``state``: torch: the ``state_dict``; tree: the joblib bytes as a uint8 tensor; idm: its
  fitted parameters; trivial: nothing (``arch`` is all of it).
- ``normalizer``: None, one ``Normalizer``'s state, or a dict of named ones (e.g. ``x``, ``emb``,
  ``y``), returned in the same form.
- ``meta``: the caller's JSON-able provenance: recipe, feature list, dataset id, code version,
  metrics... It is stored as given and returned as given.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import torch

from training.kinds import BY_NAME, Model, kind_of
from training.models import Normalizer

FORMAT = "drivecast-checkpoint"
FORMAT_VERSION = 1
Normalizers = Normalizer | Mapping[str, Normalizer] | None


def save_checkpoint(
    path: str | os.PathLike[str],
    model: Model,
    arch: Mapping[str, Any] | None = None,
    normalizer: Normalizers = None,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write ``model`` with its ``arch`` (default ``model.arch``), normalisers and ``meta``.

    For torch models the file is checked at save time, not at load time: ``arch`` must rebuild
    a module whose parameter names and shapes match ``model``'s.
    """
    arch = dict(model.arch if arch is None else arch)
    meta = dict(meta or {})
    try:
        json.dumps(meta)
        json.dumps(arch)
    except TypeError as exc:
        raise TypeError(f"arch and meta must be JSON-able: {exc}") from exc
    kind = kind_of(model)
    state = kind.state(model, arch)
    torch.save(
        {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind.name, "arch": arch,
         "state": state, "normalizer": _normalizer_state(normalizer), "meta": meta,
         "torch_version": str(torch.__version__)},
        path,
    )  # fmt: skip


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> tuple[Model, Normalizers, dict[str, Any]]:
    """Read a checkpoint → ``(model, normalizer, meta)``; torch models come back in eval mode."""
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{os.fspath(path)} is not a {FORMAT} file")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{os.fspath(path)}: format version {ckpt['format_version']}, "
                         f"this code reads {FORMAT_VERSION}")  # fmt: skip
    if ckpt["kind"] not in BY_NAME:
        raise ValueError(f"{os.fspath(path)}: unknown model kind {ckpt['kind']!r}")
    model = BY_NAME[ckpt["kind"]].rebuild(dict(ckpt["arch"]), ckpt["state"])
    return model, _normalizer_from_state(ckpt["normalizer"]), dict(ckpt["meta"])


def _normalizer_state(normalizer: Normalizers) -> dict[str, Any] | None:
    if normalizer is None:
        return None
    if isinstance(normalizer, Normalizer):
        return {"single": normalizer.state_dict()}
    return {"named": {k: n.state_dict() for k, n in normalizer.items()}}


def _normalizer_from_state(state: dict[str, Any] | None) -> Normalizers:
    if state is None:
        return None
    if "single" in state:
        return Normalizer.from_state_dict(state["single"])
    return {k: Normalizer.from_state_dict(s) for k, s in state["named"].items()}
