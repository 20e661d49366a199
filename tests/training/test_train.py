"""Training on a real tiny store: every model learns, tensors are joined right, checkpoints
round-trip to identical predictions."""

import numpy as np
import pytest
import torch

from feature_store import catalog
from feature_store.schema import CAMERAS
from training.checkpoint import load_checkpoint
from training.session import TrainingSession, evaluate_entry
from training.specs import MODELS
from training.train import predict

from .conftest import quick_options

pytestmark = pytest.mark.slow

TORCH_MODELS = (
    "nn",
    "cnn",
    "nn_cnn",
    "lstm_12",
    "lstm_front",
    "lstm_all",
    "lstm_all-cnnenc",
    "lstm_front-roi",
)


def test_every_model_is_registered_with_finite_metrics(trained):
    _, entries = trained
    assert set(entries) == set(MODELS)
    for name, e in entries.items():
        m = e.metrics()
        assert np.isfinite([m["mae_x"], m["mae_y"], m["rmse_x"], m["rmse_y"]]).all(), name
        meta = e.meta()
        assert meta["dataset_id"] and meta["code_version"].startswith("drivecast-")
        assert meta["feature_names"] and meta["target_names"] == ["accel_long_mps2",
                                                                  "accel_lat_mps2"]  # fmt: skip


def test_torch_models_loss_falls(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path, epochs=6))
    for name in TORCH_MODELS:
        meta = session.train(name).meta()
        loss = meta["history"]["train_loss"]
        assert loss[-1] < loss[0], f"{name}: train loss {loss}"


def test_gru_cell_trains(tiny_store, tmp_path):
    session = TrainingSession(quick_options(tiny_store, tmp_path, cell="gru", epochs=4))
    e = session.train("lstm_front")
    model, _, _ = load_checkpoint(e.checkpoint)
    assert isinstance(model.encoder, torch.nn.GRU)
    loss = e.meta()["history"]["train_loss"]
    assert loss[-1] < loss[0]


def test_trees_and_idm_beat_a_constant_on_train(trained):
    session, entries = trained
    t, _, _ = session.tensors()
    tr = t.splits["train"]
    constant = np.abs(tr.y.numpy() - tr.y.numpy().mean((0, 1))).mean()
    for name in ("xgboost", "lightgbm", "stacked"):
        model, _, _ = load_checkpoint(entries[name].checkpoint)
        mae = np.abs(model.predict(tr.x.numpy()) - tr.y.numpy()).mean()
        # LightGBM needs 20 windows per leaf: on 26 it may not split, so "no worse" suffices.
        assert mae < constant * (1.02 if name == "lightgbm" else 1.0), name
    idm, _, _ = load_checkpoint(entries["idm"].checkpoint)
    assert idm.report["n_windows"] == len(tr)


def test_batches_index_frame_tensors(trained):
    session, _ = trained
    t, _, _ = session.tensors(CAMERAS, False, "resnet")
    b = t.batch("train", torch.arange(4), ("x", "emb"))
    past = session.dataset.manifest["params"]["past"]
    assert b["x"].shape == (4, past, len(t.feature_names))
    assert b["emb"].shape == (4, past, 5, t.emb_dim)  # (B, T, C, D)
    assert b["y"].shape == (4, 5, 2)
    timg, _, _ = session.tensors((), True)
    assert timg.batch("val", torch.arange(3), ("img",))["img"].shape == (3, 3, 96, 144)


def test_embeddings_are_joined_by_segment_timestamp_and_camera(trained):
    session, _ = trained
    t, _, _ = session.tensors(CAMERAS, False, "resnet")
    keys = session.dataset.frame_keys()
    row = int(t.splits["train"].obs[0, 3])
    seg, ts = keys.column("segment")[row].as_py(), keys.column("timestamp_micros")[row].as_py()
    for c, cam in enumerate(t.cameras):
        vec = (
            catalog.query(
                session.config.store,
                f"SELECT embedding FROM embeddings WHERE model_id = '{t.embedding_model_id}' "
                f"AND segment = '{seg}' AND timestamp_micros = {ts} AND camera = '{cam}'",
            )
            .column(0)[0]
            .as_py()
        )
        want = t.emb_prep.transform(np.asarray(vec, np.float32)[None])[0]
        np.testing.assert_allclose(t.emb[row, c].numpy(), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["lstm_all", "nn_cnn", "xgboost", "idm"])
def test_checkpoint_round_trip_gives_identical_predictions(trained, name):
    session, entries = trained
    e = entries[name]
    before, _ = e.predictions()
    evaluate_entry(e, session.config.store)  # rebuilds from the checkpoint alone
    after, _ = e.predictions()
    np.testing.assert_array_equal(before, after)


def test_checkpoint_is_self_describing(trained):
    session, entries = trained
    model, norms, meta = load_checkpoint(entries["lstm_12"].checkpoint)
    assert meta["recipe"] == "corrected" and set(norms) == {"x", "y"}
    assert model.arch["name"] == "lstm_12"
    assert model.arch["n_features"] == len(meta["feature_names"])
    t, _, _ = session.tensors()
    np.testing.assert_allclose(norms["x"].mean, t.x_norm.mean)  # fitted on the training split
    pred = predict(model, t, "test", norms["y"])
    np.testing.assert_array_equal(pred, entries["lstm_12"].predictions()[0])


def test_image_model_on_a_store_without_previews_says_why(tmp_path):
    from pathlib import Path

    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.synthetic.writer import write_world

    write_world(tmp_path / "w", tars=1, segments_per_tar=1, frames=30, seed=4, image_width=64)
    tars = sorted(str(p) for p in Path(tmp_path / "w").glob("*.tar"))
    store = str(tmp_path / "store")
    etl.run(ETLConfig(input=tars, store=store, cameras="none", previews=False))
    session = TrainingSession(quick_options(store, tmp_path, epochs=1))
    session.train("lstm_12")  # numbers alone train
    with pytest.raises(ValueError, match="no images of camera FRONT"):
        session.train("cnn")


def test_progress_is_one_line_per_epoch(tiny_store, tmp_path, caplog):
    import logging
    import re

    caplog.set_level(logging.INFO, logger="drivecast.train")
    session = TrainingSession(quick_options(tiny_store, tmp_path, epochs=2))
    session.train_all(("persist", "lstm_12"))
    lines = [r.getMessage() for r in caplog.records if r.name == "drivecast.train"]
    pattern = (r"model 2/2 lstm_12: epoch (\d)/2 train \d+\.\d{4} val \d+\.\d{4} best epoch \d "
               r"\d+\.\d\d s/epoch ETA <= \d+ s")  # fmt: skip
    epochs = [re.fullmatch(pattern, line) for line in lines]
    assert [m.group(1) for m in epochs if m] == ["1", "2"]
    assert any(line.startswith("model 1/2 persist v") for line in lines)


def _without_val(t):
    import dataclasses

    from training.data import Split

    v = t.splits["val"]
    empty = Split(v.x[:0], v.y[:0], v.obs[:0], v.segment[:0], v.x_raw[:0])
    return dataclasses.replace(t, splits=t.splits | {"val": empty})


def test_no_validation_split_is_said_not_recorded_as_nan(trained, caplog):
    import json

    from training.models import build_model
    from training.train import FitConfig, fit

    session, _ = trained
    t = _without_val(session.tensors()[0])
    model = build_model("lstm_12", n_features=len(t.feature_names), n_targets=2, hidden=8)
    _, h = fit(model, t, FitConfig.quick(epochs=2))
    assert not h.validation and h.val_loss == [None, None]
    assert "null" in json.dumps(h.to_dict()) and "NaN" not in json.dumps(h.to_dict())
    assert "no validation windows" in caplog.text


def test_a_diverging_fit_stops_and_registers_nothing(trained):
    from torch import nn

    from training.train import FitConfig, TrainingDiverged, fit

    class NaNModel(nn.Module):
        inputs = ("x",)

        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.ones(1))

        def forward(self, x):
            return x[:, :5, :2] * self.w * float("nan")

    session, _ = trained
    with pytest.raises(TrainingDiverged, match="training loss is nan at epoch 1"):
        fit(NaNModel(), session.tensors()[0], FitConfig.quick())


def test_the_cosine_schedule_falls_from_lr_to_a_hundredth():
    from training.train import FitConfig, learning_rate

    cfg = FitConfig(epochs=30, lr=1e-3, schedule="cosine")
    rates = [learning_rate(cfg, e) for e in range(cfg.epochs)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(rates, rates[1:], strict=False))
    assert learning_rate(FitConfig(lr=1e-3), 17) == 1e-3  # constant: the paper's Adam
    with pytest.raises(ValueError, match="unknown schedule 'step'"):
        FitConfig(schedule="step")


def test_the_lstms_train_a_cosine_schedule_unless_told_otherwise():
    from training.config import TrainingConfig
    from training.trainers import LSTM_EPOCHS, fit_defaults

    full = TrainingConfig()
    assert fit_defaults("lstm_12", full, True) == {"schedule": "cosine", "epochs": LSTM_EPOCHS}
    assert fit_defaults("lstm_front", TrainingConfig(epochs=7), True) == {"schedule": "cosine"}
    assert fit_defaults("lstm_12", full, False) == {}  # the paper's form: no highway
    assert fit_defaults("nn", full, True) == {}
    assert fit_defaults("lstm_12", TrainingConfig(quick=True), True) == {}


def test_a_cosine_fit_records_its_schedule(tiny_store, tmp_path):
    """The schedule reaches the fit: a 2-epoch LSTM fit outside quick mode records it. On a
    copy of the store: its predictions would replace the shared store's lstm_12 v0001 ones,
    which tests/training/test_predictor.py compares with its own registry's."""
    import shutil

    from training.config import TrainingConfig

    store = shutil.copytree(tiny_store, tmp_path / "store")
    cfg = TrainingConfig(store=str(store), models_dir=str(tmp_path / "models"), threads=1,
                         epochs=2, target="residual", loss="l1")  # fmt: skip
    entry = TrainingSession(cfg).train_all(("lstm_12",))[0]
    fit = entry.meta()["train_config"]
    assert (fit["schedule"], fit["epochs"], fit["loss"]) == ("cosine", 2, "l1")
