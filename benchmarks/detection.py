"""Front-car detection and the car's own acceleration, scored against the synthetic world's truth.

Segments of the synthetic world (pipelines/synthetic) go through the real path, Waymo ``Frame``
messages → ``records.frames_to_records`` → ``features.segment_features``, and are compared with
the truth the simulator kept aside (``segment.truth``):

- Detection: precision and recall of the paper's straight ray (``paper_front_id``) and of the
  corrected corridor along the path (``front_id``), per tolerance, on straight and on curved
  stretches (truth ``on_curve``). Per frame: a reported car is a true positive when its id is
  the truth's ``lead_id``, else a false positive (a wrong car, or a car where the truth has
  none); a truth lead without a correct report is a false negative, so a wrong car counts both.
- Acceleration: MAE of ``accel_long_mps2`` / ``accel_lat_mps2`` (velocity difference of the
  labelled velocity, vehicle frame) and of the paper's global ``ax ay`` against the truth's
  accelerations, frame 0 of each segment left out (a_0 = 0 by convention).

Range. The truth's lead is the car the hidden policy follows: the nearest same-direction agent
ahead that overlaps the Waymo car laterally (simulation.leaders), and only while its
bumper-to-bumper gap is within the segment's perception range, drawn in 55-65 m and hidden
(policy.sample_ego_params, frames.scene_frames). The detectors answer a different question,
"which vehicle is ahead on my path", as far as the labels reach (75 m; the corridor's own limit
is 100 m). Counting a detected car 60-75 m ahead as a false positive would score the hidden
range, not the detector. So the scores that matter are *range-matched*: one horizon for both,
``HORIZON_M`` = 50 m of gap, below the least perception range, so that within it "the truth has
a lead" means "there is a car on the path", whatever the segment's range. A truth lead or a
detection beyond the horizon counts as none; giving the detectors a max range does the same,
since the nearest hit wins. A frame whose truth lead or detected car lies within ``BAND_M`` of
the horizon is left out: there the two gap measurements (the truth's along the lane, the
detector's along its ray or arc, minus the car's front overhang) may fall on opposite sides of
it. The unmatched scores (truth as is, detectors at their defaults) are printed too.

    .venv/bin/python benchmarks/detection.py --segments 40 --frames 199
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from feature_store import front_car as fc
from feature_store.features import FeatureParams, SegmentInputs, segment_features
from feature_store.geometry import global_to_vehicle_direction
from pipelines.synthetic.cameras import camera_rig
from pipelines.synthetic.ego import EGO_CENTER_AHEAD_M, EGO_LENGTH_M
from pipelines.synthetic.labels import segment_frames
from pipelines.synthetic.scene import GroundTruth
from pipelines.synthetic.world import SCENARIOS, simulate_segment
from pipelines.waymo.records import frames_to_records

TOLERANCES_M = (0.0, 1.0, 2.0)
DETECTORS = ("paper", "corrected")
STRETCHES = ("straight", "curve")
HORIZON_M = 50.0  # common range of truth and detectors, gap in metres (perception range >= 55)
BAND_M = 1.0  # frames this close to the horizon (either gap) are not scored
# The Waymo car's front bumper ahead of its vehicle-frame origin (rear axle), metres: the
# detectors' distances run from the origin, the truth's gap from the bumper.
EGO_FRONT_M = EGO_CENTER_AHEAD_M + EGO_LENGTH_M / 2
_JPEG = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()


def tiny_render(frame, road, rig, time_of_day, weather) -> dict[str, bytes]:
    """One valid 8x8 JPEG for every camera: the scores need labels and poses, not pixels."""
    return {c.name: _JPEG for c in rig}


@dataclass(frozen=True)
class Sample:
    """One simulated segment: its truth, the feature store's inputs, and the exact velocity.

    ``velocity_exact`` ``(T, 3)`` m/s, global frame: the simulator's float64 ego velocity, what
    the labelled (float32) FRONT camera velocity rounds.
    """

    seed: int
    scenario: str
    truth: GroundTruth
    inputs: SegmentInputs
    velocity_exact: np.ndarray


def simulate(seed: int, n_frames: int, scenario: str) -> Sample:
    """Simulate segment ``seed`` and read it back as the feature store does."""
    sim_seed, label_seed = np.random.SeedSequence([seed]).spawn(2)
    segment = simulate_segment(sim_seed, n_frames, scenario=scenario)
    rig = camera_rig(64)
    frames = segment_frames(segment, rig, tiny_render, np.random.default_rng(label_seed))
    records = frames_to_records(segment.context_name, list(enumerate(frames)))
    exact = np.array([f.ego_velocity for f in segment.frames], dtype=float)
    return Sample(seed, scenario, segment.truth, records.inputs, exact)


def samples(seeds: Iterable[int], n_frames: int) -> list[Sample]:
    """One segment per seed; scenarios cycle through all of ``SCENARIOS`` in seed order."""
    return [simulate(s, n_frames, SCENARIOS[s % len(SCENARIOS)]) for s in seeds]


def detections(
    inputs: SegmentInputs, tolerance_m: float
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per detector, ``(ids (T,) object, "" where none; gap_m (T,))`` at ``tolerance_m``.

    Ids come from ``segment_features``; the gap is the detector's distance to where it enters
    the footprint minus ``EGO_FRONT_M`` (bumper to bumper, as the truth's ``lead_gap_m``). The
    features carry no distance for the paper's ray, so its detector is called again for it.
    """
    params = FeatureParams(tolerance_m=tolerance_m, ego_front_offset_m=EGO_FRONT_M)
    f = segment_features(inputs, params)
    ray = fc.detect_front_paper(
        inputs.n_frames,
        inputs.label_frame,
        inputs.label_type,
        inputs.box_center,
        inputs.box_size,
        inputs.box_heading,
        tolerance_m,
    )
    if not np.array_equal(ray.found, f["paper_front_found"]):
        raise AssertionError("the paper detector disagrees with paper_front_found")
    return {
        "paper": (f["paper_front_id"], ray.distance_m - EGO_FRONT_M),
        "corrected": (f["front_id"], f["front_gap_m"]),
    }


def frame_outcomes(
    lead_id: np.ndarray,
    lead_gap_m: np.ndarray,
    det_id: np.ndarray,
    det_gap_m: np.ndarray,
    horizon_m: float | None = HORIZON_M,
    band_m: float = BAND_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame ``(scored, tp, fp, fn)``, ``(T,)`` bool each.

    ``lead_id`` / ``det_id`` ``(T,)`` object, "" where none; gaps ``(T,)`` m (NaN where none).
    ``horizon_m`` None: everything as is. Else truth leads and detections with gap beyond it
    count as none, and frames with either gap within ``band_m`` of it are not scored.
    """
    lead = np.asarray(lead_id, dtype=object)
    det = np.asarray(det_id, dtype=object)
    has_lead, has_det = lead != "", det != ""
    scored = np.ones(lead.shape, dtype=bool)
    if horizon_m is not None:
        gap_t = np.where(has_lead, lead_gap_m, np.nan)
        gap_d = np.where(has_det, det_gap_m, np.nan)
        near = (np.abs(gap_t - horizon_m) <= band_m) | (np.abs(gap_d - horizon_m) <= band_m)
        scored = ~near
        has_lead &= ~(gap_t > horizon_m)
        has_det &= ~(gap_d > horizon_m)
    correct = has_det & has_lead & (det == lead)
    return scored, scored & correct, scored & has_det & ~correct, scored & has_lead & ~correct


@dataclass
class Counts:
    """Frames, true positives, false positives and false negatives of one table cell."""

    frames: int = 0
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, mask: np.ndarray, scored, tp, fp, fn) -> None:
        self.frames += int(np.sum(scored & mask))
        self.tp += int(np.sum(tp & mask))
        self.fp += int(np.sum(fp & mask))
        self.fn += int(np.sum(fn & mask))

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")


@dataclass
class Report:
    """Detection counts keyed ``(mode, detector, tolerance_m, stretch)``, mode "matched" |
    "raw", and the acceleration absolute errors keyed by estimate, ``(n, 2)`` (long, lat)."""

    segments: int = 0
    frames: int = 0
    curved_frames: int = 0
    counts: dict[tuple[str, str, float, str], Counts] = field(default_factory=dict)
    accel_errors: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def cell(self, mode: str, detector: str, tolerance_m: float, stretch: str) -> Counts:
        return self.counts.setdefault((mode, detector, tolerance_m, stretch), Counts())

    def accel_mae(self, name: str) -> np.ndarray:
        """``(2,)`` MAE (long, lat) m/s^2 of the estimate ``name``."""
        return np.concatenate(self.accel_errors[name]).mean(axis=0)


def _difference(t_micros: np.ndarray, v: np.ndarray, centred: bool) -> np.ndarray:
    """``(T, 3)`` velocity difference in v's frame; backward (frame 0: NaN) or centred
    (first and last frame: NaN). Frame spacing is the real dt (timestamps jitter)."""
    t = np.asarray(t_micros, dtype=float) * 1e-6
    out = np.full(v.shape, np.nan)
    if centred:
        out[1:-1] = (v[2:] - v[:-2]) / (t[2:] - t[:-2])[:, None]
    else:
        out[1:] = np.diff(v, axis=0) / np.diff(t)[:, None]
    return out


def accel_errors(sample: Sample) -> dict[str, np.ndarray]:
    """Absolute errors ``(n, 2)`` (long, lat; m/s^2) against the truth's vehicle-frame
    acceleration, over frames 1 .. T-2 (frame 0 has a_0 = 0; the last has no centred value).

    - ``feature``: the feature store's ``accel_long_mps2`` / ``accel_lat_mps2``.
    - ``paper_rotated``: the paper's global ``ax ay`` rotated into the vehicle frame at t.
    - ``paper_global``: the paper's ``ax ay`` as is (global frame), read as long / lat.
    - ``exact_backward``: backward difference of the simulator's float64 velocity: the method's
      own error, without the label's float32 rounding.
    - ``centred``: centred difference of the labelled velocity, rotated.
    """
    inp, tr = sample.inputs, sample.truth
    f = segment_features(inp)
    truth = np.column_stack([tr.accel_long_mps2, tr.accel_lat_mps2])
    a_glob = np.column_stack([f["ax"], f["ay"], f["az"]])
    est = {
        "feature": np.column_stack([f["accel_long_mps2"], f["accel_lat_mps2"]]),
        "paper_rotated": global_to_vehicle_direction(inp.pose, a_glob)[:, :2],
        "paper_global": a_glob[:, :2],
        "exact_backward": global_to_vehicle_direction(
            inp.pose, _difference(inp.timestamp_micros, sample.velocity_exact, False)
        )[:, :2],
        "centred": global_to_vehicle_direction(
            inp.pose, _difference(inp.timestamp_micros, inp.velocity_global, True)
        )[:, :2],
    }
    rows = slice(1, inp.n_frames - 1)
    return {k: np.abs(v - truth)[rows] for k, v in est.items()}


def evaluate(sample_list: Sequence[Sample], tolerances_m: Sequence[float] = TOLERANCES_M) -> Report:
    """Score every detector at every tolerance, both modes, and the accelerations."""
    rep = Report()
    for s in sample_list:
        tr = s.truth
        lead = np.asarray(tr.lead_id, dtype=object)
        curve = np.asarray(tr.on_curve, dtype=bool)
        rep.segments += 1
        rep.frames += curve.size
        rep.curved_frames += int(curve.sum())
        for tol in tolerances_m:
            for det, (ids, gap) in detections(s.inputs, tol).items():
                for mode, horizon in (("matched", HORIZON_M), ("raw", None)):
                    out = frame_outcomes(lead, tr.lead_gap_m, ids, gap, horizon)
                    rep.cell(mode, det, tol, "straight").add(~curve, *out)
                    rep.cell(mode, det, tol, "curve").add(curve, *out)
        for name, err in accel_errors(s).items():
            rep.accel_errors.setdefault(name, []).append(err)
    return rep


def detection_table(rep: Report, mode: str) -> str:
    lines = [
        f"{'detector':<10} {'tol_m':>5} {'stretch':<8} {'frames':>6} {'TP':>5} {'FP':>5} "
        f"{'FN':>5} {'precision':>9} {'recall':>7}"
    ]
    for (m, det, tol, stretch), c in rep.counts.items():
        if m == mode:
            lines.append(
                f"{det:<10} {tol:>5.1f} {stretch:<8} {c.frames:>6} {c.tp:>5} {c.fp:>5} "
                f"{c.fn:>5} {c.precision:>9.3f} {c.recall:>7.3f}"
            )
    return "\n".join(lines)


def accel_table(rep: Report) -> str:
    rows = (
        ("feature", "accel_long/lat_mps2 (backward difference, labelled velocity)"),
        ("paper_rotated", "paper ax ay rotated into the vehicle frame"),
        ("paper_global", "paper ax ay as is (global frame read as long / lat)"),
        ("exact_backward", "backward difference of the exact float64 velocity"),
        ("centred", "centred difference of the labelled velocity"),
    )
    n = sum(len(e) for e in rep.accel_errors["feature"])
    lines = [f"{'estimate':<62} {'MAE long':>9} {'MAE lat':>8}  (m/s^2, {n} frames)"]
    for key, label in rows:
        long, lat = rep.accel_mae(key)
        lines.append(f"{label:<62} {long:>9.5f} {lat:>8.5f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=40, help="segments (seeds 0..N-1)")
    parser.add_argument("--frames", type=int, default=199, help="frames per segment")
    parser.add_argument("--first-seed", type=int, default=0)
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    seeds = range(args.first_seed, args.first_seed + args.segments)
    rep = evaluate(samples(seeds, args.frames))
    took = time.perf_counter() - t0
    print(
        f"{rep.segments} segments x {args.frames} frames (seeds {seeds.start}..{seeds.stop - 1}, "
        f"scenarios cycling through all {len(SCENARIOS)}), {rep.frames} frames, "
        f"{rep.curved_frames} on curves; {took:.1f} s\n"
    )
    print(
        f"Front-car detection, range-matched: truth leads and detections with a gap beyond "
        f"{HORIZON_M:.0f} m count as none (the policy's hidden perception range is 55-65 m, the "
        f"detectors see to 75-100 m); frames with either gap within {BAND_M:.0f} m of "
        f"{HORIZON_M:.0f} m are not scored."
    )
    print(detection_table(rep, "matched"))
    print(
        "\nUnmatched (truth as is, detectors at their default range): cars the detectors see "
        "beyond the policy's range count as false positives."
    )
    print(detection_table(rep, "raw"))
    print("\nOwn acceleration vs truth (vehicle frame), frames 1..T-2 of each segment")
    print(accel_table(rep))
    print(
        "\nThe truth's acceleration is the one applied over the step that ends at the frame "
        "(simulation.run: (v_new - v) / dt), exactly what a backward difference measures: no "
        "lag. Its remaining error is the heading change within the step (exact_backward) plus "
        "the label's float32 rounding (feature - exact_backward); the synthetic labels carry "
        "no other noise on the car's own velocity. A centred difference is half a step ahead "
        "of that truth ((a_t + a_t+1) / 2): its larger error is that lag, not noise."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
