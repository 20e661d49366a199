"""The video's frame rate and the camera boxes' projection rate, each beside its naive version.

- Video: ``serving.visualize.render_frame`` (the plots drawn once by matplotlib, each frame
  only the image, boxes and cursor by OpenCV) against redrawing the matplotlib figure with the
  cursor moved every frame, on the same 1280x720 layout; and the whole frame plus H.264
  encoding. Target: >= 20x the per-frame matplotlib rate.
- Camera boxes: ``feature_store.camera.project_boxes`` over a real-size segment at once (199
  frames x 50 labels x 5 cameras) against one call per label and camera. Target: >= 20x.

Inputs are made in memory (a 224x149 preview JPEG, random series and boxes, a Waymo-like rig),
so no store is needed. Legs alternate; medians of ``--repeats``.

    .venv/bin/python benchmarks/visualize.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import cv2
import numpy as np

from feature_store import camera
from feature_store.schema import CAMERAS
from serving import visualize as vz
from serving.video import VideoWriter


def series(n: int) -> vz.SegmentSeries:
    rng = np.random.default_rng(0)
    jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (149, 224, 3), np.uint8))[1].tobytes()
    boxes = {(i, "a"): (90.0, 60.0, 130.0, 90.0) for i in range(n)}
    return vz.SegmentSeries(
        segment="bench", camera="FRONT", frame_index=np.arange(n),
        timestamp_micros=np.arange(n) * 100_000,
        true={"x": rng.normal(0, 0.5, n), "y": rng.normal(0, 0.2, n)},
        target={"x": "accel_long_mps2", "y": "accel_lat_mps2"},
        speed_mps=10 + rng.normal(0, 1, n), gap_m=20 + rng.normal(0, 2, n),
        front_id=["a"] * n, paper_front_id=["a"] * n, previews=[jpeg] * n,
        preview_size=(224, 149), boxes=boxes, has_boxes=True,
        predicted={"x": rng.normal(0, 0.5, n), "y": rng.normal(0, 0.2, n)}, model="m:1",
    )  # fmt: skip


def ours(s: vz.SegmentSeries, frames: int) -> float:
    """Seconds per frame, the one-off background included."""
    t = time.perf_counter()
    static, axes = vz.background(s)
    for i in range(frames):
        vz.render_frame(s, static, axes, i)
    return (time.perf_counter() - t) / frames


def matplotlib_per_frame(s: vz.SegmentSeries, frames: int) -> float:
    """Seconds per frame when the figure is drawn again for each frame (a moved cursor)."""
    t = time.perf_counter()
    # vz.background builds the figure; here it is rebuilt and drawn per frame, as a plain
    # matplotlib animation would, plus the same camera paste.
    for i in range(frames):
        static, axes = vz.background(s)
        img = static.copy()
        img[: vz.CAMERA_RECT[3], : vz.CAMERA_RECT[2]] = vz._camera(s, i)
    return (time.perf_counter() - t) / frames


def with_encoding(s: vz.SegmentSeries, frames: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        static, axes = vz.background(s)
        with VideoWriter(os.path.join(tmp, "b.mp4"), vz.SIZE) as video:
            for i in range(frames):
                video.write(vz.render_frame(s, static, axes, i))
        return (time.perf_counter() - t) / frames


def rig() -> camera.Calibrations:
    yaws = np.radians([0.0, 45.0, -45.0, 90.0, -90.0])
    ext = np.tile(np.eye(4), (5, 1, 1))
    ext[:, 0, 0], ext[:, 0, 1], ext[:, 1, 0], ext[:, 1, 1] = (
        np.cos(yaws), -np.sin(yaws), np.sin(yaws), np.cos(yaws))  # fmt: skip
    ext[:, :3, 3] = [1.5, 0.0, 2.1]
    intr = np.tile([2083.0, 2083.0, 957.0, 650.0, 0.045, -0.34, 0.0007, -0.0002, 0.0], (5, 1))
    names = np.array(CAMERAS, object)
    heights = np.array([1280, 1280, 1280, 886, 886])
    return camera.Calibrations(names, intr, ext, np.full(5, 1920), heights)


def labels(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    bearing, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(4, 70, n)
    center = np.column_stack([r * np.cos(bearing), r * np.sin(bearing), np.full(n, 0.8)])
    size = np.column_stack([rng.uniform(4, 12, n), rng.uniform(1.7, 2.6, n), np.full(n, 1.6)])
    return center, size, rng.uniform(-np.pi, np.pi, n)


def boxes_at_once(cal, center, size, heading) -> float:
    t = time.perf_counter()
    camera.project_boxes(center, size, heading, cal)
    return time.perf_counter() - t


def boxes_one_by_one(cal, center, size, heading, n: int) -> float:
    """Seconds for ``n`` labels, one call per label and camera."""
    cams = [camera.Calibrations(cal.camera[c : c + 1], cal.intrinsic[c : c + 1],
                                cal.extrinsic[c : c + 1], cal.width[c : c + 1],
                                cal.height[c : c + 1]) for c in range(cal.n_cameras)]  # fmt: skip
    t = time.perf_counter()
    for i in range(n):
        for c in cams:
            camera.project_boxes(center[i : i + 1], size[i : i + 1], heading[i : i + 1], c)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=199, help="video frames (one segment)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="a smoke run: 20 frames, 1 repeat")
    args = parser.parse_args(argv)
    n, repeats = (20, 1) if args.quick else (args.frames, args.repeats)
    s = series(n)
    n_labels = n * 50
    center, size, heading = labels(n_labels)
    cal = rig()
    legs: dict[str, list[float]] = {k: [] for k in ("ours", "mpl", "enc", "vec", "loop")}
    for _ in range(repeats):
        legs["ours"].append(ours(s, n))
        legs["mpl"].append(matplotlib_per_frame(s, min(n, 5)))
        legs["enc"].append(with_encoding(s, n))
        legs["vec"].append(boxes_at_once(cal, center, size, heading))
        # The loop on a tenth of the labels, scaled up: it is linear in the label count.
        legs["loop"].append(boxes_one_by_one(cal, center, size, heading, n_labels // 10) * 10)
    med = {k: statistics.median(v) for k, v in legs.items()}
    print(f"load average {os.getloadavg()[0]:.1f}; {n} frames, median of {repeats}")
    print(f"video frame, plots drawn once:     {1e3 * med['ours']:8.1f} ms "
          f"({1 / med['ours']:.0f} frames/s)")  # fmt: skip
    print(f"video frame, matplotlib per frame: {1e3 * med['mpl']:8.1f} ms (baseline)")
    print(f"  ratio {med['mpl'] / med['ours']:.0f}x (target >= 20x)")
    print(f"video frame + H.264 encoding:      {1e3 * med['enc']:8.1f} ms "
          f"({n / 10 / (med['enc'] * n):.1f}x real time at 10 fps)")  # fmt: skip
    pairs = n_labels * cal.n_cameras
    print(f"camera boxes, segment at once: {med['vec']:.3f} s for {pairs} label-camera pairs")
    print(f"camera boxes, one call each:   {med['loop']:.3f} s (baseline)")
    print(f"  ratio {med['loop'] / med['vec']:.0f}x (target >= 20x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
