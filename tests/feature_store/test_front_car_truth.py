"""Front-car detection against the synthetic world's truth: the issue's precision and recall.

21 segments (seeds 100..120, three of each scenario) of 150 frames go through the real path
(Frame messages, records, features) and are scored by benchmarks/detection.py, the benchmark
run on more segments. Per frame, a reported car is a true positive when it is the truth's lead
(the car the hidden policy follows), else a false positive; a truth lead not correctly reported
is a false negative.

Range: the truth's lead exists only within the policy's hidden perception range (55-65 m of
gap, per segment), while the detectors see as far as the labels (75 m). Scores are therefore
range-matched: truth leads and detections with a gap beyond 50 m, below every segment's range,
count as none, and frames with either gap within 1 m of 50 m are not scored (see the
benchmark's docstring). Without that, a car 60-75 m ahead that the policy ignores would count
against the detector.
"""

import importlib.util
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "detection.py"
SEEDS = range(100, 121)
N_FRAMES = 150
TOLERANCE_M = 1.0  # the corrected detector's default (front_car.DEFAULT_TOLERANCE_M)


def load_benchmark():
    spec = importlib.util.spec_from_file_location("drivecast_benchmark_detection", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being defined
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def report():
    bench = load_benchmark()
    from feature_store import front_car as fc

    assert fc.DEFAULT_TOLERANCE_M == TOLERANCE_M
    return bench.evaluate(bench.samples(SEEDS, N_FRAMES), (TOLERANCE_M,))


def cell(report, detector, stretch):
    return report.cell("matched", detector, TOLERANCE_M, stretch)


def test_sample_has_many_curved_frames_with_a_lead(report):
    curve = cell(report, "corrected", "curve")
    assert report.curved_frames >= 1500
    assert curve.tp + curve.fn >= 1000  # curved frames where the truth has a lead


@pytest.mark.parametrize("stretch", ["straight", "curve"])
def test_corrected_detector_precision_and_recall(report, stretch):
    c = cell(report, "corrected", stretch)
    assert c.precision >= 0.95, (c.tp, c.fp, c.fn)
    assert c.recall >= 0.95, (c.tp, c.fp, c.fn)


def test_paper_ray_is_clearly_worse_on_curves(report):
    # The straight ray leaves the lane on a curve: it misses the lead and hits the next lane's
    # cars. "Clearly": lower precision and recall, and more than three times the errors.
    paper, corrected = cell(report, "paper", "curve"), cell(report, "corrected", "curve")
    assert paper.precision < corrected.precision
    assert paper.recall < corrected.recall
    assert paper.fp + paper.fn > 3 * (corrected.fp + corrected.fn)
