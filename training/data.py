"""A built dataset → training tensors, made once per dataset and indexed per batch.

Everything an epoch reads lives in a few tensors built here, once:

- per split: ``x`` (W, T, F) normalised inputs, ``y`` (W, P, K) targets in m/s^2 (unscaled),
  ``obs`` (W, T) int64 rows of the dataset's ``frame_keys`` of each window's observed frames;
- per frame (rows of ``frame_keys``): ``emb`` (N, C, D) float32 embeddings of C cameras in the
  fixed order of ``feature_store.schema.CAMERAS`` (standardised with statistics of the
  training frames), and ``img`` (N, 3, H, W) uint8 FRONT previews resized to one size.

Wide embeddings (a ResNet's 512 or 2048) are reduced once, here, to ``EMB_COMPONENTS``
principal components of the standardised training-frame vectors (then standardised again):
the camera channels' first layer would otherwise project D-wide vectors of every frame of
every window at every step, which alone made ``lstm_all`` several times slower than
``lstm_12`` on a CPU. The projection travels in the checkpoint (``Tensors.emb_prep``).

The crop encoder's tensors (``with_crops``, training/crop_encoder.py) add ``crops``: per region
of the FRONT image an (M + 1, 3, h, w) uint8 array of the crops at the last observed frame of
the training and validation windows, decoded as the embedding decodes them, and
``crop_index`` (N, R) into them (0: a blank crop, the region absent).

A batch is then pure tensor indexing: ``emb[obs[idx]]`` (B, T, C, D) and
``img[obs[idx, -1]]`` (B, 3, H, W), the last observed frame's image. No Python loop over
windows, and overlapping windows share one embedding per frame instead of one per window.

Embeddings and previews are joined by (segment, timestamp_micros[, camera]) from the store's
``embeddings`` and ``images`` views. A window whose observed frames lack a needed embedding or
image is dropped, and the count is kept in ``Tensors.dropped`` (never zero-filled).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import torch
from torch import Tensor

from feature_store import catalog
from feature_store import embeddings as emb_store
from feature_store.datasets import BuiltDataset
from feature_store.recipes import DATASET_SPLITS
from feature_store.regions import REGIONS
from training.models import Normalizer

log = logging.getLogger("drivecast.train")

EMB_COMPONENTS = 64  # embeddings wider than this are reduced to this many principal components
IMG_HW = (96, 144)  # (H, W) the CNN baselines' input: FRONT previews resized to this
EmbedFn = Callable[[list[bytes]], np.ndarray]  # N JPEGs -> (N, D) float32


@dataclass
class Split:
    """One split's windows: ``x`` (W, T, F) normalised, ``y`` (W, P, K) m/s^2, ``obs`` (W, T)
    frame rows, ``segment`` (W,) str, ``x_raw`` (W, T, F) the unnormalised inputs."""

    x: Tensor
    y: Tensor
    obs: Tensor
    segment: np.ndarray
    x_raw: np.ndarray

    def __len__(self) -> int:
        return len(self.y)


@dataclass
class Tensors:
    """Training tensors of one dataset (see the module docstring)."""

    dataset: BuiltDataset
    splits: dict[str, Split]
    x_norm: Normalizer
    cameras: tuple[str, ...] = ()
    embedding_model_id: str | None = None
    emb: Tensor | None = None  # (N, C, D) standardised
    emb_prep: EmbeddingPrep | None = None
    img: Tensor | None = None  # (N, 3, H, W) uint8
    jpegs: np.ndarray | None = None  # (N, C) object: preview JPEG bytes (no-cache mode)
    embed_fn: EmbedFn | None = None  # no-cache mode: embeds JPEGs per batch
    dropped: dict[str, int] = field(default_factory=dict)  # windows dropped per split
    crops: tuple[Tensor, ...] | None = None  # per region: (M + 1, 3, h, w) uint8, 0: blank
    crop_index: Tensor | None = None  # (N, R) int64 into ``crops`` per frame row, 0: absent

    @property
    def feature_names(self) -> list[str]:
        return self.dataset.feature_names

    @property
    def target_names(self) -> list[str]:
        return self.dataset.target_names

    @property
    def emb_dim(self) -> int:
        if self.emb is not None:
            return int(self.emb.shape[-1])
        if self.emb_prep is not None:
            return self.emb_prep.out_dim
        raise RuntimeError("these tensors carry no embeddings")

    def window_keys(self, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each window's ``segment`` (W,), and ``timestamp_micros`` (W,) int64 and
        ``frame_index`` (W,) int32 of its last observed frame."""
        s = self.splits[split]
        last = s.obs[:, -1].numpy()
        keys = self.dataset.frame_keys()
        ts = keys.column("timestamp_micros").to_numpy()[last].astype(np.int64)
        fi = keys.column("frame_index").to_numpy()[last].astype(np.int32)
        return s.segment, ts, fi

    def batch(self, split: str, idx: Tensor, inputs: Sequence[str]) -> dict[str, Tensor]:
        """The inputs ``inputs`` and ``y`` of windows ``idx`` (B,) of ``split``."""
        s = self.splits[split]
        out = {"y": s.y[idx]}  # (B, P, K)
        obs = s.obs[idx]  # (B, T)
        for name in inputs:
            if name == "x":
                out["x"] = s.x[idx]  # (B, T, F)
            elif name == "emb":
                out["emb"] = self._emb(obs)  # (B, T, C, D)
            elif name == "img":
                if self.img is None:
                    raise RuntimeError("these tensors carry no images")
                out["img"] = self.img[obs[:, -1]]  # (B, 3, H, W)
            elif name in ("crops", "present"):
                if self.crops is None or self.crop_index is None:
                    raise RuntimeError("these tensors carry no crops")
                ci = self.crop_index[obs[:, -1]]  # (B, R) the last observed frame's
                if name == "crops":
                    out[name] = [c[ci[:, r]] for r, c in enumerate(self.crops)]  # R x (B, 3, h, w)
                else:
                    out[name] = (ci > 0).float()  # (B, R)
            else:
                raise KeyError(f"unknown model input {name!r}")
        return out

    def _emb(self, obs: Tensor) -> Tensor:
        if self.embed_fn is None:
            if self.emb is None:
                raise RuntimeError("these tensors carry no embeddings")
            return self.emb[obs]  # (B, T, C, D)
        # No-cache mode: what a naive pipeline does, every image of every window, every batch.
        assert self.jpegs is not None and self.emb_prep is not None
        b, t = obs.shape
        c = len(self.cameras)
        jpegs = self.jpegs[obs.numpy()].reshape(-1).tolist()  # B*T*C JPEGs
        vec = self.embed_fn(jpegs).reshape(b, t, c, -1)  # (B, T, C, D)
        return torch.from_numpy(self.emb_prep.transform(vec))  # (B, T, C, D')


@dataclass
class EmbeddingPrep:
    """Standardise (``norm``), optionally project onto principal components (``components``
    (D, D')), standardise again (``out_norm``); all fitted on training frames only. An absent
    vector (a region not in view: NaN) is left out of the fit and prepared as zeros, the
    training mean, which is what camera-channel dropout shows the model."""

    norm: Normalizer
    components: np.ndarray | None = None
    out_norm: Normalizer | None = None

    @property
    def out_dim(self) -> int:
        return len(self.norm.mean) if self.components is None else self.components.shape[1]

    @classmethod
    def fit(cls, vectors: np.ndarray, max_dim: int = EMB_COMPONENTS) -> EmbeddingPrep:
        """Fit on training vectors ``(n, D)`` (rows with a NaN: absent, left out)."""
        vectors = vectors[~np.isnan(vectors).any(axis=1)]
        norm = Normalizer().fit(vectors)
        if vectors.shape[-1] <= max_dim:
            return cls(norm)
        z = norm.transform(vectors.astype(np.float32)).astype(np.float64)  # (n, D)
        _, _, vt = np.linalg.svd(z - z.mean(0), full_matrices=False)
        # contiguous, as it is when read back from a checkpoint: the same BLAS path, same bits
        comps = np.ascontiguousarray(vt[:max_dim].T, dtype=np.float32)  # (D, D')
        return cls(norm, comps, Normalizer().fit(z.astype(np.float32) @ comps))

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        """``(..., D)`` → ``(..., D')`` float32; a vector with a NaN (absent) → zeros."""
        vectors = vectors.astype(np.float32, copy=False)
        absent = np.isnan(vectors).any(axis=-1)  # (...)
        z = self.norm.transform(np.where(absent[..., None], 0.0, vectors).astype(np.float32))
        if self.components is not None:
            z = self.out_norm.transform(z @ self.components)
        z[absent] = 0.0
        return z

    def state_dict(self) -> dict[str, Any]:
        """Plain lists (JSON-able), for checkpoint metadata."""
        return {
            "norm": self.norm.state_dict(),
            "components": None if self.components is None else self.components.tolist(),
            "out_norm": None if self.out_norm is None else self.out_norm.state_dict(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> EmbeddingPrep:
        comps = state["components"]
        out = state["out_norm"]
        return cls(
            Normalizer.from_state_dict(state["norm"]),
            None if comps is None else np.asarray(comps, np.float32),
            None if out is None else Normalizer.from_state_dict(out),
        )


def _segments(dataset: BuiltDataset, split: str) -> np.ndarray:
    return np.asarray(dataset.window_keys(split)["segment"], dtype=object)


def frame_table(dataset: BuiltDataset) -> pa.Table:
    """``frame_keys`` with a ``row`` column (its row number), for joins in DuckDB."""
    keys = dataset.frame_keys().select(["segment", "timestamp_micros"])
    return keys.append_column("row", pa.array(np.arange(keys.num_rows, dtype=np.int64)))


def needed_rows(dataset: BuiltDataset) -> np.ndarray:
    """Sorted frame rows that are an observed frame of some window, any split."""
    past = dataset.manifest["params"]["past"]
    parts = [dataset.rows(s)[:, :past].ravel() for s in DATASET_SPLITS]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)


def load_embeddings(
    store: str, dataset: BuiltDataset, model_id: str, cameras: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """``(emb (N, C, D) float32, present (N, C) bool)`` of ``model_id`` for each frame row."""
    n = dataset.frame_keys().num_rows
    cam_index = {c: i for i, c in enumerate(cameras)}
    with catalog.connect(store) as con:
        con.register("_frames", frame_table(dataset))
        t = con.sql(
            """SELECT f.row, e.camera, e.embedding
               FROM _frames f JOIN embeddings e USING (segment, timestamp_micros)
               WHERE e.model_id = ? AND list_contains(?, e.camera)""",
            params=[model_id, list(cameras)],
        ).to_arrow_table()
    present = np.zeros((n, len(cameras)), bool)
    if t.num_rows == 0:
        return np.zeros((n, len(cameras), 0), np.float32), present
    flat = t.column("embedding").combine_chunks()
    dims = np.unique(pa.compute.list_value_length(flat).to_numpy())
    if len(dims) != 1:
        raise ValueError(f"embeddings of {model_id!r} have several widths: {dims.tolist()}")
    vec = flat.flatten().to_numpy().astype(np.float32).reshape(t.num_rows, int(dims[0]))
    rows = t.column("row").to_numpy()
    cams = np.array([cam_index[c] for c in t.column("camera").to_pylist()], np.int64)
    emb = np.zeros((n, len(cameras), int(dims[0])), np.float32)
    emb[rows, cams] = vec  # (N, C, D)
    present[rows, cams] = True
    return emb, present


def store_cameras(store: str, dataset: BuiltDataset) -> frozenset[str]:
    """The cameras whose images of ``dataset``'s segments the store holds (an ETL with
    ``--cameras FRONT --no-previews`` keeps only FRONT's): a camera model can read only these."""
    segments = sorted(set(dataset.frame_keys().column("segment").to_pylist()))
    with catalog.connect(store) as con:
        rows = con.execute(
            "SELECT DISTINCT camera FROM images WHERE list_contains(?, segment)", [segments]
        ).fetchall()
    return frozenset(r[0] for r in rows)


def store_regions(store: str, dataset: BuiltDataset) -> frozenset[str]:
    """The region channels (``FRONT.lead``, ...) the store holds crops of for ``dataset``'s
    segments (``drivecast etl --regions``): a ``-roi`` model can read only these."""
    segments = sorted(set(dataset.frame_keys().column("segment").to_pylist()))
    with catalog.connect(store) as con:
        rows = con.execute(
            "SELECT DISTINCT camera || ? || region FROM regions WHERE list_contains(?, segment)",
            [emb_store.REGION_SEP, segments],
        ).fetchall()
    return frozenset(r[0] for r in rows)


def decode_crops(jpegs: Sequence[bytes], names: Sequence[str]):
    """Region crops decoded as their embedding decodes them (``decode_native``: full size,
    RGB): ``(images, ok, errors)``, the (3, h, w) uint8 arrays of those that decode, their
    input positions, and one ``ImageDecodeError`` per crop that does not, in input order."""
    from pipelines.embedding.decode import ImageDecodeError, decode_native

    images, ok, errors = [], [], []
    for i, (data, name) in enumerate(zip(jpegs, names, strict=True)):
        try:
            images.append(decode_native(data, 0, name).transpose(2, 0, 1))
            ok.append(i)
        except ImageDecodeError as exc:
            errors.append(exc)
    return images, ok, errors


def load_crops(
    store: str, dataset: BuiltDataset, channels: Sequence[str], rows: np.ndarray
) -> tuple[tuple[np.ndarray, ...], np.ndarray, int]:
    """The region crops (``channels``: ``FRONT.lead``, ...) of frame ``rows``, decoded as the
    embedding decodes them (``decode_native``: full size, RGB): ``(crops, index, failed)``,
    per channel an (M + 1, 3, h, w) uint8 array whose entry 0 is blank, ``index`` (N, C)
    int64 into them per frame row (0: no crop there) and how many crops did not decode (they
    count as absent; the ETL's embedding gives each a dead letter)."""
    n = dataset.frame_keys().num_rows
    frames = frame_table(dataset).take(pa.array(np.asarray(rows, np.int64)))
    with catalog.connect(store) as con:
        con.register("_frames", frames)
        t = con.sql(
            """SELECT f.row, r.camera || ? || r.region AS channel, r.jpeg
               FROM _frames f JOIN regions r USING (segment, timestamp_micros)
               WHERE list_contains(?, r.camera || ? || r.region) ORDER BY f.row""",
            params=[emb_store.REGION_SEP, list(channels), emb_store.REGION_SEP],
        ).to_arrow_table()
    index = np.zeros((n, len(channels)), np.int64)
    row_of = t.column("row").to_numpy()
    chan = np.asarray(t.column("channel").to_pylist(), dtype=object)
    jpegs = t.column("jpeg").to_pylist()
    crops, failed = [], 0
    for c, name in enumerate(channels):
        mine = np.flatnonzero(chan == name)
        images, ok, errors = decode_crops([jpegs[i] for i in mine], [name] * len(mine))
        index[row_of[mine[ok]], c] = np.arange(1, len(ok) + 1)  # entry 0 is the blank crop
        failed += len(errors)
        region = REGIONS[name.partition(emb_store.REGION_SEP)[2]]
        shape = images[0].shape if images else (3, region.height_px, region.width_px)
        crops.append(np.stack([np.zeros(shape, np.uint8), *images]))
    return tuple(crops), index, failed


def with_crops(t: Tensors, store: str, channels: Sequence[str], splits=("train", "val")):
    """``t`` with the crops of ``channels`` at the last observed frame of ``splits``' windows
    (a batch's ``crops`` and ``present``: the crop encoder's inputs, training/crop_encoder.py)."""
    rows = [t.splits[s].obs[:, -1].numpy() for s in splits]
    crops, index, failed = load_crops(store, t.dataset, channels, np.unique(np.concatenate(rows)))
    if failed:
        log.warning(f"{failed} crops do not decode: taken as absent")
    return dataclasses.replace(
        t, crops=tuple(torch.from_numpy(c) for c in crops), crop_index=torch.from_numpy(index)
    )


def load_previews(
    store: str, dataset: BuiltDataset, cameras: Sequence[str], rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(jpegs (N, C) object, present (N, C) bool)``: each frame row's preview JPEG bytes per
    camera (None where absent); ``rows`` limits the fetch to those frame rows."""
    n = dataset.frame_keys().num_rows
    frames = frame_table(dataset)
    if rows is not None:
        frames = frames.take(pa.array(rows))
    cam_index = {c: i for i, c in enumerate(cameras)}
    with catalog.connect(store) as con:
        con.register("_frames", frames)
        t = con.sql(
            """SELECT f.row, i.camera, i.preview_jpeg
               FROM _frames f JOIN images i USING (segment, timestamp_micros)
               WHERE list_contains(?, i.camera)""",
            params=[list(cameras)],
        ).to_arrow_table()
    jpegs = np.full((n, len(cameras)), None, dtype=object)
    r = t.column("row").to_numpy()
    c = np.array([cam_index[x] for x in t.column("camera").to_pylist()], np.int64)
    jpegs[r, c] = t.column("preview_jpeg").to_pylist()
    return jpegs, jpegs != None  # noqa: E711 (elementwise on an object array)


def decode_previews(jpegs: Sequence[bytes], hw: tuple[int, int] = IMG_HW) -> np.ndarray:
    """JPEG previews → (N, 3, H, W) uint8 RGB, each resized (stretched) to ``hw``."""
    out = np.empty((len(jpegs), 3, *hw), np.uint8)
    for i, data in enumerate(jpegs):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"preview {i} does not decode")
        small = cv2.resize(bgr, hw[::-1], interpolation=cv2.INTER_AREA)  # (H, W, 3) BGR
        out[i] = cv2.cvtColor(small, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)
    return out


def build_tensors(
    dataset: BuiltDataset,
    store: str | None = None,
    embedding_model_id: str | None = None,
    cameras: Sequence[str] = (),
    images: bool = False,
    embed_fn: EmbedFn | None = None,
    emb_prep: EmbeddingPrep | None = None,
    x_norm: Normalizer | None = None,
) -> Tensors:
    """Tensors of ``dataset``; with ``cameras`` the embeddings of ``embedding_model_id``
    (from ``store``) of those camera partitions (``ModelSpec.channels``), with ``images`` the
    FRONT previews. ``embed_fn`` selects the no-cache mode: previews are kept as JPEG bytes
    and embedded per batch (the benchmark's naive pipeline); the normaliser is still fitted
    on cached training embeddings when present, else on one pass of ``embed_fn`` over the
    training frames. ``emb_prep`` reuses a fitted embedding preparation (a checkpoint's) and
    ``x_norm`` a fitted input normaliser, instead of fitting them on the training split. A
    region's channel (``FRONT.lead``) may be absent from a frame (no front car in view): its
    vector is NaN there, zeros once prepared (``EmbeddingPrep``); a camera's must be present,
    else the window is dropped."""
    past = dataset.manifest["params"]["past"]
    n = dataset.frame_keys().num_rows
    ok = np.ones(n, bool)  # frame rows with every needed input
    cameras = tuple(cameras)
    emb = present = jpegs = None
    if cameras:
        if store is None or embedding_model_id is None:
            raise ValueError("camera models need a store and an embedding model id")
        if embed_fn is None:
            emb, present = load_embeddings(store, dataset, embedding_model_id, cameras)
        else:
            jpegs, present = load_previews(store, dataset, cameras, needed_rows(dataset))
        optional = np.array([emb_store.REGION_SEP in c for c in cameras])
        if optional.any() and (emb is None or not present[:, optional].any()):
            raise ValueError(
                f"the store {store} holds no region vectors under {embedding_model_id}: run "
                "drivecast etl with --regions (and the same embedding settings)"
            )
        if emb is not None:
            emb[~present & optional] = np.nan  # an absent region
        ok &= present[:, ~optional].all(axis=1)
    img = None
    if images:
        if store is None:
            raise ValueError("image models need a store")
        front, have = load_previews(store, dataset, ("FRONT",), needed_rows(dataset))
        if not have.any():
            raise ValueError(
                f"the store {store} holds no FRONT previews: image models need an ETL run with "
                "previews (the default) or with --cameras FRONT|all"
            )
        ok &= have[:, 0]
        img_np = np.zeros((n, 3, *IMG_HW), np.uint8)
        rows = np.flatnonzero(have[:, 0])
        img_np[rows] = decode_previews(front[rows, 0].tolist())
        img = torch.from_numpy(img_np)

    splits: dict[str, Split] = {}
    dropped: dict[str, int] = {}
    for split in DATASET_SPLITS:
        x, y = dataset.numpy(split)
        obs = dataset.rows(split)[:, :past]  # (W, T)
        keep = ok[obs].all(axis=1)
        dropped[split] = int((~keep).sum())
        splits[split] = Split(
            x=torch.empty(0), y=torch.from_numpy(np.ascontiguousarray(y[keep])),
            obs=torch.from_numpy(np.ascontiguousarray(obs[keep])),
            segment=_segments(dataset, split)[keep], x_raw=np.ascontiguousarray(x[keep]),
        )  # fmt: skip
    if len(splits["train"]) == 0 and x_norm is None:
        raise ValueError(
            f"dataset {dataset.dataset_id} has no usable training window "
            f"(windows per split: {dataset.counts}; dropped for missing inputs: {dropped})"
        )
    x_norm = x_norm or Normalizer().fit(splits["train"].x_raw)
    for s in splits.values():
        s.x = torch.from_numpy(x_norm.transform(s.x_raw))  # (W, T, F)

    t = Tensors(dataset, splits, x_norm, cameras, embedding_model_id, dropped=dropped, img=img)
    if cameras:
        train_rows = np.unique(splits["train"].obs.numpy())
        if emb is not None:
            d = emb.shape[-1]
            t.emb_prep = emb_prep or EmbeddingPrep.fit(emb[train_rows].reshape(-1, d))
            t.emb = torch.from_numpy(t.emb_prep.transform(emb))  # (N, C, D')
        else:
            assert jpegs is not None and embed_fn is not None
            if emb_prep is None:
                sample = embed_fn(jpegs[train_rows].reshape(-1).tolist())  # (n*C, D)
                emb_prep = EmbeddingPrep.fit(sample)
            t.emb_prep, t.jpegs, t.embed_fn = emb_prep, jpegs, embed_fn
    return t


def restrict_train(t: Tensors, segments: Collection[str]) -> Tensors:
    """``t`` with its train split cut to the windows of ``segments`` (a learning curve's
    subset) and the input normaliser refitted on those windows, as ``build_tensors`` fits it on
    the whole train split: every split's ``x`` is normalised again with it, so a model fitted
    on the subset has seen no statistic of the left-out training segments. The other splits
    keep all their windows (their targets and frame rows shared, not copied).

    ValueError when a segment has no train window, and for camera tensors, whose embedding
    preparation was fitted on every training frame (rebuild them instead)."""
    if t.emb_prep is not None:
        raise ValueError(
            "camera tensors: their embedding preparation was fitted on the whole train split; "
            "build tensors of the subset instead"
        )
    tr = t.splits["train"]
    wanted = set(segments)
    if not wanted:
        raise ValueError("name at least one training segment")
    missing = sorted(wanted - set(tr.segment.tolist()))
    if missing:
        raise ValueError(f"no train window of segment(s) {', '.join(missing[:5])}")
    idx = np.flatnonzero(np.isin(tr.segment, list(wanted)))
    x_raw = np.ascontiguousarray(tr.x_raw[idx])
    x_norm = Normalizer().fit(x_raw)
    keep = torch.from_numpy(idx)
    splits = dict(t.splits)  # the same order of splits
    splits["train"] = Split(x=tr.x, y=tr.y[keep], obs=tr.obs[keep], segment=tr.segment[idx],
                            x_raw=x_raw)  # fmt: skip
    for name, s in splits.items():
        splits[name] = dataclasses.replace(s, x=torch.from_numpy(x_norm.transform(s.x_raw)))
    return dataclasses.replace(t, splits=splits, x_norm=x_norm)
