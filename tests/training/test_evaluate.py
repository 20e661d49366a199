"""Metrics against a hand computation; evaluation never sees a training segment."""

import numpy as np
import pytest

from training.evaluate import check_disjoint, metrics


def test_metrics_match_a_hand_computation():
    true = np.zeros((2, 2, 2), np.float32)  # (W, P, K)
    pred = np.array([[[1.0, -2.0], [0.0, 0.0]], [[-1.0, 0.0], [2.0, 4.0]]], np.float32)
    m = metrics(pred, true)
    # x errors: 1, 0, -1, 2 → MAE 4/4 = 1, RMSE sqrt(6/4); y errors: -2, 0, 0, 4 → 6/4, sqrt(20/4)
    assert m["mae_x"] == pytest.approx(1.0)
    assert m["rmse_x"] == pytest.approx(np.sqrt(1.5))
    assert m["mae_y"] == pytest.approx(1.5)
    assert m["rmse_y"] == pytest.approx(np.sqrt(5.0))
    assert m["mae_by_step_x"] == pytest.approx([1.0, 1.0])  # step 1: |1|,|-1|; step 2: 0, 2
    assert m["mae_by_step_y"] == pytest.approx([1.0, 2.0])
    assert m["n_windows"] == 2


def test_metrics_reject_mismatched_shapes():
    with pytest.raises(ValueError):
        metrics(np.zeros((2, 5, 2)), np.zeros((2, 5, 3)))


def test_check_disjoint_raises_on_a_shared_segment():
    check_disjoint(["a", "b"], ["c"])
    with pytest.raises(ValueError, match="training segments"):
        check_disjoint(["a", "b"], ["b", "c"])


@pytest.mark.slow
def test_evaluation_never_sees_a_training_segment(trained):
    session, entries = trained
    t, _, _ = session.tensors()
    seen = set(t.splits["train"].segment) | set(t.splits["val"].segment)
    assert seen and set(t.splits["test"].segment)
    assert not set(t.splits["test"].segment) & seen
    for e in entries.values():
        meta = e.meta()
        test = set(meta["test_segments"])
        assert test and not test & (set(meta["train_segments"]) | set(meta["val_segments"]))
        assert e.metrics()["n_windows"] == len(t.splits["test"])


@pytest.mark.slow
def test_stored_metrics_are_those_of_the_stored_predictions(trained):
    _, entries = trained
    e = entries["lstm_12"]
    pred, true = e.predictions()
    m = e.metrics()
    assert m["mae_x"] == pytest.approx(np.abs(pred[..., 0] - true[..., 0]).mean())
    assert m["mae_y"] == pytest.approx(np.abs(pred[..., 1] - true[..., 1]).mean())


def test_horizon_errors_average_to_the_mae_by_step():
    from training.evaluate import Evaluation

    rng = np.random.default_rng(0)
    true = rng.normal(size=(8, 5, 2)).astype(np.float32)
    pred = (true + rng.normal(size=true.shape)).astype(np.float32)
    keys = {"segment": np.array(["a"] * 8), "timestamp_micros": np.arange(8),
            "frame_index": np.arange(8, dtype=np.int32)}  # fmt: skip
    ev = Evaluation("m", "v0001", "d", ["ax", "ay"], pred, true, **keys)
    assert ev.horizon_errors(1).shape == (8, 5)
    for k, axis in enumerate(("x", "y")):
        by_step = ev.horizon_errors(k).mean(axis=0)
        assert by_step == pytest.approx(metrics(pred, true)[f"mae_by_step_{axis}"], abs=1e-9)
