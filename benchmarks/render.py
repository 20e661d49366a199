"""Benchmark the synthetic renderer: frames/s for five cameras at 480 px on one core.

Run: ``.venv/bin/python benchmarks/render.py [--width 480] [--frames 200] [--dump DIR]``.
The scene is representative of the simulator's: a curved three-lane road with two oncoming
lanes, 24 actors (a braking lead car, traffic both ways, parked cars, pedestrians, a cyclist,
signs) and a traffic light ahead. The ego drives along the road, so the view changes each frame.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np

from pipelines.synthetic.cameras import camera_rig
from pipelines.synthetic.render import encode_jpeg, render_arrays, render_frame
from pipelines.synthetic.scene import (
    LIGHT_RED,
    TYPE_CYCLIST,
    TYPE_PEDESTRIAN,
    TYPE_SIGN,
    TYPE_VEHICLE,
    Actor,
    Road,
    SceneFrame,
    TrafficLight,
)


def curved_road(length_m: float = 800.0, radius_m: float = 250.0) -> Road:
    """A road that runs straight 100 m east, then curves left with ``radius_m``."""
    s = np.arange(0.0, length_m, 1.0)
    kappa = np.where(s < 100.0, 0.0, 1.0 / radius_m)
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1])])
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0) - [1.0, 0.0]
    return Road(xy, heading, s, kappa, 3.7, 3, 2)


def road_point(road: Road, s: float, lateral: float) -> tuple[np.ndarray, float]:
    """Global (x, y) at arc length ``s`` and lateral offset (left positive) and the heading."""
    i = int(np.clip(round(s), 0, len(road.s_m) - 1))
    h = float(road.heading_rad[i])
    return road.xy[i] + lateral * np.array([-math.sin(h), math.cos(h)]), h


def scene(road: Road, s_ego: float) -> SceneFrame:
    """The ego in lane 1 at ``s_ego`` with 24 actors around it and a red light ahead."""
    w = road.lane_width_m
    xy, h = road_point(road, s_ego, road.lateral_offset_m(1))
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]]
    pose[:2, 3] = xy
    rng = np.random.default_rng(0)
    actors = []

    def add(kind, ds, lateral, dims, flip=False, **kw):
        p, hh = road_point(road, s_ego + ds, lateral)
        hh = hh + math.pi if flip else hh
        color = tuple(int(c) for c in rng.integers(40, 230, 3))
        z = kw.pop("z", dims[2] / 2)
        actors.append(Actor(f"a{len(actors)}", kind, np.array([p[0], p[1], z]), *dims, hh,
                            np.zeros(3), np.zeros(3), color_bgr=color, **kw))  # fmt: skip

    car, truck = (4.6, 1.9, 1.5), (9.0, 2.5, 3.2)
    add(TYPE_VEHICLE, 22.0, road.lateral_offset_m(1), car, brake_light=True)  # the lead car
    for ds, lane in ((45, 1), (8, 0), (30, 0), (70, 0), (-15, 2), (12, 2), (55, 2), (-20, 1)):
        add(TYPE_VEHICLE, ds, road.lateral_offset_m(lane), truck if ds == 30 else car)
    for ds, lane in ((15, 0), (40, 1), (75, 0), (110, 1), (-10, 0)):
        add(TYPE_VEHICLE, ds, -road.lateral_offset_m(lane), car, flip=True)
    for ds in (5, 18, 60):
        add(TYPE_VEHICLE, ds, -road.n_lanes * w - 1.2, car, parked=True)
    for ds, side in ((10, -1), (25, 1), (35, -1), (-5, 1)):
        edge = road.n_lanes * w + 2.5 if side < 0 else road.n_oncoming_lanes * w + 2.5
        add(TYPE_PEDESTRIAN, ds, side * edge, (0.5, 0.6, 1.75))
    add(TYPE_CYCLIST, 28.0, -road.n_lanes * w + 0.6, (1.8, 0.6, 1.7))
    for ds in (20, 90):
        add(TYPE_SIGN, ds, -road.n_lanes * w - 2.0, (0.1, 0.8, 0.8), z=2.4, flip=True)
    p, hh = road_point(road, s_ego + 60.0, road.lateral_offset_m(1))
    light = TrafficLight(np.array([p[0], p[1], 5.5]), hh + math.pi, LIGHT_RED)
    return SceneFrame(0, pose, np.zeros(3), np.zeros(3), 0.0, actors, [light])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--time-of-day", default="Day")
    parser.add_argument("--weather", default="sunny")
    parser.add_argument("--dump", type=Path, help="write one frame's five PNGs here")
    args = parser.parse_args()
    # One core, as the budget says: OpenCV single-threaded and the process (BLAS threads too)
    # pinned to one CPU.
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    road, rig = curved_road(), camera_rig(args.width)
    frames = [scene(road, 60.0 + 0.5 * i) for i in range(args.frames)]
    tod, weather = args.time_of_day, args.weather
    if args.dump:
        args.dump.mkdir(parents=True, exist_ok=True)
        for name, img in render_arrays(frames[0], road, rig, tod, weather).items():
            cv2.imwrite(str(args.dump / f"{name}.png"), img)
    render_frame(frames[0], road, rig, tod, weather)  # warm the sky cache

    def best_of_3(fn) -> float:
        """Seconds per frame, best of three passes (the cores are shared)."""
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times) / len(frames)

    t_full = best_of_3(lambda: [render_frame(f, road, rig, tod, weather) for f in frames])
    t_draw = best_of_3(lambda: [render_arrays(f, road, rig, tod, weather) for f in frames])
    images = [render_arrays(f, road, rig, tod, weather) for f in frames]
    t_jpeg = best_of_3(lambda: [[encode_jpeg(i) for i in d.values()] for d in images])
    kb = np.mean([len(encode_jpeg(i)) for i in images[0].values()]) / 1e3
    n_cam = len(rig)
    print(f"{args.width} px, {n_cam} cameras, {tod}/{weather}, one core, {len(frames)} frames:")
    print(f"  {1 / t_full:.1f} frames/s ({1e3 * t_full:.2f} ms/frame, "
          f"{1e3 * t_full / n_cam:.2f} ms/image incl. JPEG, {kb:.1f} kB/image)")  # fmt: skip
    print(f"  drawing {1e3 * t_draw:.2f} ms/frame, JPEG encoding {1e3 * t_jpeg:.2f} ms/frame")


if __name__ == "__main__":
    main()
