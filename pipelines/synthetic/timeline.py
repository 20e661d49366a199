"""The clock of a synthetic segment: 10 Hz steps, jittered like real camera triggers.

A segment is simulated for ``WARMUP_STEPS`` steps before its first frame, so that it opens
mid-drive; step times are microseconds since the Unix epoch, as ``Frame.timestamp_micros``.
"""

from __future__ import annotations

import numpy as np

FRAME_DT_S = 0.1  # 10 Hz, as the Waymo perception logs
FRAME_JITTER_MICROS = 1500  # timestamps wander this much around the 100 ms grid
WARMUP_STEPS = 40  # simulated before the first frame, so the segment opens mid-drive


def step_times(rng: np.random.Generator, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Times of the ``WARMUP_STEPS + n_frames`` simulation steps: (microseconds since the
    epoch, int64; seconds since the first step, float)."""
    n_steps = WARMUP_STEPS + n_frames
    grid = np.arange(n_steps) * 100_000
    jitter = rng.integers(-FRAME_JITTER_MICROS, FRAME_JITTER_MICROS + 1, size=n_steps)
    t0_micros = 1_550_000_000_000_000 + int(rng.integers(0, 60_000_000_000_000))
    step_micros = t0_micros + grid + jitter
    t_s = (step_micros - step_micros[0]) / 1e6
    return step_micros, t_s
