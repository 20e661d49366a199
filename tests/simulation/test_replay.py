"""The replay on a small synthetic world's test events, with real `--quick` models: the
kinematics integrate, the leader is the log, the simulated features are the ETL's, batching
changes nothing, IDM does not collide, a NaN ends only its own event."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feature_store import catalog
from feature_store import kinematics as kin
from feature_store.datasets import find_dataset
from serving.predictor import load_predictor
from simulation.replay import replay
from simulation.store_io import load_events
from tests.simulation.conftest import MIN_EVENT_S
from training.registry import Registry

pytestmark = pytest.mark.slow
EGO_FRONT_M = 2.6


def _model(store, models, name):
    registry = Registry(models)
    return load_predictor(registry.resolve(name), store, registry)


@pytest.fixture(scope="module")
def events(sim_store, sim_models):
    p = _model(sim_store, sim_models, "lstm_12")
    keys = find_dataset(p.entry.meta(), sim_store).frame_keys()
    tests = sorted({s for s, d in zip(keys.column("segment").to_pylist(),
                                      keys.column("dataset_split").to_pylist(), strict=True)
                    if d == "test"})  # fmt: skip
    found = load_events(sim_store, tests, list(p.inputs), MIN_EVENT_S, p.history + 1)
    assert len(found) >= 3, "the small world should give several events"
    return found


@pytest.fixture(scope="module")
def lstm_replay(sim_store, sim_models, events):
    return replay(_model(sim_store, sim_models, "lstm_12"), events, EGO_FRONT_M)


def test_positions_integrate_speeds_and_speeds_integrate_accelerations(lstm_replay):
    for r in lstm_replay.rollouts:
        dt = r.dt_s[1:]
        assert np.allclose(np.diff(r.position_m), (r.speed_mps[1:] + r.speed_mps[:-1]) / 2 * dt)
        assert np.allclose(np.diff(r.speed_mps), r.accel_mps2[1:] * dt)
        assert np.all(r.speed_mps >= 0)
        assert np.all(r.accel_mps2[1:] >= -9.0 - 1e-9) and np.all(r.accel_mps2[1:] <= 5 + 1e-9)


def test_the_simulated_acceleration_is_the_etls_velocity_difference(lstm_replay):
    for r in lstm_replay.rollouts:
        etl = kin.acceleration_from_velocity(r.timestamp_micros, r.speed_mps)
        assert np.allclose(etl[1:], r.accel_mps2[1:])


def test_the_leader_is_the_log_and_step_0_is_the_logged_state(sim_store, lstm_replay):
    moved, bridged = 0.0, 0
    for r in lstm_replay.rollouts:
        leader = r.position_m + r.gap_m
        assert np.allclose(leader, r.logged_position_m + r.logged_gap_m)
        for a, b in ((r.position_m, r.logged_position_m), (r.speed_mps, r.logged_speed_mps),
                     (r.gap_m, r.logged_gap_m)):  # fmt: skip
            assert a[0] == b[0]
        moved = max(moved, float(np.abs(r.speed_mps - r.logged_speed_mps).max()))
        seg = r.event.segment
        logged = catalog.query(
            sim_store, f"SELECT timestamp_micros, speed_long_mps, front_gap_m, front_found, "
            f"front_id FROM frames "
            f"WHERE segment = '{seg}' ORDER BY timestamp_micros",
        )  # fmt: skip
        ts = logged.column("timestamp_micros").to_numpy()
        rows = np.searchsorted(ts, r.timestamp_micros)
        assert np.array_equal(ts[rows], r.timestamp_micros)
        assert np.allclose(logged.column("speed_long_mps").to_numpy()[rows], r.logged_speed_mps)
        gap = logged.column("front_gap_m").to_numpy()[rows] - EGO_FRONT_M
        seen = logged.column("front_found").to_numpy(zero_copy_only=False)[rows] & (
            np.asarray(logged.column("front_id").to_pylist(), dtype=object)[rows]
            == r.event.leader_id
        )
        bridged += int((~seen).sum())
        assert np.allclose(gap[seen], r.logged_gap_m[seen])  # a dropout's gap is interpolated
        assert np.all((r.logged_gap_m > 0) & (r.logged_gap_m < 60))
    assert moved > 0.1, "the model should drive, not copy the log"
    assert bridged > 0, "this world's detector drops its leader now and then"


def test_stepping_all_events_together_equals_stepping_each_alone(sim_store, sim_models, events,
                                                                 lstm_replay):  # fmt: skip
    p = _model(sim_store, sim_models, "lstm_12")
    for i in (0, len(events) - 1):
        (alone,) = replay(p, [events[i]], EGO_FRONT_M).rollouts
        together = lstm_replay.rollouts[i]
        assert alone.steps == together.steps
        assert np.allclose(alone.gap_m, together.gap_m, atol=1e-4)


@pytest.mark.parametrize("name", ["idm", "zero"])
def test_idm_and_zero_on_the_replays(sim_store, sim_models, events, name):
    """IDM never collides here. ``zero`` (constant speed) is measured, not asserted: behind a
    leader that brakes, holding speed must close the gap (see the report)."""
    out = replay(_model(sim_store, sim_models, name), events, EGO_FRONT_M)
    assert not any(r.failed for r in out.rollouts)
    if name == "idm":
        assert not any(r.collided for r in out.rollouts)
        assert min(r.gap_m.min() for r in out.rollouts) > 0
    else:
        assert all(np.allclose(r.accel_mps2[1:][r.speed_mps[1:] > 0], 0) for r in out.rollouts)


def test_a_model_returning_nan_ends_its_event_as_a_failure_and_the_rest_go_on(
    sim_store, sim_models, events, lstm_replay
):
    """A NaN in one event's logged lateral offset (an input the replay does not change) makes
    the real model return NaN there; that event ends, failed, at that frame."""
    p = _model(sim_store, sim_models, "lstm_12")
    bad = dataclasses.replace(events[1], columns=dict(events[1].columns))
    dy = bad.columns["front_dy_m"].copy()
    at = p.history + 5  # an event's frame (its step at - history + 1)
    dy[at] = np.nan
    bad.columns["front_dy_m"] = dy
    out = replay(p, [events[0], bad, *events[2:]], EGO_FRONT_M).rollouts
    assert out[1].failed and not out[1].collided
    # The prediction made at frame ``at`` is the first to read the NaN: the rollout ends there.
    assert out[1].steps == at - p.history + 2
    assert not any(r.failed for i, r in enumerate(out) if i != 1)
    assert out[0].steps == lstm_replay.rollouts[0].steps
