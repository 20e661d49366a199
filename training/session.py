"""A training session: one dataset, its tensors, and the models trained, evaluated, registered.

``TrainingSession(config)`` builds (or finds) the recipe's dataset once and builds each kind of
tensors once; ``train(name)`` fits model ``name`` (training/specs.py) with the trainer of its kind
(training/trainers.py), predicts the test split through the same ``Predictor`` the server uses
(training/predictor.py), registers the version (staged, renamed last: training/registry.py)
and writes its predictions into the store's ``predictions`` table. ``evaluate_entry`` does the
evaluation again for any registered version, on its own or another compatible dataset.

Camera models read the store's embeddings: the ETL's vectors of the configured embedding model
when the store holds them for every image needed, else that model run by the trainer on the
previews (training/encoder.py, computed once into the store); ``-cnnenc`` models read those of
the store-trained encoder (``cnn``'s body, registered as ``cnn_encoder``; ``cnn`` is trained
first when absent); ``-roi`` models the ETL's vectors of the region crops and ``-roienc`` those
of the crop encoder (training/crop_encoder.py, registered as ``crop_encoder``; trained and run
into the cache first when the dataset has none). The test split is read only after the fit;
segments are checked disjoint.

Progress goes through ``logging`` (logger ``drivecast.train``): one line per epoch with the
model's place in the session, the losses, the best epoch, seconds per epoch and an upper bound
of the time left for the model.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from feature_store.datasets import (
    BuiltDataset,
    build_dataset,
    dataset_record,
    find_dataset,
    load_dataset,
)
from training import encoder as enc
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import TrainingConfig
from training.data import Tensors, build_tensors, store_cameras, store_regions
from training.evaluate import Evaluation, check_disjoint, write_predictions
from training.models import build_model
from training.predictor import Predictor, load
from training.registry import Entry, Registry
from training.specs import CNN_ENCODER, CROP_ENCODER, MODELS, ROI, ROI_ENC, ROI_REGIONS, get_spec
from training.train import History
from training.trainers import Fitted, conv_arch, trainer_for

log = logging.getLogger("drivecast.train")


class IncompatibleDataset(ValueError):
    """A dataset whose recipe (features, targets, windows) differs from the model's."""


@dataclass
class TrainingSession:
    """One dataset, its tensors, and the models trained on it."""

    config: TrainingConfig
    dataset: BuiltDataset = field(init=False)
    registry: Registry = field(init=False)
    _tensors: dict[tuple, tuple[Tensors, float]] = field(default_factory=dict, init=False)
    embedding_reports: list[enc.CacheReport] = field(default_factory=list, init=False)
    dataset_seconds: float = field(default=0.0, init=False)
    # model -> the cameras it needs that the store has no images of (train_all skipped it)
    skipped: dict[str, tuple[str, ...]] = field(default_factory=dict, init=False)
    _store_cameras: frozenset[str] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        c = self.config
        if c.threads:
            torch.set_num_threads(c.threads)
        t0 = time.perf_counter()
        self.dataset = build_dataset(c.store, c.recipe, out_dir=c.datasets_dir)
        self.dataset_seconds = time.perf_counter() - t0
        self.registry = Registry(c.models_dir)
        log.info(f"dataset {self.dataset.dataset_id}: {self.dataset.counts} windows")

    # ----------------------------------------------------------------------------- inputs

    def embedding_model(self, kind: str, cameras: tuple[str, ...]):
        """``(model_id, embedder or None)`` for ``kind`` "resnet", "cnnenc", "roi" or
        "roienc"; embedder None means the store's ETL vectors are used as they are (always,
        for "roi": the ETL embeds the crops, ``--regions``)."""
        if kind == "cnnenc":
            return self._store_cnn()
        if kind == ROI_ENC:
            return self._crop_cnn()
        c = self.config
        if kind == ROI:
            return self._region_model_id(), None
        if c.embedding_given:
            from pipelines.embedding.ids import model_id_of

            mid = model_id_of(*c.embedding_settings(), image_size=c.image_size)
            if enc.coverage(c.store, self.dataset, mid, cameras) == 1.0:
                return mid, None
            return self.embedding_model_preview()
        for mid in enc.etl_model_ids(c.store):
            if enc.coverage(c.store, self.dataset, mid, cameras) == 1.0:
                return mid, None
        return self.embedding_model_preview()

    def _region_model_id(self) -> str:
        """The ETL's model id of the dataset's region crops: the configured embedding
        model's, else the store's id that covers most of them."""
        from pipelines.embedding.ids import preprocess_tag, region_model_id_of

        c = self.config
        if c.embedding_given:
            return region_model_id_of(*c.embedding_settings())
        tag = preprocess_tag(0, native=True)
        ids = [m for m in enc.etl_model_ids(c.store) if m.endswith(tag)]
        cover = {m: enc.region_coverage(c.store, self.dataset, m) for m in ids}
        if not cover or max(cover.values()) == 0.0:
            raise ValueError(
                f"the store {c.store} holds no region vectors of this dataset's segments: run "
                f"drivecast etl with --regions {','.join(ROI_REGIONS)}"
            )
        return max(cover, key=lambda m: (cover[m], -ids.index(m)))

    def embedding_model_preview(self):
        """``(model_id, embedder)``: the configured ResNet run on the store's previews."""
        from pipelines.embedding import EmbeddingSpec

        c = self.config
        model = enc.PreviewResNet(EmbeddingSpec(*c.embedding_settings(), c.image_size))
        return model.model_id, model

    def _store_cnn(self):
        entry = self.registry.latest(CNN_ENCODER, self.dataset.dataset_id)
        if entry is None:
            raise ValueError(
                f"no {CNN_ENCODER} for dataset {self.dataset.dataset_id}: train cnn first"
            )
        model, _, _ = load_checkpoint(entry.checkpoint)
        store_cnn = enc.StoreCNN(model, tuple(entry.meta()["image_hw"]))
        return store_cnn.model_id, store_cnn

    def _crop_cnn(self):
        """The dataset's crop encoder as an embedding model: the registry's latest
        ``crop_encoder`` of the dataset, else one trained now (training/crop_encoder.py) and
        registered."""
        entry = self.registry.latest(CROP_ENCODER, self.dataset.dataset_id)
        if entry is not None:
            model, _, _ = load_checkpoint(entry.checkpoint)
            return (crop := enc.CropCNN(model)).model_id, crop
        from training.crop_encoder import train_crop_encoder

        t, _, _ = self.tensors()
        c = self.config
        log.info(f"{CROP_ENCODER}: training on the crops of {len(t.splits['train'])} windows "
                 f"({len(t.splits['val'])} validation)")  # fmt: skip
        encoder, history = train_crop_encoder(t, c.store, c.quick, c.train_seed,
                                              self._epoch_logger(CROP_ENCODER))  # fmt: skip
        crop = enc.CropCNN(encoder)
        m = dataset_record(self.dataset, c.store) | {
            "recipe": self.dataset.recipe.name,
            "train_segments": sorted(set(t.splits["train"].segment)),
            "val_segments": sorted(set(t.splits["val"].segment)),
            "embedding_model_id": crop.model_id,
            "options": c.model_dump(mode="json"),
            "history": history.to_dict(),
            "trained_as": "crop encoder of every region, from the future accelerations, "
            "training segments only (training/crop_encoder.py)",
        }
        took = f" ({history.seconds:.1f} s, {history.epochs} epochs)"
        self._register_embedding_model(CROP_ENCODER, encoder, m, took)
        return crop.model_id, crop

    def missing_cameras(self, name: str) -> tuple[str, ...]:
        """The cameras model ``name`` reads whose images the store lacks (empty: it can be
        trained); image models and ``-cnnenc`` models read FRONT's previews, ``-roi`` models
        the ETL's region vectors only."""
        spec = get_spec(name)
        if spec.regions:
            have = store_regions(self.config.store, self.dataset)
            return tuple(c for c in spec.channels if c not in have)
        need = list(spec.channels)
        if (spec.images or spec.embedding == "cnnenc") and "FRONT" not in need:
            need.insert(0, "FRONT")
        if not need:
            return ()
        if self._store_cameras is None:
            self._store_cameras = store_cameras(self.config.store, self.dataset)
        return tuple(c for c in need if c not in self._store_cameras)

    def _check_cameras(self, name: str) -> None:
        missing = self.missing_cameras(name)
        if missing:
            raise ValueError(_cameras_line(name, missing))

    def tensors(self, cameras: tuple[str, ...] = (), images: bool = False, kind: str = "resnet"):
        """``(Tensors, embedding seconds, data seconds)`` with the embeddings of ``cameras``
        (``ModelSpec.channels``) from ``kind``'s model, built once per kind of input (both
        seconds are 0 when the tensors were built before)."""
        cameras = tuple(cameras)
        key = (cameras, images, kind if cameras else "")
        if key in self._tensors:
            return self._tensors[key][0], 0.0, 0.0
        t0 = time.perf_counter()
        emb_s, mid, embed_fn = 0.0, None, None
        c = self.config
        if cameras:
            t_emb = time.perf_counter()
            mid, model = self.embedding_model(kind, cameras)
            crops = kind == ROI_ENC  # crops: into the cache in any mode
            if model is not None and (crops or c.embedding_cache):
                if crops:
                    rep = enc.ensure_region_embeddings(c.store, self.dataset, model)
                else:
                    rep = enc.ensure_embeddings(c.store, self.dataset, model, cameras)
                self.embedding_reports.append(rep)
                log.info(rep.line())
                # a crop encoder's fit, when new, is part of its embedding seconds
                emb_s = time.perf_counter() - t_emb if crops else rep.seconds
            if not c.embedding_cache and kind not in (ROI, ROI_ENC):  # crops: cached vectors
                if model is None:  # ETL vectors cannot be recomputed from the store
                    mid, model = self.embedding_model_preview()
                embed_fn = model.embed_jpegs
        t = build_tensors(self.dataset, c.store, mid, cameras, images, embed_fn)
        if any(t.dropped.values()):
            log.warning(f"windows dropped for missing embeddings or images: {t.dropped}")
        data_s = time.perf_counter() - t0 - emb_s
        self._tensors[key] = (t, data_s)
        return t, emb_s, data_s

    # ----------------------------------------------------------------------------- training

    def plan(self, names: tuple[str, ...] | None = None) -> tuple[str, ...]:
        """The models to train, in order: ``cnn`` goes before a ``-cnnenc`` model when the
        dataset has no store-trained encoder yet."""
        names = tuple(names or self.config.model_names)
        for n in names:
            get_spec(n)
        needs_cnn = any(get_spec(n).embedding == "cnnenc" for n in names)
        if needs_cnn and self.registry.latest(CNN_ENCODER, self.dataset.dataset_id) is None:
            first = next(i for i, n in enumerate(names) if get_spec(n).embedding == "cnnenc")
            if "cnn" not in names[:first]:
                names = (
                    tuple(n for n in names[:first] if n != "cnn")
                    + ("cnn",)
                    + tuple(n for n in names[first:] if n != "cnn")
                )
        return names

    def train_all(self, names: tuple[str, ...] | None = None) -> list[Entry]:
        """Train ``names`` (default: the config's) in ``plan`` order; their Entries. A model
        whose cameras the store has no images of is skipped with one logged line and
        recorded in ``skipped``; the others train."""
        names = tuple(names or self.config.model_names)
        feedable = []
        for n in names:
            missing = self.missing_cameras(n)
            if missing:
                self.skipped[n] = missing
                log.warning(f"skipped {_cameras_line(n, missing)}")
            else:
                feedable.append(n)
        todo = self.plan(tuple(feedable)) if feedable else ()
        return [self.train(n, (k, len(todo))) for k, n in enumerate(todo, 1)]

    def train(self, name: str, position: tuple[int, int] = (1, 1)) -> Entry:
        """Train, evaluate on test, and register model ``name``; returns its registry Entry."""
        spec = get_spec(name)
        self._check_cameras(name)
        if spec.embedding == "cnnenc" and self.plan((name,)) != (name,):
            self.train("cnn", position)
        where = f"model {position[0]}/{position[1]} {name}"
        start = time.perf_counter()
        t, emb_s, data_s = self.tensors(spec.channels, spec.images, spec.embedding or "resnet")
        s_train = set(t.splits["train"].segment) | set(t.splits["val"].segment)
        log.info(
            f"{where}: training on {len(t.splits['train'])} windows "
            f"({len(t.splits['val'])} validation)"
        )
        t_fit = time.perf_counter()
        fitted = trainer_for(spec).fit(spec, t, self.config, self._epoch_logger(where))
        fit_s = time.perf_counter() - t_fit
        t_eval = time.perf_counter()
        meta = self._meta(spec.name, spec.kind, t, fitted)
        predictor = Predictor(fitted.model, meta | self._checkpoint_only(t),
                              x_norm=fitted.norms.get("x"), y_norm=fitted.norms.get("y"),
                              emb_prep=t.emb_prep, name=name)  # fmt: skip
        test = t.splits["test"]
        check_disjoint(test.segment, s_train)
        seg, ts, fi = t.window_keys("test")
        ev = Evaluation(name, "", self.dataset.dataset_id, t.target_names,
                        pred=predictor.predict_split(t, "test"), true=test.y.numpy(),
                        segment=seg, timestamp_micros=ts, frame_index=fi)  # fmt: skip
        eval_s = time.perf_counter() - t_eval
        h = fitted.history
        epochs_s = sum(h.epoch_seconds) if h else 0.0
        meta["timing"] = {
            "data_seconds": data_s,
            "embedding_seconds": emb_s,
            "fit_seconds": fit_s,
            "epochs": h.epochs if h else None,
            "epochs_seconds": epochs_s if h else None,
            "seconds_per_epoch": epochs_s / h.epochs if h and h.epochs else None,
            "best_epoch": h.best_epoch + 1 if h else None,
            "evaluate_seconds": eval_s,
            "dataset_seconds": self.dataset_seconds,
        }
        t_reg = time.perf_counter()
        with self.registry.draft(name) as d:
            save_checkpoint(
                d.checkpoint,
                fitted.model,
                normalizer=fitted.norms,
                meta=meta | self._checkpoint_only(t),
            )
            ev.save(d.path)
            entry = self.registry.commit(d, meta)
        ev.version = entry.version
        write_predictions(self.config.store, ev)
        wall = time.perf_counter() - start
        _update_timing(entry, wall, time.perf_counter() - t_reg)
        m = ev.metrics()
        maes = " ".join(f"{a} {m[f'mae_{a}']:.4f}" for a in "xyz" if f"mae_{a}" in m)
        log.info(
            f"{where} {entry.version}: test MAE {maes} m/s^2 ({wall:.1f} s"
            f"{f', {h.epochs} epochs' if h else ''})"
        )
        if spec.base == "cnn":
            self._register_encoder(fitted.model, meta)
        return entry

    def _epoch_logger(self, where: str):
        def on_epoch(h: History) -> None:
            e = h.epochs
            spe = sum(h.epoch_seconds) / e
            val = f"{h.val_loss[-1]:.4f}" if h.validation else "none"
            log.info(
                f"{where}: epoch {e}/{h.max_epochs} train {h.train_loss[-1]:.4f} val {val}"
                f" best epoch {h.best_epoch + 1} {spe:.2f} s/epoch"
                f" ETA <= {spe * (h.max_epochs - e):.0f} s"
            )

        return on_epoch

    def _meta(self, name: str, kind: str, t: Tensors, fitted: Fitted) -> dict[str, Any]:
        ds = self.dataset
        return {
            "kind": kind,
            # the dataset by its store's canonical name and its folder there, not by a path
            # relative to this run's working directory: any other name of the store finds it
            **dataset_record(ds, self.config.store),
            "recipe": ds.recipe.name,
            "recipe_id": ds.recipe.recipe_id,
            "past": ds.manifest["params"]["past"],
            "future": ds.manifest["params"]["future"],
            "feature_names": t.feature_names,
            "target_names": t.target_names,
            "cameras": list(t.cameras),
            "embedding_model_id": t.embedding_model_id,
            "options": self.config.model_dump(mode="json"),
            "train_segments": sorted(set(t.splits["train"].segment)),
            "val_segments": sorted(set(t.splits["val"].segment)),
            "test_segments": sorted(set(t.splits["test"].segment)),
            "dropped_windows": t.dropped,
        } | fitted.meta

    def _checkpoint_only(self, t: Tensors) -> dict[str, Any]:
        """What the checkpoint carries beside ``meta.json``'s fields: the recipe's definition
        and the embedding preparation (a (D, 64) projection: too big for a listing to read)."""
        out: dict[str, Any] = {"recipe_definition": self.dataset.recipe.definition()}
        if t.emb_prep is not None:
            out["emb_prep"] = t.emb_prep.state_dict()
        return out

    def _register_encoder(self, cnn, meta: dict[str, Any]) -> None:
        e = build_model(CNN_ENCODER, **conv_arch(self.config))
        e.load_state_dict(cnn.encoder.state_dict())
        store_cnn = enc.StoreCNN(e)
        keep = ("dataset_id", "store", "dataset_dir", "recipe", "train_segments", "val_segments")
        m = {k: meta[k] for k in keep} | {
            "embedding_model_id": store_cnn.model_id,
            "image_hw": list(meta["image_hw"]),
            "options": meta["options"],
            "trained_as": "penultimate layer of the cnn baseline, training segments only",
        }
        self._register_embedding_model(CNN_ENCODER, e, m)

    def _register_embedding_model(self, name: str, encoder, meta: dict[str, Any], note=""):
        """Register a trained encoder under ``name`` as the embedding model of
        ``meta["embedding_model_id"]``, and say so."""
        with self.registry.draft(name) as d:
            save_checkpoint(d.checkpoint, encoder, meta=meta)
            entry = self.registry.commit(d, meta)
        log.info(f"registered {name} {entry.version} as embedding model "
                 f"{meta['embedding_model_id']}{note}")  # fmt: skip


def _cameras_line(name: str, missing: tuple[str, ...]) -> str:
    if get_spec(name).regions:
        return (
            f"{name}: the store has no crops of {', '.join(missing)}, which it reads (run "
            f"drivecast etl with --regions {','.join(ROI_REGIONS)})"
        )
    return (
        f"{name}: the store has no images of camera{'s' if len(missing) > 1 else ''} "
        f"{', '.join(missing)}, which it reads (drivecast etl kept only the embedded cameras' "
        "images: run it with --cameras all, or without --no-previews)"
    )


def _update_timing(entry: Entry, wall_s: float, register_s: float) -> None:
    """Add the wall time (known only once registered) to the committed ``meta.json``."""
    import os

    from feature_store.fsio import write_json
    from training.registry import META

    meta = entry.meta()
    meta["timing"] |= {"wall_seconds": wall_s, "register_seconds": register_s}
    write_json(os.path.join(entry.path, META), meta)


def dataset_for(
    entry: Entry, store: str, dataset_id: str | None = None, datasets_dir: str | None = None
) -> BuiltDataset:
    """The dataset to evaluate ``entry`` on: ``dataset_id`` (under ``datasets_dir``, default
    ``<store>/datasets``) or the one it was trained on; IncompatibleDataset when its recipe
    differs from the model's."""
    meta = entry.meta()
    if dataset_id is None or dataset_id == meta["dataset_id"]:
        ds = find_dataset(meta, store, datasets_dir)
    else:
        ds = load_dataset(dataset_id, store, datasets_dir)
    if ds.recipe.recipe_id != meta["recipe_id"]:
        raise IncompatibleDataset(
            f"{entry.ref} was trained on recipe {meta['recipe']} ({meta['recipe_id']}); dataset "
            f"{ds.dataset_id} is recipe {ds.recipe.name} ({ds.recipe.recipe_id}): its features, "
            "targets or windows differ"
        )
    return ds


def evaluate_entry(
    entry: Entry,
    store: str,
    dataset_id: str | None = None,
    datasets_dir: str | None = None,
    write_store: bool = True,
) -> Evaluation:
    """Evaluate a registered version from its checkpoint alone (plus the store, for embeddings
    and images) on the test split of ``dataset_id`` (default: its own dataset); the evaluation
    is saved in the registry entry and (unless ``write_store`` is False) written to the store's
    ``predictions`` table."""
    predictor = load(entry)
    ds = dataset_for(entry, store, dataset_id, datasets_dir)
    ev = test_evaluation(predictor, predictor_tensors(predictor, ds, store))
    ev.save(entry.evaluation_dir(ds.dataset_id))
    if write_store:
        write_predictions(store, ev)
    return ev


def predictor_tensors(predictor: Predictor, ds: BuiltDataset, store: str) -> Tensors:
    """``ds``'s tensors as ``predictor`` reads them: its embedding model, cameras and images,
    and its own normalisers and embedding preparation (fitted on its training split)."""
    return build_tensors(
        ds,
        store,
        predictor.embedding_model_id,
        tuple(predictor.cameras),
        "img" in predictor.inputs,
        emb_prep=predictor.emb_prep,
        x_norm=predictor.x_norm,
    )


def test_evaluation(predictor: Predictor, t: Tensors) -> Evaluation:
    """``predictor``'s predictions of ``t``'s test split (built by ``predictor_tensors``) as an
    Evaluation of its name and version; ValueError when a test segment is one the model was
    trained or validated on (its checkpoint's ``train_segments``, ``val_segments``)."""
    meta = predictor.meta
    check_disjoint(
        t.splits["test"].segment, set(meta["train_segments"]) | set(meta["val_segments"])
    )
    ds_id = t.dataset.dataset_id
    if t.dropped.get("test"):
        log.warning(
            f"{predictor.name}:{predictor.version} on {ds_id}: {t.dropped['test']} test "
            f"windows lack embeddings or images under {predictor.embedding_model_id}: left out"
        )
    seg, ts, fi = t.window_keys("test")
    return Evaluation(predictor.name, predictor.version, ds_id, predictor.target_names,
                      pred=predictor.predict_split(t, "test"), true=t.splits["test"].y.numpy(),
                      segment=seg, timestamp_micros=ts, frame_index=fi)  # fmt: skip


__all__ = ["MODELS", "TrainingSession", "TrainingConfig", "evaluate_entry", "dataset_for",
           "predictor_tensors", "test_evaluation"]  # fmt: skip
