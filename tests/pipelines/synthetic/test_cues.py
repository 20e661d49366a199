"""Tests of the camera-only cues (cues.py, policy.py, signals.py): what the Waymo car notices,
when it reacts, and the truth flags of each frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipelines.synthetic import cues, policy
from pipelines.synthetic.labels import LABEL_RANGE_M
from pipelines.synthetic.signals import TRIGGER_RANGE_M, Signal, should_turn, stopping_distance_m
from pipelines.synthetic.world import FRAME_DT_S, simulate_segment

PARAMS = policy.sample_ego_params(np.random.default_rng(0), 15.0)


def test_onset_sees_a_cue_only_after_the_reaction_time_and_restarts_on_a_new_source():
    onset = cues.Onset(delay_steps=3)
    assert [onset.step(7) for _ in range(5)] == [False, False, False, True, True]
    assert onset.step(8) is False  # another car: the delay starts over
    assert onset.step(None) is False and onset.step(8) is False


def test_episode_flags_cover_the_reaction_delay_and_end_with_the_cue():
    raw = np.array([0, 1, 1, 1, 1, 0, 1, 1, 0], bool)
    act = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0], bool)
    # First run: raw from 1, acted on from 3: flagged from 1 (about to react) to 4. Second
    # run: never acted on (e.g. it drove through a yellow): not flagged.
    assert cues.episode_flags(raw, act).astype(int).tolist() == [0, 1, 1, 1, 1, 0, 0, 0, 0]
    # Acting with the cue gone is not a cue frame.
    assert not cues.episode_flags(np.zeros(3, bool), np.ones(3, bool)).any()


def test_indicators_blink_at_1_to_2_hz_and_are_lit_at_once():
    t = np.arange(0.0, 3.0, FRAME_DT_S)
    lit = cues.blink_lit(t, 0.0)
    assert lit[0]
    ons = np.flatnonzero(lit[1:] & ~lit[:-1]) + 1
    period = np.diff(t[ons]).mean()
    assert 0.5 <= period <= 1.0
    assert 0.4 < lit.mean() < 0.7


def test_far_vehicle_is_a_cue_only_beyond_label_range_within_sight_and_slow():
    def cue(gap, v_far, v_ego=15.0):
        return cues.far_vehicle_is_cue(gap, gap + 5.0, v_far, v_ego, 140.0, LABEL_RANGE_M)

    assert cue(120.0, 0.0) and cue(90.0, 4.0)
    assert not cue(150.0, 0.0)  # beyond sight
    assert not cue(60.0, 0.0)  # labelled: the numbers show it
    assert not cue(120.0, 13.0)  # moving with the traffic


def test_policy_eases_off_for_a_far_queue_and_opens_the_gap_for_an_indicating_car():
    free = policy.ego_command(PARAMS, 15.0, 99.0, policy.Seen(), 0.0)
    far = policy.ego_command(
        PARAMS, 15.0, 99.0, policy.Seen(far_gap_m=120.0, far_speed_mps=0.0), 0.0
    )
    assert far < min(free, 0.0) - 0.5  # not just no throttle: it slows
    merge = policy.ego_decision(
        PARAMS, 15.0, 99.0, policy.Seen(merger_gap_m=18.0, merger_speed_mps=13.0), 0.0
    )
    assert merge.command_mps2 < free - 1.0 and merge.governing == policy.CUE_INDICATOR
    plain = policy.ego_decision(
        PARAMS, 15.0, 99.0, policy.Seen(lead_gap_m=18.0, lead_speed_mps=13.0), 0.0
    )
    assert plain.governing == "" and plain.used == frozenset()  # a plain lead is no cue


def test_the_policy_opens_the_gap_at_its_courtesy_rate_while_the_indicating_car_is_close():
    v = 12.0
    desired = PARAMS.min_gap_m + PARAMS.time_headway_s * v
    close = policy.Seen(merger_gap_m=0.9 * policy.YIELD_GAP_FACTOR * desired, merger_speed_mps=v)
    assert policy.yield_gap(PARAMS, v, close) == -PARAMS.yield_decel_mps2
    far = policy.Seen(merger_gap_m=1.1 * policy.YIELD_GAP_FACTOR * desired, merger_speed_mps=v)
    assert policy.yield_gap(PARAMS, v, far) == 0.0
    away = policy.Seen(merger_gap_m=10.0, merger_speed_mps=v + 2.0)  # it pulls away: no need
    assert policy.yield_gap(PARAMS, v, away) == 0.0
    assert policy.yield_gap(PARAMS, v, policy.Seen()) == 0.0
    # At cruise (free term ~0) the command is the courtesy rate, whatever the gap within it.
    cruise = PARAMS.desired_speed_mps
    for gap in (12.0, 20.0):
        seen = policy.Seen(merger_gap_m=gap, merger_speed_mps=cruise - 0.5)
        d = policy.ego_decision(PARAMS, cruise, 99.0, seen, 0.0)
        assert d.governing == policy.CUE_INDICATOR
        assert d.command_mps2 <= -PARAMS.yield_decel_mps2 + 1e-9
    assert 1.2 <= PARAMS.yield_decel_mps2 <= 2.0


def test_a_car_standing_with_desired_speed_zero_holds_still():
    # It used to command +a_max at v == v0 == 0 and creep off with its brake lights out.
    cmd = policy.idm_free(np.zeros(1), np.zeros(1), np.array([1.5]), np.array([2.0]))
    assert cmd[0] == 0.0
    assert policy.brake_light_step(np.zeros(1, bool), cmd, np.zeros(1))[0]


def test_an_actuated_light_turns_when_a_stop_would_take_its_deceleration_never_too_late():
    g = Signal(300.0, math.inf, 3.5, 6.0, 0.0, stop_decel_mps2=2.0)
    assert g.state(0.0) == "green" and g.actuated
    # At 12 m/s with 0.7 s to react, a 2 m/s^2 stop takes 8.4 + 36 = 44.4 m.
    assert stopping_distance_m(12.0, 0.7, 2.0) == pytest.approx(44.4)
    assert not should_turn(g, 46.0, 12.0, 0.7, 3.0, lead_between=False)  # not yet
    assert should_turn(g, 44.0, 12.0, 0.7, 3.0, lead_between=False)
    assert not should_turn(g, 44.0, 12.0, 0.7, 3.0, lead_between=True)
    # Too close to stop within what the driver accepts at yellow (3 m/s^2: 32.4 m): no
    # change, so a light never turns for a car that would drive through it.
    assert should_turn(g, 33.0, 12.0, 0.7, 3.0, lead_between=False)
    assert not should_turn(g, 32.0, 12.0, 0.7, 3.0, lead_between=False)
    # Fast: the turn comes at the far end of the range, if a stop is still possible there.
    assert should_turn(g, TRIGGER_RANGE_M[1], 18.0, 0.7, 3.5, False)
    assert not should_turn(g, TRIGGER_RANGE_M[1] + 1.0, 18.0, 0.7, 3.5, False)
    assert not should_turn(g, TRIGGER_RANGE_M[1], 21.0, 0.7, 2.5, False)
    turned = Signal(300.0, math.inf, 3.5, 6.0, 0.0, stop_decel_mps2=2.0, t_change_s=10.0)
    assert [turned.state(t) for t in (9.9, 10.0, 13.6, 19.6)] == [
        "green", "yellow", "red", "green",
    ]  # fmt: skip
    assert not should_turn(turned, 44.0, 12.0, 0.7, 3.0, False)  # once only
    fixed = Signal(300.0, 10.0, 3.5, 6.0, 0.0)
    assert not fixed.actuated and not should_turn(fixed, 44.0, 12.0, 0.7, 3.0, False)


def _reaction_frames(truth, flag: np.ndarray, name: str) -> list[tuple[int, int]]:
    """(first flagged frame, first frame the policy reacts to the cue) of each flag run."""
    out = []
    react = np.array([r == name for r in truth.policy_reacting_to])
    f = 0
    while f < len(flag):
        if flag[f] and (f == 0 or not flag[f - 1]):
            after = np.flatnonzero(react[f:])
            if len(after):
                out.append((f, f + int(after[0])))
        f += 1
    return out


# The light_change street needs its whole 20 s (199 frames) to show two stops; the other cue
# scenarios show their events within 16 s. Simulating the 12 segments costs 4-7 s of CPU, so
# the tests that read them are slow (make test runs them, make test-fast does not).
CUE_FRAMES = {"light_change": 199, "far_queue": 160, "cut_in": 160}


@pytest.fixture(scope="module")
def cue_segments():
    return {
        scen: [simulate_segment(seed, n, scenario=scen) for seed in range(4)]
        for scen, n in CUE_FRAMES.items()
    }


@pytest.mark.slow
def test_a_turning_light_is_seen_20_to_80_m_away_and_braked_for_after_the_reaction_time(
    cue_segments,
):
    events = 0
    for seg in cue_segments["light_change"]:
        t = seg.truth
        for first, react in _reaction_frames(t, t.cue_light, policy.CUE_LIGHT):
            if first == 0 or react + 5 >= len(t.lead_id):
                continue  # it turned before the recorded frames, or too late to see the braking
            events += 1
            assert t.light_state_ahead[first] == "yellow"
            assert TRIGGER_RANGE_M[0] <= t.light_distance_m[first] <= TRIGGER_RANGE_M[1]
            assert t.lead_id[first] == ""  # nobody between
            assert 0.3 <= (react - first) * FRAME_DT_S <= 1.1
            # The deceleration follows (pedal lag), it does not come first.
            assert t.accel_long_mps2[react + 5] < t.accel_long_mps2[first] - 0.5
    assert events >= 3


@pytest.mark.slow
def test_a_far_queue_is_flagged_beyond_label_range_and_eased_off_for(cue_segments):
    events = 0
    for seg in cue_segments["far_queue"]:
        t = seg.truth
        assert not (t.cue_far_queue & (t.lead_id != np.array(""))).any()  # no label lead
        for first, react in _reaction_frames(t, t.cue_far_queue, policy.CUE_FAR_QUEUE):
            if first == 0 or react + 10 >= len(t.lead_id):
                continue
            events += 1
            assert 0.3 <= (react - first) * FRAME_DT_S <= 1.1
            assert t.accel_long_mps2[react + 10] < -0.3
            # Nothing in the numbers: no lead within the labels' range when it is noticed.
            assert t.lead_id[first] == ""
    assert events >= 2


@pytest.mark.slow
def test_a_cutting_in_car_indicates_first_and_the_car_opens_the_gap(cue_segments):
    events = 0
    for seg in cue_segments["cut_in"]:
        t = seg.truth
        on = np.flatnonzero(t.cue_indicator)
        if not len(on):
            continue
        events += 1
        first = int(on[0])
        # Blinking: lit and dark frames alternate while it indicates.
        assert not t.cue_indicator[first : on[-1] + 1].all()
        react = np.flatnonzero(np.array(t.policy_reacting_to[first:]) == policy.CUE_INDICATOR)
        assert len(react) and 0.3 <= react[0] * FRAME_DT_S <= 1.1
        # It becomes the lead only afterwards (1-2 s of indicating, then the move).
        lead_changes = [f for f in range(first, len(t.lead_id)) if t.lead_id[f] != t.lead_id[first]]
        assert not lead_changes or lead_changes[0] - first >= 10
    assert events >= 2


@pytest.mark.slow
def test_a_street_of_lights_turns_for_the_car_again_and_stops_stay_human(cue_segments):
    # The light_change street: after its first stop the car meets the next junctions, which
    # turn again; every stop stays within human braking (hard at worst, never an emergency
    # stop), also when the car is speeding up again.
    brakes = 0
    assert [len(seg.frames) for seg in cue_segments["light_change"]] == [199] * 4
    for seg in cue_segments["light_change"]:
        t = seg.truth
        react = np.array(t.policy_reacting_to) == policy.CUE_LIGHT
        brakes += int(react[0]) + int((react[1:] & ~react[:-1]).sum())
        assert min(t.accel_long_mps2[react], default=0.0) > -6.0
    assert brakes >= 7  # 4 segments of 20 s: about two stops each (one street light: <= 4)


def _runs(mask: np.ndarray, join: int = 0) -> list[tuple[int, int]]:
    """(start, end) of the runs of ``mask``, runs closer than ``join`` frames joined."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return []
    cuts = np.flatnonzero(np.diff(idx) > join + 1)
    starts = np.concatenate([[idx[0]], idx[cuts + 1]])
    ends = np.concatenate([idx[cuts], [idx[-1]]])
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


@pytest.mark.slow
def test_truth_flags_match_what_the_policy_does(cue_segments):
    # Every reaction to a delayed cue starts at least a reaction time (0.4 s at the least)
    # after that cue's flag came on, the flag still on within 1.0 s (two steps of margin)
    # before it; every flag that comes on in the recorded frames is reacted to while it is on
    # or within that time. The brake lights are reacted to at once.
    rt_frames = (3, 12)  # 0.4-1.0 s, plus a frame of sampling and the times' jitter
    checked = 0
    for segs in cue_segments.values():
        for seg in segs:
            t = seg.truth
            n = len(t.lead_id)
            reacting = np.array(t.policy_reacting_to)
            for name in policy.CUES:
                flag = np.asarray(getattr(t, f"cue_{name}"))
                act = reacting == name
                # Indicators blink: a run of lit frames and the dark ones between is one cue.
                flag_runs = _runs(flag, join=4 if name == policy.CUE_INDICATOR else 0)
                for start, _ in _runs(act):
                    if name == policy.CUE_BRAKE_LIGHT:
                        assert flag[start], (name, start)
                        continue
                    if start < rt_frames[1]:
                        continue  # seen before the recorded frames
                    # Never before the camera showed it for a reaction time; still shown
                    # within one reaction time of it (a plain lead may govern meanwhile).
                    assert any(f0 <= start - rt_frames[0] and f1 >= start - rt_frames[1]
                               for f0, f1 in flag_runs), (name, start, flag_runs)  # fmt: skip
                    checked += 1
                for f0, f1 in flag_runs:
                    if f0 == 0 or f0 + rt_frames[1] >= n:
                        continue
                    assert act[f0 : max(f1, f0 + rt_frames[1]) + 1].any(), (name, f0, f1)
    assert checked >= 10


@pytest.mark.slow
def test_flags_and_reactions_are_consistent(cue_segments):
    for segs in cue_segments.values():
        for seg in segs:
            t = seg.truth
            assert set(t.policy_reacting_to) <= {"", *policy.CUES}
            for name in policy.CUES:
                flag = getattr(t, f"cue_{name}")
                assert flag.dtype == bool and flag.shape == (len(seg.frames),)
            # The brake-light cue is the lead's lit brake lights.
            assert not (t.cue_brake_light & ~t.lead_brake_light).any()
