"""What lines the road: parked cars, signs, and pedestrians on the sidewalks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.synthetic.ego import EGO_START_S_M
from pipelines.synthetic.ids import object_id
from pipelines.synthetic.roads import road_point, wrap_angle
from pipelines.synthetic.scene import TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE, Actor, Road
from pipelines.synthetic.signals import JUNCTION_WIDTH_M, Signal
from pipelines.synthetic.traffic import PALETTE, vehicle_size


def static_objects(
    rng: np.random.Generator,
    road: Road,
    signals: list[Signal],
    parking: bool,
    edge: float,
    edge_on: float,
    road_len: float,
) -> list[Actor]:
    """Parked cars along the right kerb, and signs on both roadsides."""
    out: list[Actor] = []
    near_junction = [(g.stop_s_m - 25.0, g.stop_s_m + JUNCTION_WIDTH_M + 25.0) for g in signals]

    def clear(s: float) -> bool:
        return 10.0 < s < road_len - 10.0 and all(not (a <= s <= b) for a, b in near_junction)

    if parking:
        s = EGO_START_S_M - 100.0
        while s < road_len - 20.0:
            s += rng.exponential(25.0)
            dims = vehicle_size(rng)
            if dims[0] > 6.0:
                continue
            s_c = s + dims[0] / 2
            s = s_c + dims[0] / 2 + rng.uniform(1.0, 3.0)
            if not clear(s_c):
                continue
            d = -(edge + 0.4 + dims[1] / 2)
            out.append(_static_actor(rng, road, s_c, d, 1.0, dims, TYPE_VEHICLE, parked=True))
    for side, d in ((1.0, -(edge + 2.6)), (-1.0, edge_on + 2.6)):
        s = EGO_START_S_M - 100.0 + rng.uniform(0, 60.0)
        while s < road_len - 20.0:
            if clear(s):
                dims = (0.08, rng.uniform(0.6, 0.9), rng.uniform(0.6, 0.9))
                out.append(
                    _static_actor(rng, road, s, d, side, dims, TYPE_SIGN, z=rng.uniform(1.8, 2.4))
                )
            s += rng.uniform(50.0, 140.0)
    return out


def _static_actor(rng, road, s, d, side, dims, kind, parked=False, z=None) -> Actor:
    xy, h = road_point(road, np.float64(s), np.float64(d))
    heading = float(h) if side > 0 else float(h) + math.pi
    return Actor(
        id=object_id(rng),
        type=kind,
        center=np.array([xy[0], xy[1], dims[2] / 2 if z is None else z]),
        length_m=float(dims[0]),
        width_m=float(dims[1]),
        height_m=float(dims[2]),
        heading_rad=wrap_angle(heading),
        velocity=np.zeros(3),
        accel=np.zeros(3),
        color_bgr=PALETTE[int(rng.integers(len(PALETTE)))]
        if kind == TYPE_VEHICLE
        else (200, 200, 200),
        parked=parked,
    )


@dataclass(frozen=True)
class Walkers:
    """Pedestrians on the sidewalks, walking at constant speed (or standing)."""

    ids: list[str]
    s0: np.ndarray
    d: np.ndarray
    speed: np.ndarray  # signed, along s
    size: np.ndarray  # (n, 3) length, width, height
    colors: list[tuple[int, int, int]]


def pedestrians(rng, edge, edge_on, v_lim, duration_s) -> Walkers:
    n = int(rng.integers(0, 16))
    side = rng.choice((-1.0, 1.0), size=n)
    d = np.where(side < 0, -(edge + 4.0), edge_on + 4.0) + rng.uniform(-0.8, 0.8, size=n)
    s0 = EGO_START_S_M + rng.uniform(-40.0, 0.9 * v_lim * duration_s + 100.0, size=n)
    walking = rng.random(n) < 0.7
    speed = np.where(walking, rng.uniform(0.9, 1.6, size=n) * rng.choice((-1, 1), size=n), 0.0)
    size = np.stack(
        [rng.uniform(0.5, 0.9, n), rng.uniform(0.5, 0.9, n), rng.uniform(1.5, 1.9, n)], axis=1
    )
    colors = [PALETTE[int(i)] for i in rng.integers(len(PALETTE), size=n)]
    return Walkers([object_id(rng) for _ in range(n)], s0, d, speed, size, colors)


def walkers_at(road: Road, w: Walkers, t: float, center: np.ndarray, range_m: float) -> list[Actor]:
    """Pedestrians at time ``t`` (s) within ``range_m`` (m) of ``center`` (global x, y)."""
    if not len(w.ids):
        return []
    s = w.s0 + w.speed * t
    xy, h = road_point(road, s, w.d)
    near = np.hypot(*(xy - center).T) < range_m
    heading = wrap_angle(h + np.where(w.speed < 0, np.pi, 0.0))
    out = []
    for i in np.flatnonzero(near):
        vel = np.array([w.speed[i] * math.cos(h[i]), w.speed[i] * math.sin(h[i]), 0.0])
        out.append(
            Actor(
                id=w.ids[i],
                type=TYPE_PEDESTRIAN,
                center=np.array([xy[i, 0], xy[i, 1], w.size[i, 2] / 2]),
                length_m=float(w.size[i, 0]),
                width_m=float(w.size[i, 1]),
                height_m=float(w.size[i, 2]),
                heading_rad=float(heading[i]),
                velocity=vel,
                accel=np.zeros(3),
                color_bgr=w.colors[i],
            )
        )
    return out
