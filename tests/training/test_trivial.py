"""The trivial baselines: what they predict, and that they are registry models like any other."""

import numpy as np
import pytest

from training.checkpoint import load_checkpoint, save_checkpoint
from training.trivial import TrivialBaseline


def test_persist_holds_the_last_observed_targets_and_zero_is_zero(tmp_path):
    names = ["speed", "accel_long_mps2", "gap", "accel_lat_mps2"]
    x = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)  # (B, T, F)
    p = TrivialBaseline.for_recipe("persist", names, ["accel_long_mps2", "accel_lat_mps2"], 5)
    out = p.predict(x)
    assert out.shape == (2, 5, 2) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0], np.tile([x[0, -1, 1], x[0, -1, 3]], (5, 1)))
    np.testing.assert_array_equal(out[1, :, 0], [x[1, -1, 1]] * 5)
    z = TrivialBaseline.for_recipe("zero", names, ["accel_long_mps2", "accel_lat_mps2"], 5)
    assert not z.predict(x).any() and z.predict(x).shape == (2, 5, 2)
    save_checkpoint(tmp_path / "p.pt", p)
    back, _, _ = load_checkpoint(tmp_path / "p.pt")
    np.testing.assert_array_equal(back.predict(x), out)


def test_persist_needs_the_past_targets_among_the_inputs():
    with pytest.raises(ValueError, match="lack \\['ax'\\]"):
        TrivialBaseline.for_recipe("persist", ["vx", "vy"], ["ax"], 5)
    TrivialBaseline.for_recipe("zero", ["vx", "vy"], ["ax"], 5)  # zero needs nothing


@pytest.mark.slow
def test_trivial_baselines_are_registered_and_evaluated_on_the_same_windows(trained):
    session, entries = trained
    t, _, _ = session.tensors()
    test = t.splits["test"]
    pred, true = entries["persist"].predictions()
    np.testing.assert_array_equal(true, test.y.numpy())
    cols = [t.feature_names.index(n) for n in t.target_names]
    np.testing.assert_allclose(pred[:, 2], test.x_raw[:, -1, cols], rtol=1e-6)
    assert not entries["zero"].predictions()[0].any()
    lstm = entries["lstm_12"].predictions()
    assert lstm[1].shape == true.shape and (lstm[1] == true).all()  # same windows
    assert entries["persist"].meta()["kind"] == "trivial"
