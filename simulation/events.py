"""Car-following events: the stretches of a segment that a replay drives (pure functions).

An *event* is a maximal stretch of consecutive frames of one evenly sampled run
(``run_index``) where the corrected detector finds a front car (``front_found``), it is the
same object throughout (``front_id``), and its path gap ``front_gap_m`` is under
``MAX_GAP_M``; it lasts at least ``min_event_s`` seconds (last timestamp minus first) and has
more frames than the model's history window, so the model drives at least one step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_GAP_M = 60.0  # beyond this a front car hardly constrains the follower
DEFAULT_MIN_EVENT_S = 8.0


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
) -> list[Event]:
    """The events of one segment's frames ``(T,)`` each, in time order (module docstring);
    ``min_frames``: the fewest frames an event may have (the model's history + 1)."""
    t = np.asarray(timestamp_micros, np.int64)
    ids = np.asarray(front_id, dtype=object)
    ok = np.asarray(front_found, bool) & (np.asarray(front_gap_m, float) < max_gap_m)
    ok &= np.array([bool(i) for i in ids], dtype=bool) if len(ids) else ok
    runs = np.asarray(run_index)
    out: list[Event] = []
    start = None
    for i in range(len(t) + 1):
        same = (
            i < len(t)
            and ok[i]
            and start is not None
            and ids[i] == ids[start]
            and runs[i] == runs[start]
        )
        if same:
            continue
        if start is not None:
            last = i - 1
            duration = (t[last] - t[start]) * 1e-6
            if duration >= min_event_s and last - start + 1 >= min_frames:
                out.append(Event(segment, start, last, str(ids[start]), float(duration)))
        start = i if i < len(t) and ok[i] else None
    return out
