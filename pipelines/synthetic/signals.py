"""Traffic lights: signalised junctions on the road, on a fixed cycle or actuated.

A fixed-cycle light cycles green, yellow, red whatever the traffic. An actuated one rests in
green for the main road, as semi-actuated signals do, until a side street calls for its phase:
here that happens as the Waymo car comes up to it with no car of its lane between it and the
line, once stopping would take ``stop_decel_mps2`` (the simulation sets ``t_change_s``). So the
camera sees the light turn while the car is 20-80 m away, and the car stops for it. It then
shows yellow, red, and green again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.synthetic.ego import EGO_START_S_M
from pipelines.synthetic.scene import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW
from pipelines.synthetic.timeline import FRAME_DT_S, WARMUP_STEPS

JUNCTION_WIDTH_M = 18.0  # stop line to the far-side stop line of the oncoming direction
TRIGGER_RANGE_M = (20.0, 80.0)  # an actuated light turns while the Waymo car is this far away
STOP_DECEL_MPS2 = (2.0, 3.0)  # the deceleration a stop would take when it turns (drawn)
ACTUATED_SHARE = 0.8  # of the randomly placed junctions
# A light turns for a stop at most this much gentler than the driver's accepted yellow
# deceleration (margin for the pedal lag).
STOPPABLE_MARGIN = 1.1
# A street of actuated junctions (the light_change scenario): the first turns for the car this
# long into the recorded frames (s), the next ones are a block (stop line to stop line, m,
# beyond the junction) further on each.
FIRST_TURN_S = (1.5, 5.0)
STREET_JUNCTIONS = 4
BLOCK_M = (40.0, 80.0)
SIDE_RED_S = (1.5, 4.0)  # an actuated light's red: a pedestrian phase or a short side street


@dataclass(frozen=True)
class Signal:
    """A signalised junction: stop line of the Waymo car's direction at ``stop_s_m`` and a
    cycle (green, yellow, red, seconds) shifted by ``offset_s``. The oncoming direction
    shares the phase, its stop line ``JUNCTION_WIDTH_M`` further along.

    Actuated when ``stop_decel_mps2`` is set: green until ``t_change_s`` (inf: not yet
    called), then ``yellow_s`` of yellow, ``red_s`` of red, and green for the rest.
    """

    stop_s_m: float
    green_s: float
    yellow_s: float
    red_s: float
    offset_s: float
    stop_decel_mps2: float = math.nan
    t_change_s: float = math.inf

    @property
    def actuated(self) -> bool:
        return not math.isnan(self.stop_decel_mps2)

    def state(self, t_s: float) -> str:
        if self.actuated:
            since = t_s - self.t_change_s
            if since < 0.0 or since >= self.yellow_s + self.red_s:
                return LIGHT_GREEN
            return LIGHT_YELLOW if since < self.yellow_s else LIGHT_RED
        phase = (t_s + self.offset_s) % (self.green_s + self.yellow_s + self.red_s)
        if phase < self.green_s:
            return LIGHT_GREEN
        if phase < self.green_s + self.yellow_s:
            return LIGHT_YELLOW
        return LIGHT_RED


def stopping_distance_m(speed_mps: float, reaction_s: float, decel_mps2: float) -> float:
    """Metres a car at ``speed_mps`` covers reacting for ``reaction_s``, then braking at a
    constant ``decel_mps2`` to a stop."""
    return speed_mps * reaction_s + speed_mps**2 / (2.0 * decel_mps2)


def should_turn(
    g: Signal,
    distance_m: float,
    speed_mps: float,
    reaction_s: float,
    accept_decel_mps2: float,
    lead_between: bool,
) -> bool:
    """Whether actuated ``g``, still resting in green, turns now for the Waymo car
    ``distance_m`` before its stop line at ``speed_mps``: within ``TRIGGER_RANGE_M``, no car
    of its lane in between, once stopping (after ``reaction_s``) would take
    ``g.stop_decel_mps2`` or the most the driver accepts at yellow (over
    ``STOPPABLE_MARGIN``), whichever is less, and never once it could no longer stop within
    what it accepts."""
    if not g.actuated or math.isfinite(g.t_change_s) or lead_between:
        return False
    if not TRIGGER_RANGE_M[0] <= distance_m <= TRIGGER_RANGE_M[1]:
        return False
    if distance_m <= stopping_distance_m(speed_mps, reaction_s, accept_decel_mps2):
        return False  # it would drive through the yellow: no stop, no cue
    decel = min(g.stop_decel_mps2, accept_decel_mps2 / STOPPABLE_MARGIN)
    return distance_m <= stopping_distance_m(speed_mps, reaction_s, decel)


def _actuated(rng: np.random.Generator, stop_s: float, v_lim: float) -> Signal:
    """An actuated junction: ITE yellow (1 s + v / 6 m/s^2), a short side-street red."""
    decel = float(rng.uniform(*STOP_DECEL_MPS2))
    return Signal(stop_s, math.inf, 1.0 + v_lim / 6.0, float(rng.uniform(*SIDE_RED_S)), 0.0, decel)


def place_signals(
    rng: np.random.Generator,
    v_lim: float,
    duration_s: float,
    light_change: tuple[float, float] | None = None,
    junctions: bool = True,
) -> list[Signal]:
    """Zero to two junctions (at least 80 m apart) ahead of the Waymo car, within the reach of
    a drive at 0.8x the speed limit ``v_lim`` (m/s) for ``duration_s``, each actuated with
    probability ``ACTUATED_SHARE`` (none unless ``junctions``); sorted by stop line.

    ``light_change`` = (the car's expected speed, m/s; its reaction time, s) adds a street of
    ``STREET_JUNCTIONS`` actuated junctions (others that crowd them are dropped): the first
    placed so that it turns for the car ``FIRST_TURN_S`` into the recorded frames, each next
    one ``BLOCK_M`` past the one before (city blocks), which may turn too once the car is off
    again.
    """
    reach = EGO_START_S_M + 0.8 * v_lim * duration_s
    signals: list[Signal] = []
    n_signals = int(rng.choice((0, 1, 2), p=(0.3, 0.45, 0.25))) if junctions else 0
    for _ in range(n_signals):
        stop_s = float(rng.uniform(EGO_START_S_M + 50.0, max(EGO_START_S_M + 60.0, reach)))
        if all(abs(stop_s - g.stop_s_m) > 80.0 for g in signals):
            if rng.random() < ACTUATED_SHARE:
                signals.append(_actuated(rng, stop_s, v_lim))
                continue
            green, yellow, red = rng.uniform(8, 20), 3.5, rng.uniform(8, 15)
            signals.append(Signal(stop_s, green, yellow, red, rng.uniform(0, green + yellow + red)))
    if light_change is None:
        signals.sort(key=lambda g: g.stop_s_m)
        return signals
    v, reaction_s = light_change
    t_turn = WARMUP_STEPS * FRAME_DT_S + float(rng.uniform(*FIRST_TURN_S))
    g = _actuated(rng, 0.0, v_lim)
    turn_m = min(stopping_distance_m(v, reaction_s, g.stop_decel_mps2), TRIGGER_RANGE_M[1])
    stop_s = EGO_START_S_M + max(turn_m, TRIGGER_RANGE_M[0]) + v * t_turn
    street = [Signal(stop_s, g.green_s, g.yellow_s, g.red_s, 0.0, g.stop_decel_mps2)]
    for _ in range(STREET_JUNCTIONS - 1):
        stop_s += JUNCTION_WIDTH_M + float(rng.uniform(*BLOCK_M))
        street.append(_actuated(rng, stop_s, v_lim))
    signals = [s for s in signals if all(abs(s.stop_s_m - g.stop_s_m) > 80.0 for g in street)]
    return sorted(signals + street, key=lambda g: g.stop_s_m)
