"""Train, evaluate and register every model of the paper's table on one built dataset.

``Session(options)`` builds (or finds) the dataset once, builds each kind of tensors once and
trains models by name (``MODELS``). Model names:

- ``idm`` (the IDM, fitted by least squares), ``nn``, ``xgboost``, ``lightgbm``, ``stacked``,
  ``lstm_12`` (numeric features only), ``cnn`` and ``nn_cnn`` (FRONT preview images);
- ``lstm_front`` / ``lstm_all``: + FRONT / all five cameras' ResNet embeddings: the ETL's
  vectors when the store holds them for every image needed, else the ETL's ResNet run by the
  trainer on the previews (``training/encoder.py``);
- ``lstm_front-cnnenc`` / ``lstm_all-cnnenc``: the same with the embeddings of the store-trained
  encoder (``cnn``'s body, registered as ``cnn_encoder``; trained first when absent).

The test split is read only after training, by ``_evaluate``; segments are checked disjoint.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from feature_store.datasets import BuiltDataset, build_dataset
from training import encoder as enc
from training.baselines import NAMES as TREES
from training.baselines import TreeBaseline
from training.checkpoint import load_checkpoint, save_checkpoint
from training.data import IMG_HW, EmbeddingPrep, Tensors, build_tensors, camera_list
from training.evaluate import check_disjoint, metrics
from training.idm import IDM
from training.models import build_model
from training.registry import Registry
from training.train import TrainConfig, fit, predict

MODELS = ("idm", "nn", "xgboost", "lightgbm", "stacked", "lstm_12", "cnn", "nn_cnn",
          "lstm_front", "lstm_all", "lstm_front-cnnenc", "lstm_all-cnnenc")  # fmt: skip
CNN_ENCODER = "cnn_encoder"
_CAMERAS = {"lstm_12": 0, "lstm_front": 1, "lstm_all": 5}


def log(msg: str) -> None:
    print(f"[drivecast train] {msg}", flush=True)


@dataclass(frozen=True)
class Options:
    """What a training session uses; ``quick`` shrinks models and epochs for tests."""

    store: str = "data/store"
    recipe: str = "corrected"
    models_dir: str = "data/models"
    datasets_dir: str | None = None  # default <store>/datasets
    quick: bool = False
    cell: str = "lstm"
    seed: int = 0
    epochs: int | None = None  # None: TrainConfig's (or quick's) default
    embedding_cache: bool = True
    resnet: str = "resnet18"  # when the trainer must embed previews itself
    resnet_weights: str = "random"
    resnet_image_size: int = 224
    threads: int | None = None
    tree_jobs: int = 1  # XGBoost / LightGBM / scikit-learn threads
    # Dropout on the camera models' embeddings (training only). 0.6 was chosen on the
    # validation split of a 36-segment world (docs/EXPERIMENTS.md): without it the camera
    # channels memorised the training segments and lost to lstm_12.
    cam_dropout: float = 0.6
    max_batches: int | None = None

    def train_config(self) -> TrainConfig:
        kw: dict[str, Any] = {"seed": self.seed, "max_batches": self.max_batches}
        if self.epochs is not None:
            kw["epochs"] = self.epochs
        return TrainConfig.quick(**kw) if self.quick else TrainConfig(**kw)


def conv_arch(o: Options) -> dict[str, Any]:
    """The image encoder's size (CNNEncoder's defaults unless quick)."""
    return {"embed_dim": 16, "channels": [8, 16, 16]} if o.quick else {}


def arch_for(base: str, t: Tensors, o: Options) -> dict[str, Any]:
    """Architecture arguments of torch model ``base`` on tensors ``t``."""
    f, k = len(t.feature_names), len(t.target_names)
    conv = conv_arch(o)
    if base in _CAMERAS:
        arch = {"n_features": f, "n_targets": k, "cell": o.cell, "hidden": 16 if o.quick else 128}
        if base != "lstm_12":
            arch |= {"emb_dim": t.emb_dim, "cam_proj": 8 if o.quick else 16,
                     "cam_hidden": 8 if o.quick else 16, "cam_dropout": o.cam_dropout}  # fmt: skip
        return arch
    if base == "nn":
        return {"n_features": f, "n_targets": k}
    if base == "cnn":
        return {"n_targets": k} | conv
    if base == "nn_cnn":
        return {"n_features": f, "n_targets": k} | conv
    raise ValueError(f"{base!r} is not a torch model")


def idm_inputs(t: Tensors, x_raw: np.ndarray) -> tuple[np.ndarray, ...]:
    """(speed, gap, closing, front_found) (W, T) from the recipe's raw inputs."""
    names = t.feature_names
    col = {n: x_raw[..., names.index(n)] for n in names}
    if "speed_long_mps" in col:  # corrected recipe (vehicle frame)
        return (col["speed_long_mps"], col["front_gap_m"], -col["front_rel_speed_long_mps"],
                col["front_found"] > 0.5)  # fmt: skip
    speed = np.hypot(col["vx"], col["vy"])  # paper recipe: global velocities, relative vf
    unit = np.stack([col["vx"], col["vy"]]) / np.maximum(speed, 1e-3)
    closing = -(col["vfx"] * unit[0] + col["vfy"] * unit[1])
    return speed, col["dx"], closing, col["dx"] != 0


def idm_predict(model: IDM, t: Tensors, x_raw: np.ndarray) -> np.ndarray:
    """IDM predictions in the recipe's target frame (paper: along the velocity direction)."""
    out = model.predict(*idm_inputs(t, x_raw))  # (W, P, K), longitudinal at [..., 0]
    if "vx" in t.feature_names:
        names = t.feature_names
        v = x_raw[:, -1, [names.index("vx"), names.index("vy")]]  # (W, 2)
        unit = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-3)
        along = out[..., 0].copy()
        out[..., 0], out[..., 1] = along * unit[:, None, 0], along * unit[:, None, 1]
    return out


@dataclass
class Session:
    """One dataset, its tensors, and the models trained on it."""

    options: Options
    dataset: BuiltDataset = field(init=False)
    registry: Registry = field(init=False)
    _tensors: dict[tuple, tuple[Tensors, float]] = field(default_factory=dict, init=False)
    embedding_reports: list[enc.CacheReport] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        o = self.options
        if o.threads:
            torch.set_num_threads(o.threads)
        self.dataset = build_dataset(o.store, o.recipe, out_dir=o.datasets_dir)
        self.registry = Registry(o.models_dir)
        log(f"dataset {self.dataset.dataset_id}: {self.dataset.counts} windows")

    # ----------------------------------------------------------------------------- inputs

    def embedding_model(self, kind: str, cameras: tuple[str, ...]):
        """``(model_id, embedder or None)`` for ``kind`` "resnet" or "cnnenc"; embedder None
        means the store's ETL vectors are used as they are."""
        if kind == "cnnenc":
            return self._store_cnn()
        for mid in enc.store_model_ids(self.options.store):
            plain = not mid.startswith(enc.STORE_CNN_PREFIX) and enc.PREVIEW_SUFFIX not in mid
            if plain and enc.coverage(self.options.store, self.dataset, mid, cameras) == 1.0:
                return mid, None
        from pipelines.embedding import EmbeddingSpec

        o = self.options
        spec = EmbeddingSpec(o.resnet, o.resnet_weights, o.seed, o.resnet_image_size)
        model = enc.PreviewResNet(spec)
        return model.model_id, model

    def _store_cnn(self):
        entry = self.registry.latest(CNN_ENCODER, self.dataset.dataset_id)
        if entry is None:
            self.train("cnn")
            entry = self.registry.latest(CNN_ENCODER, self.dataset.dataset_id)
        model, _, _ = load_checkpoint(entry.checkpoint)
        store_cnn = enc.StoreCNN(model, tuple(entry.meta()["image_hw"]))
        return store_cnn.model_id, store_cnn

    def tensors(self, n_cameras: int = 0, images: bool = False, kind: str = "resnet"):
        """``(Tensors, embedding seconds)``, built once per kind of input."""
        key = (n_cameras, images, kind if n_cameras else "")
        if key in self._tensors:
            return self._tensors[key][0], 0.0, self._tensors[key][1]
        t0 = time.perf_counter()
        emb_s, mid, embed_fn = 0.0, None, None
        if n_cameras:
            cameras = camera_list(n_cameras)
            mid, model = self.embedding_model(kind, cameras)
            if model is not None and self.options.embedding_cache:
                rep = enc.ensure_embeddings(self.options.store, self.dataset, model, cameras)
                self.embedding_reports.append(rep)
                log(rep.line())
                emb_s = rep.seconds
            if not self.options.embedding_cache:
                if model is None:  # ETL vectors cannot be recomputed from the store
                    mid, model = self.embedding_model_preview()
                embed_fn = model.embed_jpegs
        t = build_tensors(self.dataset, self.options.store, mid, n_cameras, images, embed_fn)
        if any(t.dropped.values()):
            log(f"windows dropped for missing embeddings or images: {t.dropped}")
        data_s = time.perf_counter() - t0 - emb_s
        self._tensors[key] = (t, data_s)
        return t, emb_s, data_s

    def embedding_model_preview(self):
        from pipelines.embedding import EmbeddingSpec

        o = self.options
        model = enc.PreviewResNet(EmbeddingSpec(o.resnet, o.resnet_weights, o.seed,
                                                o.resnet_image_size))  # fmt: skip
        return model.model_id, model

    # ----------------------------------------------------------------------------- training

    def train_all(self, names: tuple[str, ...] = MODELS) -> list:
        return [self.train(n) for n in names]

    def train(self, name: str):
        """Train, evaluate on test, and register model ``name``; returns its registry Entry."""
        if name not in MODELS:
            raise ValueError(f"unknown model {name!r}; one of {list(MODELS)}")
        base, _, kind = name.partition("-")
        kind = kind or "resnet"
        o = self.options
        n_cam = _CAMERAS.get(base, 0)
        t, emb_s, data_s = self.tensors(n_cam, base in ("cnn", "nn_cnn"), kind)
        s_train = set(t.splits["train"].segment) | set(t.splits["val"].segment)
        log(f"training {name} on {len(t.splits['train'])} windows")
        start = time.perf_counter()
        meta: dict[str, Any] = {
            "dataset_id": self.dataset.dataset_id, "dataset_path": self.dataset.path,
            "recipe": self.dataset.recipe.name, "recipe_id": self.dataset.recipe.recipe_id,
            "feature_names": t.feature_names, "target_names": t.target_names,
            "cameras": list(t.cameras), "embedding_model_id": t.embedding_model_id,
            "embedding_cache": o.embedding_cache, "options": asdict(o),
            "train_segments": sorted(set(t.splits["train"].segment)),
            "val_segments": sorted(set(t.splits["val"].segment)),
            "dropped_windows": t.dropped,
        }  # fmt: skip
        history = None
        cfg = o.train_config()
        norms: dict[str, Any] = {"x": t.x_norm}
        if base == "idm":
            model: Any = IDM().fit(*idm_inputs(t, t.splits["train"].x_raw), t.splits["train"].y)
            pred = idm_predict(model, t, t.splits["test"].x_raw)
        elif base in TREES:
            # OpenMP threads busy-wait: on a shared 2-core machine one thread was 5-10x faster.
            model = TreeBaseline(base, quick=o.quick, seed=o.seed, n_jobs=o.tree_jobs)
            tr, va = t.splits["train"], t.splits["val"]
            val = (va.x.numpy(), va.y.numpy()) if len(va) else (None, None)
            model.fit(tr.x.numpy(), tr.y.numpy(), *val)
            pred = model.predict(t.splits["test"].x.numpy())
        else:
            torch.manual_seed(o.seed)
            model = build_model(base, **arch_for(base, t, o))
            y_norm, history = fit(model, t, cfg)
            norms["y"] = y_norm
            meta["train_config"] = asdict(cfg)
            meta["history"] = history.to_dict()
            if t.emb_prep is not None:
                meta["emb_prep"] = t.emb_prep.state_dict()
            if base in ("cnn", "nn_cnn"):
                meta["image_hw"] = list(IMG_HW)
            pred = predict(model, t, "test", y_norm)
        fit_s = time.perf_counter() - start
        epochs = history.epochs if history else None
        meta["timing"] = {
            "fit_seconds": fit_s, "embedding_seconds": emb_s, "data_seconds": data_s,
            "epochs": epochs, "seconds_per_epoch": (history.seconds / epochs) if epochs else None,
        }  # fmt: skip
        test = t.splits["test"]
        check_disjoint(test.segment, s_train)
        meta["test_segments"] = sorted(set(test.segment))
        m = metrics(pred, test.y.numpy())
        with self.registry.draft(name) as d:
            save_checkpoint(d.checkpoint, model, normalizer=norms, meta=meta)
            d.write_metrics(m)
            d.write_predictions(pred, test.y.numpy())
            entry = self.registry.commit(d, meta)
        log(f"{name} {entry.version}: MAE x {m['mae_x']:.4f} y {m['mae_y']:.4f} "
            f"({fit_s:.1f} s{f', {epochs} epochs' if epochs else ''})")  # fmt: skip
        if base == "cnn":
            self._register_encoder(model, meta)
        return entry

    def _register_encoder(self, cnn, meta: dict[str, Any]) -> None:
        e = build_model(CNN_ENCODER, **conv_arch(self.options))
        e.load_state_dict(cnn.encoder.state_dict())
        store_cnn = enc.StoreCNN(e)
        keep = ("dataset_id", "dataset_path", "recipe", "train_segments", "val_segments")
        m = {k: meta[k] for k in keep} | {
            "embedding_model_id": store_cnn.model_id, "image_hw": list(IMG_HW),
            "trained_as": "penultimate layer of the cnn baseline, training segments only",
        }  # fmt: skip
        with self.registry.draft(CNN_ENCODER) as d:
            save_checkpoint(d.checkpoint, e, meta=m)
            entry = self.registry.commit(d, m)
        log(f"registered {CNN_ENCODER} {entry.version} as embedding model {store_cnn.model_id}")


def evaluate_entry(entry, store: str) -> dict[str, Any]:
    """Re-evaluate a registered model on its dataset's test split from its checkpoint alone
    (plus the store, for embeddings and images); rewrites metrics.json."""
    from feature_store.datasets import load_dataset

    model, norms, meta = load_checkpoint(entry.checkpoint)
    ds = load_dataset(meta["dataset_path"])
    n_cam = len(meta.get("cameras") or [])
    prep = EmbeddingPrep.from_state_dict(meta["emb_prep"]) if meta.get("emb_prep") else None
    images = entry.name in ("cnn", "nn_cnn")
    t = build_tensors(ds, store, meta.get("embedding_model_id"), n_cam, images, emb_prep=prep,
                      x_norm=norms["x"])  # fmt: skip
    test = t.splits["test"]
    check_disjoint(test.segment, set(meta["train_segments"]) | set(meta["val_segments"]))
    if isinstance(model, IDM):
        pred = idm_predict(model, t, test.x_raw)
    elif isinstance(model, TreeBaseline):
        pred = model.predict(test.x.numpy())
    else:
        pred = predict(model, t, "test", norms["y"])
    m = metrics(pred, test.y.numpy())
    entry.write_metrics(m)
    entry.write_predictions(pred, test.y.numpy())
    return m
