"""The promotion gate (retraining/gate.py) on constructed evaluations: pure, no store."""

from __future__ import annotations

import numpy as np
import pytest

from retraining.config import CycleConfig, GateConfig
from retraining.cycle import challenger_names
from retraining.gate import judge
from training.evaluate import Evaluation

N_SEG, PER_SEG = 8, 30  # 8 benchmark segments of 30 windows
SEGMENTS = np.repeat([f"seg{i}" for i in range(N_SEG)], PER_SEG)
TS = np.tile(np.arange(PER_SEG, dtype=np.int64) * 100_000, N_SEG)
NIGHT_SEGMENTS = ["seg0", "seg1"]  # the slice the crafted regression hits
NIGHT = np.isin(SEGMENTS, NIGHT_SEGMENTS)
HALF = np.isin(SEGMENTS, [f"seg{i}" for i in range(N_SEG // 2)])


def evaluation(name: str, error: np.ndarray, seed: int = 0) -> Evaluation:
    """An evaluation whose absolute error per window is ``error`` (W,) m/s^2, both targets."""
    rng = np.random.default_rng(seed)
    true = rng.normal(size=(len(error), 5, 2)).astype(np.float32)
    sign = np.where(rng.random(true.shape) < 0.5, -1.0, 1.0)
    pred = (true + sign * error[:, None, None]).astype(np.float32)
    fi = np.zeros(len(error), np.int32)
    return Evaluation(name, "v0001", "d", ["x", "y"], pred, true, SEGMENTS, TS, fi)


def labels(ev: Evaluation) -> dict[str, np.ndarray]:
    night = np.isin(ev.segment, NIGHT_SEGMENTS)
    const = np.full(len(ev.segment), "x", dtype=object)
    return {"time_of_day": np.where(night, "Night", "Day").astype(object), "weather": const,
            "location": const, "front_car": const}  # fmt: skip


def noise(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 0.02, len(SEGMENTS))


def test_a_clearly_better_challenger_is_promoted_with_its_reasons():
    champ = evaluation("lstm_12", 0.5 + noise(1))
    better = evaluation("lightgbm", 0.3 + noise(2))
    d = judge([("lightgbm:v0001", better)], ("lstm_12:v0001", champ), labels, GateConfig())
    assert d.promote == "lightgbm:v0001"
    v = d.verdicts[0]
    assert v.passed and v.difference.high < 0
    assert "lower, its 95 % interval below zero" in d.reason
    assert "no judged slice worse" in d.reason


def test_a_worse_challenger_is_rejected_and_says_why():
    champ = evaluation("lstm_12", 0.3 + noise(1))
    worse = evaluation("zero", 0.5 + noise(2))
    d = judge([("zero:v0001", worse)], ("lstm_12:v0001", champ), labels, GateConfig())
    assert d.promote is None
    assert d.verdicts[0].difference.low > 0
    assert d.reason.startswith("rejected, champion lstm_12:v0001 stays")
    assert "higher (worse)" in d.reason


def test_a_difference_within_noise_is_not_enough():
    champ = evaluation("lstm_12", 0.4 + noise(1))
    # Better on half the segments, worse on the other half: the mean is lower, but the
    # segment bootstrap's interval spans zero.
    mixed = evaluation("lightgbm", np.where(HALF, 0.2, 0.58) + noise(2))
    d = judge([("lightgbm:v0001", mixed)], ("lstm_12:v0001", champ), labels,
              GateConfig(slice_bound_mps2=1.0))  # fmt: skip
    v = d.verdicts[0]
    assert v.difference.value < 0 < v.difference.high
    assert d.promote is None
    assert "not lower beyond noise" in d.reason


def test_a_slice_regression_blocks_a_challenger_better_overall():
    champ = evaluation("lstm_12", 0.5 + noise(1))
    # Much better by day, 0.1 m/s^2 worse at night: better overall beyond noise.
    crafted = evaluation("lightgbm", np.where(NIGHT, 0.6, 0.1) + noise(2))
    cfg = GateConfig(slice_bound_mps2=0.05)
    d = judge([("lightgbm:v0001", crafted)], ("lstm_12:v0001", champ), labels, cfg)
    v = d.verdicts[0]
    assert v.difference.high < 0, "the crafted challenger must be better overall"
    assert d.promote is None and not v.passed
    night = next(s for s in v.slices if s.value == "Night")
    assert night.judged and night.worse
    assert "slice time_of_day=Night" in d.reason and "worse than the champion" in d.reason
    # The same challenger passes when the bound allows that slice's 0.1 m/s^2.
    d = judge([("lightgbm:v0001", crafted)], ("lstm_12:v0001", champ), labels,
              GateConfig(slice_bound_mps2=0.2))  # fmt: skip
    assert d.promote == "lightgbm:v0001"


def test_small_slices_are_reported_not_judged():
    champ = evaluation("lstm_12", 0.5 + noise(1))
    crafted = evaluation("lightgbm", np.where(NIGHT, 0.6, 0.1) + noise(2))
    cfg = GateConfig(slice_bound_mps2=0.05, min_slice_windows=10 * len(SEGMENTS))
    d = judge([("lightgbm:v0001", crafted)], ("lstm_12:v0001", champ), labels, cfg)
    assert d.promote == "lightgbm:v0001"
    assert "not judged, under" in d.reason


def test_no_champion_promotes_the_lowest_mae():
    a = evaluation("lstm_12", 0.4 + noise(1))
    b = evaluation("lightgbm", 0.3 + noise(2))
    d = judge([("lstm_12:v0001", a), ("lightgbm:v0001", b)], None, labels, GateConfig())
    assert d.promote == "lightgbm:v0001"
    assert "no champion yet" in d.reason and "lowest benchmark MAE" in d.reason


@pytest.mark.parametrize(
    ("champion", "given", "expected"),
    [(None, None, ["lstm_12", "lightgbm"]), ("zero", None, ["zero", "lightgbm"]),
     ("lightgbm", None, ["lightgbm"]), ("zero", ["persist"], ["persist"])],
)  # fmt: skip
def test_default_challengers_are_the_champions_kind_and_lightgbm(champion, given, expected):
    from training.registry import Entry

    entry = None if champion is None else Entry(champion, "v0001", "/nowhere")
    assert challenger_names(CycleConfig(challengers=given), entry) == expected


def test_a_challenger_the_server_cannot_load_is_not_promoted():
    champ = evaluation("lstm_12", 0.5 + noise(1))
    better = evaluation("persist", 0.2 + noise(2))
    fine = evaluation("lightgbm", 0.3 + noise(3))
    refused = {"persist:v0001": "AttributeError: no inputs"}
    d = judge([("persist:v0001", better), ("lightgbm:v0001", fine)], ("lstm_12:v0001", champ),
              labels, GateConfig(), servable=refused.get)  # fmt: skip
    assert d.promote == "lightgbm:v0001"
    assert "persist:v0001: " in d.reason and "the server cannot serve it" in d.reason
