"""The event rule (simulation/events.py) on hand-made frames."""

from __future__ import annotations

import numpy as np

from simulation.events import dropouts, find_events


def _frames(n: int = 100):
    t = np.arange(n, dtype=np.int64) * 100_000  # 10 Hz
    return {
        "timestamp_micros": t,
        "run_index": np.zeros(n, np.int64),
        "front_found": np.ones(n, bool),
        "front_id": np.array(["a"] * n, dtype=object),
        "front_gap_m": np.full(n, 20.0),
    }


def _events(f, min_event_s=2.0, min_frames=2):
    return find_events("s", f["timestamp_micros"], f["run_index"], f["front_found"],
                       f["front_id"], f["front_gap_m"], min_event_s, min_frames)  # fmt: skip


def test_one_front_car_throughout_is_one_event():
    (e,) = _events(_frames())
    assert (e.first, e.last, e.leader_id) == (0, 99, "a")
    assert e.duration_s == 9.9


def test_a_new_front_car_a_long_dropout_and_a_time_break_each_end_an_event():
    f = _frames()
    f["front_id"][30:] = "b"  # 0..29 a, then b
    f["front_gap_m"][50:54] = 60.0  # 4 frames at 60 m (not under 60 m): longer than a dropout
    f["run_index"][85:] = 1  # a time break before frame 85
    spans = [(e.first, e.last, e.leader_id) for e in _events(f, min_event_s=1.0)]
    assert spans == [(0, 29, "a"), (30, 49, "b"), (54, 84, "b"), (85, 99, "b")]


def test_a_short_dropout_of_the_same_car_is_bridged_but_not_at_the_events_ends():
    f = _frames()
    f["front_found"][[40, 41, 42, 60]] = False  # 3 frames, then 1: both bridged
    f["front_id"][[40, 41, 42, 60]] = ""
    f["front_id"][70] = "c"  # another car for a frame: a dropout of a's too
    f["front_found"][:2] = False  # at the start: the event starts after it
    (e,) = _events(f)
    assert (e.first, e.last, e.leader_id) == (2, 99, "a")
    lost = np.flatnonzero(dropouts(f["front_found"], f["front_id"], e)) + e.first
    assert lost.tolist() == [40, 41, 42, 60, 70]


def test_short_stretches_are_not_events():
    f = _frames()
    f["front_id"][40:] = "b"  # a: 3.9 s, b: 5.9 s
    assert [e.leader_id for e in _events(f, min_event_s=4.0)] == ["b"]
    assert [e.leader_id for e in _events(f, min_event_s=1.0, min_frames=50)] == ["b"]
    assert _events(f, min_event_s=6.0) == []
