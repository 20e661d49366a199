"""Validated request objects → the predictor's arrays, every client mistake named by location.

The request models (serving/schemas.py) already refuse unknown fields, wrong types and
non-finite numbers. What depends on the model is checked here: which features it needs, how
many frames, which cameras, the embedding width, whether a JPEG decodes. Each problem is one
``{"loc", "msg", "type"}`` item, as FastAPI's own 422 responses are.
"""

from __future__ import annotations

import base64
import binascii
import itertools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from serving.predictor import Predictor, smooth

CAMERA_FIELDS = ("embeddings", "images")
MAX_ERRORS = 20


class InputError(ValueError):
    """Client data the model cannot take: ``errors`` as FastAPI's validation items."""

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        super().__init__("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors))
        self.errors = errors[:MAX_ERRORS]


def problem(loc: tuple, msg: str, kind: str = "value_error") -> dict[str, Any]:
    return {"loc": list(loc), "msg": msg, "type": kind}


def decode_b64(text: str, loc: tuple, errors: list) -> bytes:
    """Strict base64 (an invalid character is an error, never silently dropped)."""
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        errors.append(problem(loc, "not valid base64"))
        return b""


@dataclass
class Arrays:
    """What ``Predictor.forward`` takes, for N instances."""

    x_raw: np.ndarray  # (N, past, F) smoothed float32
    emb: np.ndarray | None = None  # (N, past, C, D) raw vectors
    img: np.ndarray | None = None  # (N, 3, H, W) uint8
    smooth_s: float = 0.0  # seconds spent in the recipe's smoothing (the predictor's own work)


@dataclass
class _Jpeg:
    row: int
    camera: int
    frame: int
    data: bytes
    name: str


def _names(p: Predictor) -> str:
    return ", ".join(p.inputs)


def check_features(present: set[str], p: Predictor, loc: tuple, errors: list) -> None:
    """Missing and unknown features of one instance (or one session frame)."""
    if "x" in p.model_inputs and present == p.input_set:  # the usual request: one set compare
        return
    label = _label(p)
    if "x" not in p.model_inputs:
        for name in sorted(present):
            errors.append(problem((*loc, name), f"{label} reads no features", "extra_forbidden"))
        return
    for name in p.inputs:
        if name not in present:
            errors.append(problem((*loc, name), f"missing: {label} needs it", "missing"))
    for name in sorted(present - p.input_set):
        errors.append(
            problem((*loc, name), f"not an input of {label} (inputs: {_names(p)})",
                    "extra_forbidden")
        )  # fmt: skip


def _series_length(values: list[list[float]], p: Predictor, loc: tuple, errors: list) -> int:
    """L of an instance's feature series (``values`` in ``p.inputs`` order), checked equal
    and within min_history..history."""
    if not values:
        return 0
    length = len(values[0])
    lo, hi = p.past, p.history
    if lo <= length <= hi and all(len(v) == length for v in values):
        return length
    for name, v in zip(p.inputs, values, strict=True):
        n = len(v)
        if n != length:
            errors.append(
                problem(
                    (*loc, name),
                    f"{n} values, but {p.inputs[0]} has {length}: "
                    "every feature needs one value per frame",
                    "wrong_length",
                )
            )
        elif not lo <= n <= hi:
            errors.append(problem((*loc, name), f"{n} values; give {hi} frames of history "
                                  f"(fewer, down to {lo}, only where the run started later)",
                                  "wrong_length"))  # fmt: skip
    return length


def _label(p: Predictor) -> str:
    return f"{p.name}:{p.version}"


def camera_inputs(
    emb: dict[str, Any] | None, img: dict[str, Any] | None, p: Predictor, loc: tuple,
    errors: list,
) -> list[tuple[int, str, str, Any]]:  # fmt: skip
    """The camera inputs of one ``:predict`` instance or one session frame, checked against the
    model: none for a model that reads no camera; only the cameras it reads, each as
    embeddings or as images, not both; images only where this server can embed them; an image
    model, images only. ``emb`` and ``img`` map a camera to what was given for it (None: the
    field is absent). Returns ``(position in p.cameras, camera, field, given)`` for each camera
    the model reads that was given as it can take it; every other problem goes to ``errors``."""
    if not p.cameras:
        for f, given in zip(CAMERA_FIELDS, (emb, img), strict=True):
            if given is not None:
                errors.append(problem((*loc, f), f"{_label(p)} takes no camera input"))
        return []
    emb, img = emb or {}, img or {}
    for f, given in zip(CAMERA_FIELDS, (emb, img), strict=True):
        for cam in sorted(set(given) - set(p.cameras)):
            errors.append(problem((*loc, f, cam), f"{_label(p)} reads cameras {list(p.cameras)}"))
    image_model = "img" in p.model_inputs
    if image_model and emb:
        errors.append(problem((*loc, "embeddings"), f"{_label(p)} reads the FRONT image: send "
                              "images"))  # fmt: skip
    out = []
    for c, cam in enumerate(p.cameras):
        if cam in emb and cam in img:
            errors.append(problem((*loc, "images", cam), "give embeddings or images, not both"))
            continue
        field = "images" if cam in img or image_model else "embeddings"
        given = img.get(cam) if field == "images" else emb.get(cam)
        if given is None:
            errors.append(problem((*loc, "embeddings", cam), f"missing: {_label(p)} reads camera "
                                  f"{cam} (embeddings or images)", "missing"))  # fmt: skip
        elif field == "images" and p.images_unavailable:
            errors.append(problem((*loc, field, cam), f"this server cannot embed images for "
                                  f"{_label(p)}: {p.images_unavailable}"))  # fmt: skip
        else:
            out.append((c, cam, field, given))
    return out


def check_vector(vector: list[float], p: Predictor, loc: tuple, errors: list) -> bool:
    """Whether one raw camera vector has the width of the model's embedding model."""
    if len(vector) == p.emb_dim:
        return True
    errors.append(problem(loc, f"{len(vector)} numbers; {_label(p)}'s embedding model gives "
                          f"{p.emb_dim}", "wrong_length"))  # fmt: skip
    return False


def _camera_inputs(
    inst: Any, row: int, length: int, p: Predictor, loc: tuple, errors: list,
    vectors: np.ndarray | None, jpegs: list[_Jpeg],
) -> None:  # fmt: skip
    """Check one instance's embeddings/images; fill ``vectors`` (past, C, D) or queue JPEGs."""
    if not p.cameras and inst.embeddings is None and inst.images is None:
        return
    image_model = "img" in p.model_inputs
    for c, cam, field, frames in camera_inputs(inst.embeddings, inst.images, p, loc, errors):
        where = (*loc, field, cam)
        want = 1 if image_model else p.past
        allowed = {want, length} if length and not image_model else {want}
        if len(frames) not in allowed and not (image_model and frames):
            errors.append(problem(where, f"{len(frames)} frames; give {want} (the observed "
                                  "frames, oldest first)"
                                  + (f" or {length}, as the features" if length else ""),
                                  "wrong_length"))  # fmt: skip
            continue
        keep = frames[-want:]
        first = len(frames) - want
        for j, item in enumerate(keep):
            if field == "images":
                data = decode_b64(item, (*where, first + j), errors)
                name = ".".join(map(str, (*where, first + j)))
                jpegs.append(_Jpeg(row, c, j, data, name))
            elif check_vector(item, p, (*where, first + j), errors) and vectors is not None:
                vectors[j, c] = item


def instances_to_arrays(instances: list[Any], p: Predictor, preview_width: int | None) -> Arrays:
    """Validated ``Instance`` objects → ``Arrays``; ``InputError`` lists what is wrong."""
    errors: list[dict[str, Any]] = []
    n = len(instances)
    groups: dict[int, list[int]] = {}
    lengths = [0] * n
    emb = None
    if "emb" in p.model_inputs:
        emb = np.zeros((n, p.past, len(p.cameras), p.emb_dim), np.float32)
    jpegs: list[_Jpeg] = []
    series: list[list[list[float]]] = []  # per instance: (F, L) in p.inputs order
    needs_x = "x" in p.model_inputs
    for i, inst in enumerate(instances):
        loc = ("body", "instances", i)
        fields = inst.__dict__
        present = {
            k for k in inst.model_fields_set if k not in CAMERA_FIELDS and fields[k] is not None
        }
        before = len(errors)
        check_features(present, p, loc, errors)
        values = [fields[f] for f in p.inputs] if len(errors) == before and needs_x else []
        if values:
            lengths[i] = _series_length(values, p, loc, errors)
            groups.setdefault(lengths[i], []).append(i)
        series.append(values)
        _camera_inputs(inst, i, lengths[i], p, loc, errors,
                       None if emb is None else emb[i], jpegs)  # fmt: skip
        if len(errors) >= MAX_ERRORS:
            break
    if errors:
        raise InputError(errors)
    x_raw = np.zeros((n, p.past, len(p.inputs)), np.float32)
    smooth_s = 0.0
    for length, rows in groups.items():
        # (n, F, L) -> (n, L, F): one smoothing call per history length. fromiter over the
        # flattened lists: no nested-list walk to find the shape, which np.array does.
        flat = itertools.chain.from_iterable(itertools.chain.from_iterable(series[i] for i in rows))
        shape = (len(rows), len(p.inputs), length)
        block = np.fromiter(flat, np.float64, count=math.prod(shape)).reshape(shape)
        t0 = time.perf_counter()
        x_raw[rows] = smooth(block.transpose(0, 2, 1), p.recipe)
        smooth_s += time.perf_counter() - t0
    out = Arrays(x_raw, emb, smooth_s=smooth_s)
    if jpegs:
        _embed(jpegs, p, out, preview_width)
    return out


def _embed(jpegs: list[_Jpeg], p: Predictor, out: Arrays, preview_width: int | None) -> None:
    """Embed (or decode, for image models) every queued JPEG in one call."""
    from pipelines.embedding.decode import ImageDecodeError

    data, names = [j.data for j in jpegs], [j.name for j in jpegs]
    try:
        if "img" in p.model_inputs:
            img = p.decode_front(data, names, preview_width)  # (M, 3, H, W)
            out.img = np.zeros((len(out.x_raw), *img.shape[1:]), np.uint8)
            out.img[[j.row for j in jpegs]] = img
            return
        vec = p.encode(data, names)  # (M, D)
    except ImageDecodeError as exc:
        loc = exc.name.split(".")
        raise InputError([problem(tuple(_int(x) for x in loc), exc.reason)]) from exc
    if vec.shape[1] != p.emb_dim:
        raise RuntimeError(f"{p.embedding_model_id} gave {vec.shape[1]} dims, not {p.emb_dim}")
    for j, v in zip(jpegs, vec, strict=True):
        out.emb[j.row, j.frame, j.camera] = v


def _int(text: str) -> int | str:
    return int(text) if text.isdigit() else text
