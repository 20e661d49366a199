"""The signal ahead on the car's lane: lanes, stop points ahead, behind and on other lanes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from feature_store import signals as sg
from feature_store.schema import SIGNAL_STATES

STOP, GO, CAUTION, UNKNOWN = (SIGNAL_STATES.index(n) for n in ("STOP", "GO", "CAUTION", "UNKNOWN"))


def straight(y: float, x0: float, x1: float, step: float = 5.0) -> np.ndarray:
    """A lane along x at ``y``, from x0 to x1 (its direction of travel)."""
    n = int(abs(x1 - x0) / step) + 1
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)


# Two lanes east (y = 0 and the next one at y = 3.7), one continuing into a junction lane and
# on; one oncoming lane west at y = -3.7 ... all in metres.
LANES = sg.LaneGraph(
    ids=np.array([10, 11, 12, 20, 30]),
    polylines=(
        straight(0.0, 0.0, 100.0),
        straight(0.0, 100.0, 120.0),
        straight(0.0, 120.0, 300.0),
        straight(3.7, 0.0, 300.0),
        straight(-3.7, 300.0, 0.0),
    ),
    exits=((11,), (12,), (), (), ()),
)


def signals(rows, t=0) -> sg.SignalInputs:
    """Lane states at timestamp ``t``: rows of (lane id, state code, x, y)."""
    return sg.SignalInputs(
        LANES,
        np.full(len(rows), t, dtype=np.int64),
        np.array([r[0] for r in rows], dtype=np.int64),
        np.array([r[1] for r in rows], dtype=np.int64),
        np.array([(r[2], r[3], 0.0) for r in rows], dtype=float).reshape(-1, 3),
    )


def ahead(sig: sg.SignalInputs, x: float, y: float = 0.0, heading: float = 0.0):
    state, dist = sg.signal_ahead(sig, np.array([0]), np.array([[x, y]]), np.array([heading]))
    return int(state[0]), float(dist[0])


def test_a_stop_point_ahead_on_the_lane_gives_its_distance_along_the_lanes():
    sig = signals([(11, STOP, 100.0, 0.0)])  # at the start of the junction lane
    assert ahead(sig, 30.0) == (STOP, pytest.approx(70.0))
    assert ahead(sig, 99.5, y=1.0) == (STOP, pytest.approx(0.5))  # a metre off the centre
    # A stop point on the car's own lane, part-way along it.
    assert ahead(signals([(12, GO, 150.0, 0.0)]), 130.0) == (GO, pytest.approx(20.0))


def test_a_stop_point_behind_the_car_is_passed_and_the_next_one_counts():
    sig = signals([(11, STOP, 100.0, 0.0), (12, CAUTION, 200.0, 0.0)])
    assert ahead(sig, 105.0) == (CAUTION, pytest.approx(95.0))
    state, dist = ahead(signals([(11, STOP, 100.0, 0.0)]), 110.0)
    assert state == -1 and math.isnan(dist)


def test_a_stop_point_on_another_lane_is_ignored():
    beside = signals([(20, STOP, 100.0, 3.7)])  # the next lane over
    assert ahead(beside, 30.0)[0] == -1
    assert ahead(beside, 30.0, y=3.7) == (STOP, pytest.approx(70.0))  # from that lane it counts
    oncoming = signals([(30, STOP, 150.0, -3.7)])
    assert ahead(oncoming, 30.0)[0] == -1
    # On the oncoming lane but heading east: not that lane's car; no lane of its heading there.
    assert ahead(oncoming, 200.0, y=-3.7)[0] == -1
    assert ahead(oncoming, 200.0, y=-3.7, heading=math.pi) == (STOP, pytest.approx(50.0))


def test_out_of_range_off_every_lane_and_other_timestamps_give_none():
    far = signals([(12, STOP, 250.0, 0.0)])
    assert ahead(far, 50.0)[0] == -1  # 200 m along the lanes: beyond RANGE_M
    assert ahead(far, 120.0) == (STOP, pytest.approx(130.0))
    assert ahead(signals([(11, STOP, 100.0, 0.0)]), 30.0, y=12.0)[0] == -1  # on no lane
    later = signals([(11, STOP, 100.0, 0.0)], t=100_000)
    assert ahead(later, 30.0)[0] == -1  # that state is of another step


def test_the_nearest_stop_over_every_branch_counts():
    fork = sg.LaneGraph(
        ids=np.array([1, 2, 3]),
        polylines=(straight(0.0, 0.0, 50.0), straight(0.0, 50.0, 100.0),
                   np.array([[50.0, 0.0], [60.0, 10.0], [70.0, 20.0]])),
        exits=((2, 3), (), ()),
    )  # fmt: skip
    stops = {1: [(40.0, 0)], 2: [(10.0, 1)]}
    assert sg.distance_ahead(fork, 0, 5.0, {2: [(30.0, 7)], 1: []}) == (pytest.approx(75.0), 7)
    assert sg.distance_ahead(fork, 0, 45.0, stops) == (pytest.approx(15.0), 1)
    both = {1: [(20.0, 3)], 2: [(30.0, 4)]}  # 20 m along the straight branch, 30 m up the turn
    assert sg.distance_ahead(fork, 0, 10.0, both) == (pytest.approx(60.0), 3)


def test_stop_levels():
    codes = np.array([-1] + list(range(len(SIGNAL_STATES))) + [99])
    level = sg.stop_level(codes)
    by_name = dict(zip(SIGNAL_STATES, level[1:-1], strict=True))
    assert level[0] == 0.0 and np.isnan(level[-1]) and np.isnan(by_name["UNKNOWN"])
    assert by_name["GO"] == by_name["ARROW_GO"] == 0.0
    assert by_name["CAUTION"] == by_name["ARROW_CAUTION"] == by_name["FLASHING_CAUTION"] == 1.0
    assert by_name["STOP"] == by_name["ARROW_STOP"] == by_name["FLASHING_STOP"] == 2.0
