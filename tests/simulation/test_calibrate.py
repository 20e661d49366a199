"""The IDM's closed-loop calibration (simulation/calibrate.py): it recovers a known IDM's
parameters from followers that IDM drove, fits on training events only and chooses on
validation ones, registers a version every verb reads, and a bad input is one line, exit 2."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from drivecast.cli import main
from feature_store.datasets import find_dataset
from serving.predictor import load_predictor
from simulation import calibrate as cal
from simulation.events import Event
from simulation.policy import ACCEL, GAP, REL_SPEED, SPEED, STRAIGHT_ROAD
from simulation.replay import LEAD_SPEED, EventData, replay
from tests.simulation.conftest import MIN_EVENT_S
from training.idm import BOUNDS, IDMParams
from training.registry import Registry

EGO_FRONT_M = 2.6
DT_S = 0.1
# The follower's driver in the recovery test: none of these is a start's value.
TRUE = IDMParams(a_max=1.2, v0=15.0, time_headway=1.4, s0=3.0, b=2.0)


# ------------------------------------------------------------------ the pieces, no store


def test_the_box_maps_every_bound_and_back():
    box = cal.Box(4.0)
    low, high = box.params(np.zeros(5)), box.params(np.ones(5))
    for name in cal.FREE:
        assert getattr(low, name) == pytest.approx(BOUNDS[name][0])
        assert getattr(high, name) == pytest.approx(BOUNDS[name][1])
    assert np.allclose(box.unit(box.params(np.full(5, 0.3))), 0.3)
    assert box.params(np.full(5, 0.5)).delta == 4.0
    # outside the bounds is clipped onto them, never past
    assert box.unit(IDMParams(100.0, 0.1, 1.5, -1.0, 2.0))[[0, 1, 3]].tolist() == [1.0, 0.0, 0.0]


def test_the_first_simplex_moves_a_start_at_a_bound_inside():
    u0 = np.array([0.0, 1.0, 0.5, 0.2, 0.9])
    s = cal.simplex(u0, 0.1)
    assert s.shape == (6, 5) and np.array_equal(s[0], u0)
    assert np.allclose(np.diag(s[1:] - u0), [0.1, -0.1, 0.1, 0.1, -0.1])
    assert ((s >= 0) & (s <= 1)).all()


def test_a_collision_costs_more_than_any_spacing_error_saves():
    clean = cal.Score(5.0, 0, 0, 4)
    hit = cal.Score(1.0, 1, 0, 4)
    assert clean.objective == 5.0
    assert hit.objective == pytest.approx(1.0 + cal.COLLISION_PENALTY_M / 4)
    assert cal.Score(float("nan"), 0, 4, 4).objective == np.inf


# ------------------------------------------------------------- on the small world's store


def _idm(store, models, ref="idm"):
    registry = Registry(models)
    return load_predictor(registry.resolve(ref), store, registry)


def _synthetic_event(name: str, lead_mps: np.ndarray, inputs) -> EventData:
    """An event on a straight road behind a leader at ``lead_mps`` (n,), the follower at the
    leader's first speed 30 m behind it (its logged motion is replaced by a model's below)."""
    n = len(lead_mps)
    lead_pos = (
        30.0
        + EGO_FRONT_M
        + np.concatenate([[0.0], np.cumsum((lead_mps[1:] + lead_mps[:-1]) / 2 * DT_S)])
    )
    v = np.full(n, lead_mps[0])
    pos = v[0] * DT_S * np.arange(n)
    cols = {c: np.full(n, STRAIGHT_ROAD.get(c, 0.0)) for c in inputs}
    cols |= {SPEED: v, ACCEL: np.zeros(n), GAP: lead_pos - pos, LEAD_SPEED: lead_mps,
             REL_SPEED: lead_mps - v,
             "front_accel_long_mps2": np.gradient(lead_mps, DT_S)}  # fmt: skip
    ts = np.arange(n, dtype=np.int64) * int(DT_S * 1e6)
    return EventData(Event(name, 0, n - 1, "lead", (n - 1) * DT_S), ts, np.full(n, DT_S), cols)


def _driven_by(model, events: list[EventData]) -> list[EventData]:
    """``events`` whose logged follower is ``model``'s replay of them: the same leader, the
    follower's motion (speed, acceleration, gap, relative speed) the model's from step 0 on."""
    out = []
    for d, r in zip(events, replay(model, events, EGO_FRONT_M).rollouts, strict=True):
        assert not r.collided and r.steps == d.n - model.history + 1
        cols = {k: v.copy() for k, v in d.columns.items()}
        s = slice(model.history - 1, d.n)
        cols[SPEED][s], cols[ACCEL][s] = r.speed_mps, r.accel_mps2
        cols[GAP][s] = r.gap_m + EGO_FRONT_M
        cols[REL_SPEED][s] = r.leader_speed_mps - r.speed_mps
        out.append(EventData(d.event, d.timestamp_micros, d.dt_s, cols))
    return out


def _profiles() -> dict[str, np.ndarray]:
    """Leaders' speeds (m/s) every 0.1 s: a brake and a recovery, a stop and go, a leader
    pulling away past the follower's desired speed, a sine."""
    t = np.arange(250) * DT_S
    ramp = lambda t0, t1, a, b: a + (b - a) * np.clip((t - t0) / (t1 - t0), 0, 1)  # noqa: E731
    return {
        "brake": np.where(t < 8, ramp(2, 6, 12, 4), ramp(12, 20, 4, 13)),
        "stop_go": np.where(t < 12, ramp(2, 7, 9, 0), ramp(13, 20, 0, 9)),
        "pull_away": ramp(3, 15, 8, 21),
        "sine": 10 + 3 * np.sin(2 * np.pi * t / 9),
    }


@pytest.mark.slow
def test_calibration_recovers_a_known_idm_from_the_followers_it_drove(sim_store, sim_models):
    base = _idm(sim_store, sim_models)
    truth = cal.with_params(base, TRUE)
    events = {k: _synthetic_event(k, v, base.inputs) for k, v in _profiles().items()}
    logged = dict(zip(events, _driven_by(truth, list(events.values())), strict=True))
    train = [logged[k] for k in ("brake", "stop_go", "pull_away")]
    val = [logged["sine"]]
    assert cal.score(truth, train, EGO_FRONT_M, base.history).spacing_rmse_m < 1e-9
    starts = [("textbook", IDMParams(1.5, 20.0, 1.5, 2.0, 2.0))]
    lines: list[str] = []
    searches, chosen = cal.calibrate(base, train, val, EGO_FRONT_M, starts, lines.append,
                                     max_evals=600)  # fmt: skip
    best = chosen.best
    print("\n".join(lines[-3:]), cal.params_text(best.params))
    assert lines[0].startswith("start 1/1: textbook") and len(lines) > 3
    assert best.train.spacing_rmse_m < 0.05 and best.val.spacing_rmse_m < 0.05
    assert searches[0].points[0].train.spacing_rmse_m > 1.0  # the start was far off
    for name in cal.FREE:
        assert getattr(best.params, name) == pytest.approx(getattr(TRUE, name), rel=0.05), name


@pytest.fixture
def models_copy(sim_models, tmp_path):
    """A copy of the quick models' registry: a calibration adds a version of idm, which the
    other tests' "idm" must not become."""
    out = str(tmp_path / "models")
    shutil.copytree(sim_models, out)
    return out


def _argv(store, models, tmp_path, *more):
    return ["simulate", "--store", store, "--models", models, "--out", str(tmp_path / "sim"),
            "--min-event-s", str(MIN_EVENT_S), *more]  # fmt: skip


@pytest.mark.slow
def test_calibrate_idm_fits_on_training_events_chooses_on_validation_and_registers(
    sim_store, models_copy, tmp_path, capsys, monkeypatch
):
    """``simulate --calibrate-idm`` (a small budget): every replay it makes is of training or
    validation events, the fit's of training ones only; the new version's meta records the
    calibration; it shows, loads and simulates like any IDM."""
    monkeypatch.setattr(cal, "MAX_EVALS", 12)
    monkeypatch.setattr(cal, "PATIENCE", 2)
    ds = find_dataset(_idm(sim_store, models_copy).entry.meta(), sim_store)
    split_of = {s: split for split in ("train", "val", "test") for s in ds.split_segments(split)}
    replayed: list[set[str]] = []
    real_replay = cal.replay

    def spy(model, events, *a, **k):
        replayed.append({split_of[e.event.segment] for e in events})
        return real_replay(model, events, *a, **k)

    monkeypatch.setattr(cal, "replay", spy)
    assert main(_argv(sim_store, models_copy, tmp_path, "--calibrate-idm", "--model", "idm",
                      "--no-store")) == 0  # fmt: skip
    out = capsys.readouterr().out
    print(out)
    assert out.splitlines()[0].startswith("training: ") and "start 1/4: idm:v0001 fit" in out
    assert "registered idm:v0002" in out
    assert replayed and all(s in ({"train"}, {"val"}) for s in replayed)
    assert {"train"} in replayed and {"val"} in replayed  # no replay reads a test event

    entry = Registry(models_copy).resolve("idm:v0002")
    meta = entry.meta()
    r = meta["idm"]
    assert meta["kind"] == "idm" and meta["calibrated_from"] == "idm:v0001"
    assert r["fit"] == cal.FIT_LABEL and set(r["params"]) == {*cal.FREE, "delta"}
    c = r["calibration"]
    for split in ("train", "val"):
        assert c["events"][split]["segments"] == ds.split_segments(split)
        assert {e["segment"] for e in c["events"][split]["events"]} <= set(ds.split_segments(split))
    assert [s["label"] for s in c["starts"]] == ["idm:v0001 fit", "textbook", "cautious", "brisk"]
    chosen = min(c["searches"], key=lambda s: s["best"]["val"]["objective"])
    assert c["chosen"]["start"] == chosen["label"]
    assert r["params"] == chosen["best"]["params"]
    assert {"val_mae", "val_mae_x", "val_mae_front"} <= set(r) and set(r["val_mae"]) == {
        "idm", "zero"
    }  # fmt: skip
    assert entry.metrics()["mae_x"] > 0  # evaluated on test as a trained model is

    assert main(["models", "show", "idm:v0002", "--models", models_copy]) == 0
    shown = capsys.readouterr().out
    assert "IDM fit: closed-loop/spacing_rmse" in shown and "closed-loop calibration" in shown
    assert f"v0            {r['params']['v0']:.4f} m/s" in shown
    assert "chosen on validation" in shown

    loaded = _idm(sim_store, models_copy, "idm:v0002")
    assert loaded.trained.model.params == IDMParams(**r["params"])
    sim = tmp_path / "replays"
    argv = ["simulate", "--store", sim_store, "--models", models_copy, "--out", str(sim),
            "--min-event-s", str(MIN_EVENT_S), "--model", "idm:v0001", "--model", "idm:v0002",
            "--no-store"]  # fmt: skip
    assert main(argv) == 0
    (summary,) = sim.glob("*/summary.json")
    models = json.loads(summary.read_text())["models"]
    assert set(models) == {"idm:v0001", "idm:v0002"}
    assert models["idm:v0002"]["failures"] == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    ("more", "message"),
    [
        (["--model", "idm", "--min-event-s", "1000"], "no events in the "),
        (["--model", "idm", "--model", "zero"], "--calibrate-idm calibrates one IDM"),
        (["--model", "zero"], "--calibrate-idm calibrates one IDM"),
        (["--model", "idm", "--platoon", "3"], "--calibrate-idm replays logged events"),
    ],
)
def test_a_bad_calibration_is_one_line_and_exit_2(sim_store, models_copy, tmp_path, capsys,
                                                  more, message):  # fmt: skip
    code = main(_argv(sim_store, models_copy, tmp_path, "--calibrate-idm", *more))
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("drivecast simulate: ") and err.count("\n") == 1, err
    assert message in err
    assert [e.version for e in Registry(models_copy).versions("idm")] == ["v0001"]
