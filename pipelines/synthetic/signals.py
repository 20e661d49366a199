"""Traffic lights: signalised junctions on the road, each on a fixed cycle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.synthetic.ego import EGO_START_S_M
from pipelines.synthetic.scene import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW

JUNCTION_WIDTH_M = 18.0  # stop line to the far-side stop line of the oncoming direction


@dataclass(frozen=True)
class Signal:
    """A signalised junction: stop line of the Waymo car's direction at ``stop_s_m`` and a
    fixed cycle (green, yellow, red, seconds) shifted by ``offset_s``. The oncoming direction
    shares the phase, its stop line ``JUNCTION_WIDTH_M`` further along."""

    stop_s_m: float
    green_s: float
    yellow_s: float
    red_s: float
    offset_s: float

    def state(self, t_s: float) -> str:
        phase = (t_s + self.offset_s) % (self.green_s + self.yellow_s + self.red_s)
        if phase < self.green_s:
            return LIGHT_GREEN
        if phase < self.green_s + self.yellow_s:
            return LIGHT_YELLOW
        return LIGHT_RED


def place_signals(rng: np.random.Generator, v_lim: float, duration_s: float) -> list[Signal]:
    """Zero to two junctions (at least 80 m apart) ahead of the Waymo car, within the reach of
    a drive at 0.8x the speed limit ``v_lim`` (m/s) for ``duration_s``; sorted by stop line."""
    reach = EGO_START_S_M + 0.8 * v_lim * duration_s
    signals: list[Signal] = []
    n_signals = int(rng.choice((0, 1, 2), p=(0.45, 0.4, 0.15)))
    for _ in range(n_signals):
        stop_s = float(rng.uniform(EGO_START_S_M + 50.0, max(EGO_START_S_M + 60.0, reach)))
        if all(abs(stop_s - g.stop_s_m) > 80.0 for g in signals):
            green, yellow, red = rng.uniform(8, 20), 3.5, rng.uniform(8, 15)
            signals.append(Signal(stop_s, green, yellow, red, rng.uniform(0, green + yellow + red)))
    signals.sort(key=lambda g: g.stop_s_m)
    return signals
