"""Moving averages: shrinking edge windows by hand, as SQL's ROWS BETWEEN computes them."""

import numpy as np
import pytest

from feature_store.smoothing import centred_moving_average, trailing_moving_average


def test_centred_window_3_edges_by_hand():
    x = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    # Row 0 averages rows 0..1 only, row 4 rows 3..4 only.
    np.testing.assert_allclose(centred_moving_average(x, 3), [1.5, 2.0, 3.0, 17 / 3, 7.0])


def test_centred_window_9_paper():
    x = np.arange(12, dtype=float)
    out = centred_moving_average(x, 9)
    # Row 0: mean(0..4) = 2; row 1: mean(0..5) = 2.5; row 4: mean(0..8) = 4; row 5: mean(1..9);
    # row 11: mean(7..11) = 9.
    np.testing.assert_allclose(out[[0, 1, 4, 5, 11]], [2.0, 2.5, 4.0, 5.0, 9.0])


def test_trailing_is_causal_with_shrinking_start():
    x = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    np.testing.assert_allclose(trailing_moving_average(x, 3), [1.0, 1.5, 2.0, 3.0, 17 / 3])
    changed_future = x.copy()
    changed_future[3:] = [-100.0, 50.0]
    np.testing.assert_allclose(
        trailing_moving_average(changed_future, 3)[:3], trailing_moving_average(x, 3)[:3]
    )


def test_columns_are_independent_and_window_1_is_identity():
    x = np.array([[1.0, 10.0], [3.0, 30.0], [5.0, 50.0]])
    np.testing.assert_allclose(centred_moving_average(x, 3), [[2, 20], [3, 30], [4, 40]])
    np.testing.assert_allclose(trailing_moving_average(x, 1), x)
    np.testing.assert_allclose(centred_moving_average(x, 1), x)


def test_nan_reaches_only_windows_that_contain_it():
    x = np.array([1.0, 2.0, np.nan, 4.0, 5.0, 6.0])
    out = trailing_moving_average(x, 2)
    np.testing.assert_allclose(out[[0, 1, 4, 5]], [1.0, 1.5, 4.5, 5.5])
    assert np.isnan(out[2]) and np.isnan(out[3])


def test_bad_windows_rejected():
    with pytest.raises(ValueError):
        centred_moving_average(np.zeros(5), 4)
    with pytest.raises(ValueError):
        trailing_moving_average(np.zeros(5), 0)
