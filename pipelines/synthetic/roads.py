"""Roads of the synthetic world: a centreline of straight stretches and arcs, and the map
from road coordinates (``s`` along the centreline, ``d`` to its left, metres) to the global
frame (x, y in metres, headings in radians from +x, counter-clockwise)."""

from __future__ import annotations

import math

import numpy as np

from pipelines.synthetic.scene import Road

ROAD_SAMPLE_M = 1.0
CURVE_MIN_RADIUS_M, CURVE_MAX_RADIUS_M = 80.0, 400.0
CURVE_DESIGN_LAT_ACCEL_MPS2 = 2.0  # radius of a road's sharpest curve keeps this at its speed
CURVE_LOOKAHEAD_M = 60.0
SPEED_LIMITS_MPS = (11.2, 13.4, 15.6, 17.9, 20.1)  # 25, 30, 35, 40, 45 mph


def make_road(
    rng: np.random.Generator,
    length_m: float,
    speed_limit_mps: float,
    n_lanes: int,
    n_oncoming_lanes: int,
    lane_width_m: float,
) -> Road:
    """A road of alternating straight stretches and arcs, starting anywhere, heading anywhere.

    The sharpest radius is kept where a car at 1.15x the limit feels at most
    ``CURVE_DESIGN_LAT_ACCEL_MPS2``; curvature is smoothed over 30 m, which gives the arcs
    clothoid-like entries instead of a step in lateral acceleration.
    """
    n = int(length_m / ROAD_SAMPLE_M) + 1
    s = np.arange(n) * ROAD_SAMPLE_M
    kappa = np.zeros(n)
    r_min = min(
        CURVE_MAX_RADIUS_M,
        max(CURVE_MIN_RADIUS_M, (1.15 * speed_limit_mps) ** 2 / CURVE_DESIGN_LAT_ACCEL_MPS2),
    )
    pos, curved = 0.0, bool(rng.random() < 0.5)
    while pos < length_m:
        if curved:
            radius = rng.uniform(r_min, CURVE_MAX_RADIUS_M)
            arc = rng.uniform(40.0, min(220.0, radius * math.pi / 2))
            kappa[(s >= pos) & (s < pos + arc)] = rng.choice((-1.0, 1.0)) / radius
            pos += arc
        else:
            pos += rng.uniform(40.0, 250.0)
        curved = not curved
    kappa = np.convolve(np.pad(kappa, 15, mode="edge"), np.ones(31) / 31, mode="valid")
    heading0 = rng.uniform(-math.pi, math.pi)
    heading = heading0 + np.concatenate(([0.0], np.cumsum(kappa[:-1]) * ROAD_SAMPLE_M))
    mid = heading + 0.5 * kappa * ROAD_SAMPLE_M  # midpoint rule: exact on arcs
    step = np.stack([np.cos(mid[:-1]), np.sin(mid[:-1])], axis=1) * ROAD_SAMPLE_M
    origin = rng.uniform(-3000.0, 3000.0, size=2)
    xy = origin + np.concatenate((np.zeros((1, 2)), np.cumsum(step, axis=0)))
    return Road(
        xy=xy,
        heading_rad=heading,
        s_m=s,
        curvature_per_m=kappa,
        lane_width_m=lane_width_m,
        n_lanes=n_lanes,
        n_oncoming_lanes=n_oncoming_lanes,
    )


def road_point(road: Road, s_m: np.ndarray, d_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global (x, y) of road coordinates (s along the centreline, d to its left), and the
    centreline heading (rad) at s. Arrays broadcast; s is clamped to the road."""
    x = np.interp(s_m, road.s_m, road.xy[:, 0])
    y = np.interp(s_m, road.s_m, road.xy[:, 1])
    h = np.interp(s_m, road.s_m, road.heading_rad)
    return np.stack([x - d_m * np.sin(h), y + d_m * np.cos(h)], axis=-1), h


def curvature_at(road: Road, s_m: np.ndarray) -> np.ndarray:
    """Signed centreline curvature (1/m, left positive) at arc length ``s_m``."""
    return np.interp(s_m, road.s_m, road.curvature_per_m)


def window_max(values: np.ndarray, window: int) -> np.ndarray:
    """Max of ``values[i : i + window]`` for every i (the window shortens at the end)."""
    padded = np.concatenate((values, np.full(window - 1, values[-1])))
    return np.lib.stride_tricks.sliding_window_view(padded, window).max(axis=1)


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """An angle in [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def max_curvature_ahead(road: Road) -> tuple[np.ndarray, np.ndarray]:
    """Per centreline sample, the largest |curvature| (1/m) within ``CURVE_LOOKAHEAD_M``
    ahead: in the direction of increasing s, and in the oncoming direction."""
    fwd = window_max(np.abs(road.curvature_per_m), int(CURVE_LOOKAHEAD_M))
    bwd = window_max(np.abs(road.curvature_per_m)[::-1], int(CURVE_LOOKAHEAD_M))[::-1]
    return fwd, bwd
