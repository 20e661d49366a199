"""``drivecast finetune`` on the small world: the differentiable rollout is the numpy replay
(the same trajectory with the fine-tuned weights), gradients reach the model, only training
and validation events are read, the new version is registered with its record and every verb
takes it, and bad inputs are one line and exit 2."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import shutil

import numpy as np
import pytest
import torch

from drivecast.cli import main
from feature_store.datasets import find_dataset
from serving.predictor import load_predictor
from simulation import finetune as ft
from simulation import store_io
from simulation.policy import Policy
from simulation.replay import replay
from tests.simulation.conftest import MIN_EVENT_S
from training.registry import Registry

pytestmark = pytest.mark.slow
EGO_FRONT_M = 2.6
ARGS = ["--min-event-s", str(MIN_EVENT_S), "--epochs", "2", "--horizon-s", "1.5", "--stride",
        "3", "--threads", "1", "--perturb-speed-mps", "1", "--perturb-gap-m", "2",
        "--no-store"]  # fmt: skip


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module")
def tuned(sim_store, sim_models, tmp_path_factory):
    """A copy of the registry with lstm_12 fine-tuned by the command; its stdout, progress
    lines, and the segments every ``load_events`` call read."""
    models = str(tmp_path_factory.mktemp("ft") / "models")
    shutil.copytree(sim_models, models)
    read: list[str] = []
    real = store_io.load_events

    def spy(store, segments, *rest):
        read.extend(segments)
        return real(store, segments, *rest)

    progress = _Lines()
    logger = logging.getLogger("drivecast.finetune")
    logger.addHandler(progress)
    out = io.StringIO()
    try:
        with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
            mp.setattr(store_io, "load_events", spy)
            code = main(["finetune", "--model", "lstm_12", "--store", sim_store, "--models",
                         models, *ARGS])  # fmt: skip
    finally:
        logger.removeHandler(progress)
    assert code == 0, out.getvalue()
    registry = Registry(models)
    entry = registry.resolve("lstm_12:v0002")
    return {"models": models, "registry": registry, "entry": entry, "stdout": out.getvalue(),
            "progress": progress.lines, "read": read}  # fmt: skip


def _dataset(store, entry):
    return find_dataset(entry.meta(), store)


def test_it_registers_a_new_version_with_its_record(sim_store, tuned):
    meta = tuned["entry"].meta()
    base = tuned["registry"].resolve("lstm_12:v0001").meta()
    rec = meta["finetune"]
    assert rec["base"] == "lstm_12:v0001" and rec["dataset_id"] == base["dataset_id"]
    assert rec["settings"]["horizon_s"] == 1.5 and rec["settings"]["steps"] == 15
    assert [h["epoch"] for h in rec["history"]][:2] == [0, 1] and len(rec["history"]) <= 3
    assert 0 <= rec["best_epoch"] < len(rec["history"])
    assert rec["validation_best"] == rec["history"][rec["best_epoch"]]["validation"]
    assert rec["train_events"] and rec["val_events"]
    for key in ("feature_names", "target_names", "recipe_id", "target_form", "dataset_id"):
        assert meta[key] == base[key]
    assert "history" not in meta and meta["timing"]["epochs"] == len(rec["history"]) - 1
    assert tuned["registry"].resolve("lstm_12").version == "v0002"
    assert tuned["entry"].metrics()["n_windows"] > 0  # evaluated open loop on test
    out = tuned["stdout"]
    assert out.startswith("training: ") and "\nvalidation: " in out
    assert "lstm_12:v0002: fine-tuned from lstm_12:v0001" in out
    assert "open-loop test MAE (m/s^2, lstm_12:v0001 -> lstm_12:v0002): x " in out
    assert len(tuned["progress"]) == len(rec["history"])  # one line per epoch, the base's too
    assert tuned["progress"][0].startswith("lstm_12:v0001 epoch 0/2: the base: validation ")


def test_only_training_and_validation_segments_are_read(sim_store, tuned):
    ds = _dataset(sim_store, tuned["entry"])
    train, val, test = (set(ds.split_segments(s)) for s in ("train", "val", "test"))
    assert set(tuned["read"]) <= train | val and not set(tuned["read"]) & test
    rec = tuned["entry"].meta()["finetune"]
    assert {e["segment"] for e in rec["train_events"]} <= train
    assert {e["segment"] for e in rec["val_events"]} <= val


def _policy_and_events(store, tuned, split="train"):
    registry = tuned["registry"]
    p = load_predictor(tuned["entry"], store, registry)
    segments = _dataset(store, tuned["entry"]).split_segments(split)
    return Policy(p), store_io.load_events(store, segments, list(p.inputs), MIN_EVENT_S,
                                           p.history + 1)  # fmt: skip


def test_the_rollout_is_the_replay_with_the_finetuned_weights(sim_store, tuned):
    """With the registered version's weights, then with weights a few fine-tuning steps on
    (the registered version may be the base's, when no epoch beat it on validation)."""
    policy, events = _policy_and_events(sim_store, tuned)
    _same_trajectories(policy, events)
    model = policy.model.trained.model
    before = [p.detach().clone() for p in model.parameters()]
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    s = ft.starts(events, policy.inputs, policy.history, 10, stride=5)
    for _ in range(3):
        opt.zero_grad()
        traj = ft.rollout(policy, s)
        ft.loss_terms(traj, s, policy.history, EGO_FRONT_M, ft.FinetuneConfig())["loss"].backward()
        opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    _same_trajectories(policy, events)


def _same_trajectories(policy, events):
    h = policy.history
    replayed = replay(policy.model, events, EGO_FRONT_M, start=h).rollouts
    for d, r in zip(events, replayed, strict=True):
        with torch.no_grad():
            traj = ft.rollout(policy, ft.starts([d], policy.inputs, h, d.n - h))
        n = r.steps - 1  # a collision ends the replay's event
        assert n > 0
        assert np.abs(traj.gap[0, :n].numpy() - EGO_FRONT_M - r.gap_m[1:]).max() < 1e-4
        assert np.abs(traj.speed[0, :n].numpy() - r.speed_mps[1:]).max() < 1e-5
        assert np.abs(traj.accel[0, :n].numpy() - r.accel_mps2[1:]).max() < 1e-4


def test_gradients_reach_every_layer_and_offsets_change_the_start(sim_store, tuned):
    policy, events = _policy_and_events(sim_store, tuned)
    s = ft.starts(events, policy.inputs, policy.history, 10, stride=5)
    model = policy.model.trained.model
    model.zero_grad()
    traj = ft.rollout(policy, s)
    ft.loss_terms(traj, s, policy.history, EGO_FRONT_M, ft.FinetuneConfig())["loss"].backward()
    for name, param in model.named_parameters():
        if name == "decoder.weight_hh_l0":  # acts from the decoder's 2nd step on: never driven
            assert param.grad is None or not param.grad.any()
            continue
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    zero = torch.zeros(len(s), dtype=torch.float64)
    with torch.no_grad():
        same = ft.rollout(policy, s, zero, zero)
        assert torch.equal(same.gap, traj.gap.detach())
        moved = ft.rollout(policy, s, zero + 1.0, zero + 2.0)  # 1 m/s faster, 2 m ahead
    assert torch.allclose(moved.gap[:, 0], traj.gap[:, 0] - 2.0, atol=0.2)
    names = list(policy.inputs)
    x = ft.perturbed(s, names, policy.history, zero + 1.0, zero + 2.0)
    gap = names.index("front_gap_m")
    closing = (x[:, -1, gap] - x[:, 0, gap]) - (s.x[:, policy.history - 1, gap] - s.x[:, 0, gap])
    span = s.dt[:, 1 : policy.history].sum(1)
    assert torch.allclose(closing, -1.0 * span)  # the gap closed 1 m/s faster all along
    assert torch.allclose(x[:, -1, gap], s.x[:, policy.history - 1, gap] - 2.0)


def test_stress_starts_from_the_logged_state_collide_as_the_replay_does(sim_store, tuned):
    policy, events = _policy_and_events(sim_store, tuned, "val")
    replayed = replay(policy.model, events, EGO_FRONT_M, start=policy.history).rollouts
    got = ft.stress(policy, events, EGO_FRONT_M, offsets=((0.0, 0.0),))
    assert got["stress_runs"] == len(events)
    assert got["stress_collisions"] == sum(r.collided for r in replayed)
    low = min(r.gap_m.min() for r in replayed)  # the replay stops at a collision
    assert got["stress_min_gap_m"] <= low + 1e-4
    if not got["stress_collisions"]:
        assert got["stress_min_gap_m"] == pytest.approx(low, abs=1e-4)
    v = tuned["entry"].meta()["finetune"]["history"][0]["validation"]
    assert v["stress_runs"] > 0 and v["stress_runs"] <= len(ft.STRESS) * len(events)


def test_the_finetuned_version_is_simulated_served_and_shown(sim_store, tuned, tmp_path, capsys):
    models = tuned["models"]
    argv = ["simulate", "--store", sim_store, "--models", models, "--out", str(tmp_path),
            "--min-event-s", str(MIN_EVENT_S), "--no-store", "--model", "lstm_12:v0001",
            "--model", "lstm_12:v0002", "--model", "idm"]  # fmt: skip
    assert main(argv) == 0
    (path,) = tmp_path.glob("*/summary.json")
    summary = json.loads(path.read_text())
    assert set(summary["models"]) == {"lstm_12:v0001", "lstm_12:v0002", "idm:v0001"}
    assert main(["models", "show", "lstm_12:v0002", "--models", models]) == 0
    assert "lstm_12:v0002: kind torch" in capsys.readouterr().out
    served = load_predictor(tuned["entry"], sim_store, tuned["registry"])  # as serve loads it
    x = np.zeros((2, served.past, len(served.inputs)), np.float32)
    assert served.forward(x).shape == (2, served.future, len(served.targets))


@pytest.mark.parametrize(
    "model, words",
    [
        ("idm", "is not a torch model"),
        ("persist", "is not a torch model"),
        ("nn", "paper"),  # a paper-recipe model: its centred smoothing reads the future
        ("cnn", "reads camera inputs"),
        ("nosuch", "no model 'nosuch'"),
        ("lstm_12:v0009", "no version v0009"),
    ],
)
def test_bad_inputs_are_one_line_and_exit_2(sim_store, sim_models, model, words, capsys):
    code = main(["finetune", "--model", model, "--store", sim_store, "--models", sim_models,
                 *ARGS])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("drivecast finetune: "), err
    assert words in err, err


def test_a_dataset_that_does_not_exist_is_exit_2(sim_store, sim_models, capsys):
    code = main(["finetune", "--model", "lstm_12", "--store", sim_store, "--models",
                 sim_models, "--dataset", "nosuch", *ARGS])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "dataset not found" in err, err
