"""Car-following events: the stretches of a segment that a replay drives (pure functions).

An *event* is a maximal stretch of consecutive frames of one evenly sampled run
(``run_index``) where the corrected detector finds a front car (``front_found``), it is the
same object throughout (``front_id``), and its path gap ``front_gap_m`` is under
``MAX_GAP_M``; it lasts at least ``min_event_s`` seconds (last timestamp minus first) and has
more frames than the model's history window, so the model drives at least one step. A dropout
of at most ``MAX_DROPOUT_FRAMES`` frames (no front car, or another one, or a gap of 60 m or
more) between two stretches of the same car does not end the event: the replay interpolates
the leader's columns over it (simulation/store_io.py), as a tracker would carry the car.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_GAP_M = 60.0  # beyond this a front car hardly constrains the follower
DEFAULT_MIN_EVENT_S = 8.0
# The detector loses a car for a frame or two now and then (a missed label, a bend at the
# corridor's edge): the same car before and after so short a dropout is one event.
MAX_DROPOUT_FRAMES = 3


@dataclass(frozen=True)
class Event:
    """One event: frames ``first`` .. ``last`` (inclusive, positions in the segment's
    time-ordered frames) of ``segment``, following the object ``leader_id``."""

    segment: str
    first: int
    last: int
    leader_id: str
    duration_s: float

    @property
    def n_frames(self) -> int:
        return self.last - self.first + 1


def find_events(
    segment: str,
    timestamp_micros: np.ndarray,
    run_index: np.ndarray,
    front_found: np.ndarray,
    front_id: np.ndarray,
    front_gap_m: np.ndarray,
    min_event_s: float = DEFAULT_MIN_EVENT_S,
    min_frames: int = 2,
    max_gap_m: float = MAX_GAP_M,
    max_dropout_frames: int = MAX_DROPOUT_FRAMES,
) -> list[Event]:
    """The events of one segment's frames ``(T,)`` each, in time order (module docstring);
    ``min_frames``: the fewest frames an event may have (the model's history + 1)."""
    t = np.asarray(timestamp_micros, np.int64)
    ids = np.asarray(front_id, dtype=object)
    runs = np.asarray(run_index)
    ok = np.asarray(front_found, bool) & (np.asarray(front_gap_m, float) < max_gap_m)
    ok &= np.array([bool(i) for i in ids], dtype=bool) if len(ids) else ok
    stretches: list[list[int]] = []  # [first, last] of consecutive frames of one car
    for i in np.flatnonzero(ok):
        last = stretches[-1] if stretches else None
        if (
            last is not None
            and last[1] == i - 1
            and ids[i] == ids[last[0]]
            and (runs[i] == runs[last[0]])
        ):
            last[1] = int(i)
        else:
            stretches.append([int(i), int(i)])
    merged: list[list[int]] = []
    for first, last in stretches:
        # The latest event of the same car that ended at most a dropout ago; any other car's
        # frames after it lie inside that dropout and are dropped with it.
        back = len(merged) - 1
        while back >= 0 and first - merged[back][1] - 1 <= max_dropout_frames:
            m = merged[back]
            if ids[m[0]] == ids[first] and runs[m[0]] == runs[first]:
                break
            back -= 1
        if back >= 0 and first - merged[back][1] - 1 <= max_dropout_frames:
            merged[back][1] = last
            del merged[back + 1 :]
        else:
            merged.append([first, last])
    out = []
    for first, last in merged:
        duration = (t[last] - t[first]) * 1e-6
        if duration >= min_event_s and last - first + 1 >= min_frames:
            out.append(Event(segment, first, last, str(ids[first]), float(duration)))
    return out


def dropouts(front_found: np.ndarray, front_id: np.ndarray, event: Event) -> np.ndarray:
    """``(n,)`` bool over the event's frames: where the detector did not report its leader
    (bridged: the front car's columns are interpolated there)."""
    s = slice(event.first, event.last + 1)
    ids = np.asarray(front_id, dtype=object)[s]
    return ~np.asarray(front_found, bool)[s] | (ids != event.leader_id)
