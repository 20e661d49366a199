"""The camera-only cues of the Waymo car: what it notices, when it reacts, and the truth flags.

A cue is *raw* while it is in view in a state that calls for a reaction (a red light ahead
that it will stop for, a stopped queue beyond the labels' range, a car blinking towards its
lane, the lead's lit brake lights). The policy *acts* on a cue once its reaction time has
passed (``Onset``; brake lights: at once, as before). The truth sidecar's flag of a cue
(``cue_flags``) is true while the cue is raw, visible in that frame, and the policy reacts to
it or will within the same stretch of the cue: the frames on which a camera shows what is
coming. Pure functions and small state machines; units in the names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipelines.synthetic import policy
from pipelines.synthetic.policy import (
    CUE_BRAKE_LIGHT,
    CUE_FAR_QUEUE,
    CUE_INDICATOR,
    CUE_LIGHT,
    CUES,
    DriverParams,
    Seen,
)

# A far vehicle is a cue when it is this much slower than the Waymo car (both must hold).
FAR_SLOW_FRACTION = 0.6
FAR_SLOW_MARGIN_MPS = 3.0
MERGER_RANGE_M = 60.0  # an indicating car farther ahead than this (gap, m) is not reacted to
# Indicators blink at 1.5 Hz (real ones: 1-2 Hz), lit for the first 55 % of each period.
BLINK_PERIOD_S = 2.0 / 3.0
BLINK_LIT_FRACTION = 0.55


def far_vehicle_is_cue(
    gap_m: float, center_distance_m: float, v_far: float, v_ego: float, sight_m: float,
    label_range_m: float,
) -> bool:  # fmt: skip
    """Whether a vehicle ahead in the ego lane (bumper gap ``gap_m``, centre distance
    ``center_distance_m``) is a far-queue cue: within sight, beyond the labels' range and
    clearly slower (stopped or slow) than the Waymo car."""
    slow = v_far < FAR_SLOW_FRACTION * v_ego and v_ego - v_far > FAR_SLOW_MARGIN_MPS
    return bool(slow and gap_m <= sight_m and center_distance_m > label_range_m)


def blink_lit(t_s: float | np.ndarray, t_on_s: float | np.ndarray) -> np.ndarray:
    """Whether an indicator switched on at ``t_on_s`` is lit at ``t_s`` (lit at once)."""
    phase = np.mod(np.asarray(t_s) - np.asarray(t_on_s), BLINK_PERIOD_S)
    return phase < BLINK_LIT_FRACTION * BLINK_PERIOD_S


@dataclass
class Onset:
    """A reaction delay: ``seen(key)`` is true once the same ``key`` (an agent index, or any
    hashable naming the cue's source) has been raw for ``delay_steps`` steps in a row."""

    delay_steps: int
    key: object = None
    count: int = 0

    def step(self, key: object) -> bool:
        """Advance one step with the cue's source ``key`` (None: no cue); whether it is seen."""
        if key is None:
            self.key, self.count = None, 0
            return False
        self.count = self.count + 1 if key == self.key else 1
        self.key = key
        return self.count > self.delay_steps


@dataclass
class CueRecord:
    """Per simulated step and cue name (``policy.CUES``): raw, acted on (governing the
    command), visible (n_steps,) bool arrays; and the cue governing the command ('' for
    none)."""

    n_steps: int
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    act: dict[str, np.ndarray] = field(default_factory=dict)
    visible: dict[str, np.ndarray] = field(default_factory=dict)
    governing: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for table in (self.raw, self.act, self.visible):
            for name in CUES:
                table.setdefault(name, np.zeros(self.n_steps, dtype=bool))
        if not self.governing:
            self.governing = [""] * self.n_steps


class Eyes:
    """The Waymo car's view of the cues, one step at a time: ``see`` takes what is in view
    (raw cues) and gives what the policy reacts to (``policy.Seen``); ``record`` notes which
    cues its command used. ``rec`` holds both for every step."""

    def __init__(self, params: DriverParams, n_steps: int, dt_s: float, label_range_m: float):
        self.params = params
        self.label_range_m = label_range_m
        delay = max(1, int(round(params.reaction_s / dt_s)))
        self.far = Onset(delay)
        self.merger = Onset(delay)
        self.easing = -1  # the far vehicle it eases off for
        self.rec = CueRecord(n_steps)

    def see(
        self,
        k: int,
        v_ego: float,
        lead: int,
        lead_gap_m: float,
        v_lead: float,
        lead_brake_light: bool,
        lead_center_m: float,
        stop_now_m: float,
        stop_seen_m: float,
        merger: int,
        merger_gap_m: float,
        v_merger: float,
        merger_lit: bool,
    ) -> Seen:
        """Step ``k``: the lead (agent ``lead`` or -1, its bumper gap, speed, brake lights,
        centre distance), the stop line the light ahead calls for now (``stop_now_m``) and as
        last seen a reaction time ago (``stop_seen_m``; inf: none), and a car indicating
        towards the ego lane (``merger`` or -1, gap, speed, lamp lit this step)."""
        p, rec = self.params, self.rec
        has_lead = lead >= 0
        rec.raw[CUE_BRAKE_LIGHT][k] = (
            has_lead and lead_brake_light and lead_gap_m <= p.perception_range_m
        )
        rec.raw[CUE_LIGHT][k] = bool(np.isfinite(stop_now_m))
        far = has_lead and far_vehicle_is_cue(
            lead_gap_m, lead_center_m, v_lead, v_ego, p.sight_range_m, self.label_range_m
        )
        rec.raw[CUE_FAR_QUEUE][k] = far
        if self.far.step(lead if far else None):
            self.easing = lead
        if self.easing != lead:  # a new lead (a cut-in, or none): what it saw is gone
            self.easing = -1
        rec.raw[CUE_INDICATOR][k] = merger >= 0
        noticed = self.merger.step(merger if merger >= 0 else None)
        for name in (CUE_BRAKE_LIGHT, CUE_LIGHT, CUE_FAR_QUEUE):
            rec.visible[name][k] = rec.raw[name][k]
        rec.visible[CUE_INDICATOR][k] = merger >= 0 and merger_lit
        return Seen(
            lead_gap_m=lead_gap_m if has_lead else np.inf,
            lead_speed_mps=v_lead if has_lead else 0.0,
            lead_brake_light=has_lead and lead_brake_light,
            stop_line_gap_m=stop_seen_m,
            far_gap_m=lead_gap_m if self.easing >= 0 else np.inf,
            far_speed_mps=v_lead if self.easing >= 0 else 0.0,
            merger_gap_m=merger_gap_m if noticed else np.inf,
            merger_speed_mps=v_merger if noticed else 0.0,
        )

    def record(self, k: int, decision: policy.Decision) -> None:
        """Note which cue governed the policy's decision at step ``k``: the one it acts on (a
        cue that only shaped a command another one set is not reacted to, so that the flags
        and ``policy_reacting_to`` tell the same story)."""
        for name in CUES:
            self.rec.act[name][k] = decision.governing == name
        self.rec.governing[k] = decision.governing


def episode_flags(raw: np.ndarray, act: np.ndarray) -> np.ndarray:
    """True where ``raw`` is and the policy acts on the cue now or later in the same run of
    ``raw`` (the reaction delay: "is, or is about to be, reacting")."""
    raw = np.asarray(raw, dtype=bool)
    act = np.asarray(act, dtype=bool) & raw
    out = np.zeros_like(raw)
    acted_later = False
    for k in range(len(raw) - 1, -1, -1):  # backwards: does this run act from here on?
        acted_later = raw[k] and (act[k] or acted_later)
        out[k] = acted_later
    return out


def cue_flags(rec: CueRecord, steps: slice) -> dict[str, np.ndarray]:
    """The truth flags ``cue_<name>`` over ``steps``: raw, acted on (now or later in the same
    run) and visible in that frame."""
    out = {}
    for name in CUES:
        flag = episode_flags(rec.raw[name], rec.act[name]) & rec.visible[name]
        out[f"cue_{name}"] = flag[steps].copy()
    return out


def reacting_to(rec: CueRecord, steps: slice) -> list[str]:
    """Per step of ``steps``, the cue governing the command while the policy acts on it."""
    out = []
    for k in range(*steps.indices(rec.n_steps)):
        name = rec.governing[k]
        out.append(name if name and rec.act[name][k] else "")
    return out
