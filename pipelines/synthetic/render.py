"""Render a synthetic ``SceneFrame`` into the five Waymo camera images (OpenCV primitives).

Painter's algorithm: a sky gradient, then the ground plane, road surface and lane markings
(coplanar, drawn in a fixed order), then every object far to near by its distance from the
camera. Objects are boxes (vehicles get a body and a cabin), filled face by face with
back-face culling; lamps are quads on a face or discs facing the camera.

Brake lights, indicators, a works vehicle's beacon and traffic-light states reach a model only
through these images (no label carries them), so they are drawn deliberately exaggerated:
bright, saturated and never smaller than a couple of pixels at 224 px width. All geometry
arrives in the global frame (x east, y north, z up, metres); the ground is the plane
z = ego_pose z (the world is flat).

Rendering is pure and deterministic: the same inputs give the same arrays and JPEG bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from pipelines.synthetic import raster
from pipelines.synthetic.cameras import CameraSpec
from pipelines.synthetic.scene import (
    LIGHT_GREEN,
    LIGHT_RED,
    LIGHT_YELLOW,
    TYPE_CYCLIST,
    TYPE_PEDESTRIAN,
    TYPE_SIGN,
    TYPE_VEHICLE,
    Actor,
    Road,
    SceneFrame,
    TrafficLight,
)

JPEG_QUALITY = 85
ROAD_BEHIND_M, ROAD_AHEAD_M = 40.0, 200.0  # road surface drawn around the ego (arc length)
DASHES_AHEAD_M = 120.0  # dashes beyond this are sub-pixel at the default width
DASH_M, DASH_PERIOD_M = 3.0, 12.0
GROUND_HALF_M = 3000.0  # far edge of the ground square: < 1 px below the horizon
# Lights beyond this (m, from the ego) are not drawn: their lamp-size floor would otherwise put
# a coloured dot on the horizon for any light on the road. Matches world.RENDER_RANGE_M.
LIGHT_RANGE_M = 160.0
REFERENCE_WIDTH_PX = 224  # the CNN's input width; lamp sizes are floored relative to it
SHADE = np.array([0.85, 0.8, 0.68, 0.62, 1.0, 0.45])  # front, back, left, right, top, bottom

Color = raster.Color

_TIMES = {"day": "Day", "dawn/dusk": "Dawn/Dusk", "dawn": "Dawn/Dusk", "dusk": "Dawn/Dusk",
          "night": "Night"}  # fmt: skip
_WEATHERS = ("sunny", "rain")


@dataclass(frozen=True)
class Palette:
    """Colours (BGR) of one time of day and weather; ``ambient`` scales surface colours."""

    sky_top: Color
    sky_horizon: Color
    ground: Color
    road: Color
    line_white: Color
    line_yellow: Color
    ambient: float
    lamps_lit: bool  # headlights and tail lights on (dusk, night)
    glow: bool  # lit lamps glow (night)
    pool: Color | None  # the ego's headlight pool on the road (night)
    mute: float  # 1 = full contrast; rain pulls surface colours towards grey


_PALETTES = {
    "Day": Palette((215, 165, 105), (245, 225, 200), (95, 118, 108), (88, 88, 92),
                   (235, 235, 235), (40, 190, 235), 1.0, False, False, None, 1.0),
    "Dawn/Dusk": Palette((120, 80, 95), (90, 160, 245), (58, 72, 80), (68, 68, 76),
                         (185, 195, 205), (35, 145, 195), 0.65, True, False, None, 1.0),
    "Night": Palette((22, 10, 6), (48, 32, 26), (18, 20, 20), (30, 30, 32),
                     (105, 105, 105), (20, 75, 105), 0.3, True, True, (62, 64, 66), 1.0),
}  # fmt: skip


def palette(time_of_day: str, weather: str) -> Palette:
    """The palette of ``time_of_day`` ("Day" | "Dawn/Dusk" | "Night") and ``weather``."""
    tod = _TIMES.get(time_of_day.lower())
    if tod is None or weather not in _WEATHERS:
        raise ValueError(f"unknown time_of_day/weather {time_of_day!r}/{weather!r}")
    pal = _PALETTES[tod]
    if weather == "sunny":
        return pal
    grey = 150.0 * pal.ambient
    # Rain: an overcast sky and washed-out, lower-contrast surfaces.
    sky = tuple(int(0.25 * c + 0.75 * grey * 1.1) for c in pal.sky_horizon)
    return replace(
        pal,
        sky_top=tuple(int(0.25 * c + 0.75 * grey) for c in pal.sky_top),
        sky_horizon=sky,
        ground=_mute(pal.ground, grey, 0.6),
        road=_mute(pal.road, grey, 0.75),
        line_white=_mute(pal.line_white, grey, 0.6),
        line_yellow=_mute(pal.line_yellow, grey, 0.6),
        mute=0.6,
    )


def _mute(color: Color, grey: float, keep: float) -> Color:
    return tuple(int(keep * c + (1.0 - keep) * grey) for c in color)


def _surface(base: np.ndarray, pal: Palette) -> np.ndarray:
    """Lit surface colours (..., 3) uint8 from base colours (..., 3): ambient, then rain mute."""
    lit = base * pal.ambient
    grey = 150.0 * pal.ambient
    return np.clip(pal.mute * lit + (1.0 - pal.mute) * grey, 0, 255).astype(np.uint8)


# Lamp colours are emissive (not shaded by the palette).
TAIL_OFF, TAIL_NIGHT, TAIL_NIGHT_GLOW = (25, 25, 105), (35, 35, 175), (12, 12, 80)
BRAKE, BRAKE_GLOW = (110, 110, 255), (25, 25, 235)
HEAD_ON, HEAD_GLOW = (215, 245, 255), (120, 140, 150)
AMBER, AMBER_GLOW = (0, 165, 255), (0, 110, 230)  # indicators and beacons
SIGNAL_LIT = {LIGHT_RED: (60, 60, 255), LIGHT_YELLOW: (40, 215, 255), LIGHT_GREEN: (170, 255, 60)}
SIGNAL_GLOW = {LIGHT_RED: (20, 20, 200), LIGHT_YELLOW: (0, 150, 210), LIGHT_GREEN: (110, 200, 20)}
SIGNAL_DARK = {LIGHT_RED: (30, 30, 60), LIGHT_YELLOW: (30, 55, 65), LIGHT_GREEN: (45, 60, 30)}
# Surface base colours (shaded by the palette).
GLASS, HOUSING, METAL = (70, 58, 50), (35, 38, 30), (95, 100, 100)
HEAD_OFF = np.array([200.0, 205.0, 205.0])


def _add_vehicle(b: raster.MeshBuilder, actor: Actor, pal: Palette) -> None:
    """A body box, a glass cabin (cars), rear lights, headlights and their glows.

    Scalar math on purpose: a frame has tens of vehicles and numpy's per-call cost on 3-vectors
    would dominate the frame's build time.
    """
    length, width, height = actor.length_m, actor.width_m, actor.height_m
    yaw = actor.heading_rad
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy = float(actor.center[0]), float(actor.center[1])
    bottom = float(actor.center[2]) - height / 2.0

    def at(fwd_m: float, left_m: float, up_m: float) -> tuple[float, float, float]:
        """Global point of a vehicle-local offset (forward, left from the centre, up from the
        bottom), metres."""
        return (cx + c * fwd_m - s * left_m, cy + s * fwd_m + c * left_m, bottom + up_m)

    fwd, back, lat = (c, s, 0.0), (-c, -s, 0.0), (-s, c, 0.0)
    color = actor.color_bgr
    car = height < 2.2  # trucks and buses stay one tall box
    body_h = 0.6 * height if car else height
    b.box(at(0.0, 0.0, body_h / 2), (length, width, body_h), yaw, color)
    if car:
        cabin_h = height - body_h
        cabin = (GLASS, GLASS, GLASS, GLASS, color, GLASS)  # the roof in the body's colour
        b.box(at(-0.1 * length, 0.0, body_h + cabin_h / 2), (0.5 * length, 0.86 * width, cabin_h),
              yaw, cabin)  # fmt: skip
    braking = actor.brake_light
    lit = pal.lamps_lit and not actor.parked
    # Exaggerated lamps: bigger when braking, plus a glow disc and a high centre stop lamp.
    half_w, half_h = (0.27, 0.19) if braking else (0.2, 0.12)
    lamp_y = width / 2.0 - 0.08 - half_w
    tail = BRAKE if braking else (TAIL_NIGHT if lit else TAIL_OFF)
    head = HEAD_ON if lit else tuple(_surface(HEAD_OFF, pal).tolist())
    rear_x, front_x = -(length / 2 + 0.02), length / 2 + 0.02
    for side in (lamp_y, -lamp_y):
        if braking:
            b.disc(at(rear_x - 0.01, side, 0.75 * body_h), back, 0.0, 0.36,
                   1.6 / REFERENCE_WIDTH_PX, BRAKE_GLOW)  # fmt: skip
        elif lit and pal.glow:
            b.disc(at(rear_x - 0.01, side, 0.75 * body_h), back, 0.0, 0.25,
                   0.6 / REFERENCE_WIDTH_PX, TAIL_NIGHT_GLOW)  # fmt: skip
        if lit and pal.glow:
            b.disc(at(front_x + 0.01, side, 0.6 * body_h), fwd, 0.0, 0.4,
                   1.0 / REFERENCE_WIDTH_PX, HEAD_GLOW)  # fmt: skip
    for side in (lamp_y, -lamp_y):
        b.lamp(at(rear_x, side, 0.75 * body_h), lat, half_w, half_h, back, tail)
        b.lamp(at(front_x, side, 0.6 * body_h), lat, 0.2, 0.1, fwd, head)
    if braking:
        x_back = -(0.35 * length + 0.02) if car else rear_x
        b.lamp(at(x_back, 0.0, height - 0.12), lat, 0.4, 0.07, back, BRAKE)
    if actor.indicator:
        _add_indicator(b, at, actor.indicator * (width / 2.0 - 0.1), rear_x, front_x,
                       0.75 * body_h + half_h + 0.14, fwd, back, lat)  # fmt: skip
    if actor.beacon:
        b.box(at(0.0, 0.0, height + 0.1), (0.3, 0.3, 0.2), yaw, HOUSING)
        b.disc(at(0.0, 0.0, height + 0.25), (0.0, 0.0, 1.0), -1.0, 0.35,
               2.4 / REFERENCE_WIDTH_PX, AMBER)  # fmt: skip
        for side in (lamp_y, -lamp_y):  # hazard lamps, steady
            b.disc(at(rear_x - 0.01, side, 0.75 * body_h + 0.3), back, 0.0, 0.3,
                   1.4 / REFERENCE_WIDTH_PX, AMBER)  # fmt: skip


def _add_indicator(b, at, left_m, rear_x, front_x, up_m, fwd, back, lat) -> None:
    """Lit indicator lamps on one side (``left_m`` from the centre, m): rear and front
    corners, each with a glow disc, so a blink shows at 224 px from tens of metres."""
    for x, normal in ((rear_x - 0.01, back), (front_x + 0.01, fwd)):
        b.disc(at(x, left_m, up_m), normal, 0.0, 0.42, 1.8 / REFERENCE_WIDTH_PX, AMBER_GLOW)
        b.lamp(at(x + (0.01 if x < 0 else -0.01), left_m, up_m), lat, 0.16, 0.1, normal, AMBER)


def _add_actor(b: raster.MeshBuilder, actor: Actor, ground_z: float, pal: Palette) -> None:
    center = np.asarray(actor.center, float)
    dims = np.array([actor.length_m, actor.width_m, actor.height_m])
    b.begin()
    if actor.type == TYPE_VEHICLE:
        _add_vehicle(b, actor, pal)
    elif actor.type == TYPE_SIGN:
        bottom = center[2] - actor.height_m / 2.0
        pole_h = max(bottom - ground_z, 0.0)
        if pole_h > 0.0:
            b.box([center[0], center[1], ground_z + pole_h / 2], (0.08, 0.08, pole_h),
                  actor.heading_rad, METAL)  # fmt: skip
        b.box(center, dims, actor.heading_rad, actor.color_bgr)
    elif actor.type == TYPE_PEDESTRIAN:
        # Darker legs under the actor's colour: reads as a person rather than a post.
        legs_h = 0.45 * actor.height_m
        bottom = center[2] - actor.height_m / 2.0
        b.box([center[0], center[1], bottom + legs_h / 2], (dims[0], dims[1], legs_h),
              actor.heading_rad, np.array([60.0, 50.0, 45.0]))  # fmt: skip
        b.box([center[0], center[1], bottom + legs_h + (actor.height_m - legs_h) / 2],
              (dims[0], dims[1], actor.height_m - legs_h), actor.heading_rad,
              actor.color_bgr)  # fmt: skip
    elif actor.type == TYPE_CYCLIST:
        # A narrow dark bicycle the box's length, the rider above it: not a pedestrian's shape.
        bike_h = 0.5 * actor.height_m
        bottom = center[2] - actor.height_m / 2.0
        b.box([center[0], center[1], bottom + bike_h / 2], (dims[0], 0.15, bike_h),
              actor.heading_rad, np.array([40.0, 40.0, 40.0]))  # fmt: skip
        b.box([center[0], center[1], bottom + bike_h + (actor.height_m - bike_h) / 2],
              (0.35 * dims[0], dims[1], actor.height_m - bike_h), actor.heading_rad,
              actor.color_bgr)  # fmt: skip
    else:  # unknown objects: one box
        b.box(center, dims, actor.heading_rad, actor.color_bgr)
    # The margin covers lamps, glows and a sign's pole below its plate.
    b.end(center, 0.5 * float(np.linalg.norm(dims)) + 0.6 + max(center[2] - ground_z, 0.0))


def _add_light(b: raster.MeshBuilder, light: TrafficLight, road: Road, ground_z: float) -> None:
    """Pole at the road's edge, an arm over the road, a housing and three lamps facing traffic."""
    pos = np.asarray(light.position, float)
    f = light.facing_rad
    facing = np.array([math.cos(f), math.sin(f), 0.0])
    pole_dir = np.array([-math.sin(f), math.cos(f), 0.0])  # the approaching drivers' right
    i = int(np.argmin(np.sum((road.xy - pos[:2]) ** 2, axis=1)))
    h = road.heading_rad[i]
    n_left = np.array([-math.sin(h), math.cos(h), 0.0])
    e = float((pos[:2] - road.xy[i]) @ n_left[:2])
    side = float(pole_dir @ n_left)
    edge = (road.n_oncoming_lanes if side > 0 else -road.n_lanes) * road.lane_width_m
    target = edge + (1.0 if side > 0 else -1.0)
    reach = float(np.clip((target - e) / side if abs(side) > 0.3 else 0.0, 0.0, 15.0))
    top = pos[2] + 1.6
    base = pos + reach * pole_dir
    b.begin()
    b.box([base[0], base[1], (ground_z + top) / 2], (0.25, 0.25, top - ground_z), f, METAL)
    if reach > 0.3:
        mid = pos + 0.5 * reach * pole_dir
        b.box([mid[0], mid[1], pos[2] + 1.25], (0.18, reach, 0.18), f, METAL)
    b.box(pos, (0.5, 1.1, 2.9), f, HOUSING)
    cos_min = math.cos(math.radians(75.0))  # lamps only for cameras roughly in front
    front = pos + 0.27 * facing
    for state, dz in ((LIGHT_RED, 0.9), (LIGHT_YELLOW, 0.0), (LIGHT_GREEN, -0.9)):
        if state == light.state:
            b.disc(front + [0, 0, dz], facing, cos_min, 0.65, 2.2 / REFERENCE_WIDTH_PX,
                   SIGNAL_GLOW[state])  # fmt: skip
    for state, dz in ((LIGHT_RED, 0.9), (LIGHT_YELLOW, 0.0), (LIGHT_GREEN, -0.9)):
        color = SIGNAL_LIT[state] if state == light.state else SIGNAL_DARK[state]
        b.disc(front + [0, 0, dz] + 0.01 * facing, facing, cos_min, 0.35,
               1.2 / REFERENCE_WIDTH_PX, color)  # fmt: skip
    b.end(0.5 * (pos + base), 0.5 * reach + (top - ground_z) + 1.5)


def _road_frame(road: Road, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline points (S, 2) and unit left normals (S, 2) at arc lengths ``s_query`` (m)."""
    x = np.interp(s_query, road.s_m, road.xy[:, 0])
    y = np.interp(s_query, road.s_m, road.xy[:, 1])
    # Interpolate the heading's cosine and sine, not the angle, which may wrap at +-pi.
    c = np.interp(s_query, road.s_m, np.cos(road.heading_rad))
    s = np.interp(s_query, road.s_m, np.sin(road.heading_rad))
    norm = np.hypot(c, s)
    return np.stack([x, y], axis=1), np.stack([-s / norm, c / norm], axis=1)


def _strip(pts: np.ndarray, normals: np.ndarray, lo: float, hi: float, z: float) -> np.ndarray:
    """Ground polygon (2S, 3) between lateral offsets ``lo`` < ``hi`` (m, left positive)."""
    left = pts + hi * normals
    right = pts + lo * normals
    ring = np.vstack([left, right[::-1]])
    return np.hstack([ring, np.full((len(ring), 1), z)])


def _ground(road: Road, ego_pose: np.ndarray, ground_z: float, pal: Palette):
    """Ground square, road surface, headlight pool and lane markings near the ego.

    Returns ([(polygon (K, 3), colour, convex)], dashes (D, 4, 3)), global frame.
    """
    ego = ego_pose[:3, 3]
    sq = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float) * GROUND_HALF_M + ego[:2]
    polys = [(np.hstack([sq, np.full((4, 1), ground_z)]), pal.ground, True)]
    i0 = int(np.argmin(np.sum((road.xy - ego[:2]) ** 2, axis=1)))
    s0, s_min, s_max = road.s_m[i0], road.s_m[0], road.s_m[-1]
    # Finer samples near the car, where curvature shows most, coarser far ahead.
    grid = s0 + np.concatenate([np.arange(-ROAD_BEHIND_M, 40.0, 2.0),
                                np.arange(40.0, ROAD_AHEAD_M + 1e-6, 5.0)])  # fmt: skip
    grid = np.unique(np.clip(grid, s_min, s_max))
    if len(grid) < 2:
        return polys, np.zeros((0, 4, 3))
    pts, nrm = _road_frame(road, grid)
    w = road.lane_width_m
    right_edge, left_edge = -road.n_lanes * w, road.n_oncoming_lanes * w
    polys.append((_strip(pts, nrm, right_edge, left_edge, ground_z), pal.road, False))
    if pal.pool is not None:
        pool_vehicle = np.array(
            [[2.5, 1.3, 0, 1], [30, 5, 0, 1], [30, -5, 0, 1], [2.5, -1.3, 0, 1]]
        )
        pool = (pool_vehicle @ ego_pose.T)[:, :3]
        pool[:, 2] = ground_z
        polys.append((pool, pal.pool, True))
    polys.append((_strip(pts, nrm, -0.15, 0.15, ground_z), pal.line_yellow, False))
    # Edge lines lie just inside the road surface.
    polys.append((_strip(pts, nrm, right_edge, right_edge + 0.15, ground_z), pal.line_white, False))
    polys.append((_strip(pts, nrm, left_edge - 0.15, left_edge, ground_z), pal.line_white, False))
    offsets = [-k * w for k in range(1, road.n_lanes)] + [
        k * w for k in range(1, road.n_oncoming_lanes)
    ]
    # Dashes are fixed to arc length, so they stream past the car as it drives.
    s_hi = min(s0 + DASHES_AHEAD_M, s_max - DASH_M)
    starts = np.arange(math.ceil((grid[0]) / DASH_PERIOD_M) * DASH_PERIOD_M, s_hi, DASH_PERIOD_M)
    if not offsets or len(starts) == 0:
        return polys, np.zeros((0, 4, 3))
    p0, n0 = _road_frame(road, starts)
    p1, n1 = _road_frame(road, starts + DASH_M)
    off = np.array(offsets)[:, None, None]  # (L, 1, 1)
    hw = 0.08
    quad = np.stack(
        [p0 + (off + hw) * n0, p1 + (off + hw) * n1, p1 + (off - hw) * n1, p0 + (off - hw) * n0],
        axis=2,
    )  # (L, D, 4, 2)
    quad = quad.reshape(-1, 4, 2)
    dashes = np.concatenate([quad, np.full(quad.shape[:2] + (1,), ground_z)], axis=2)
    return polys, dashes


def build_mesh(frame: SceneFrame, road: Road, pal: Palette) -> raster.Mesh:
    """Everything drawable in ``frame``, camera-independent (global frame)."""
    ego_pose = np.asarray(frame.ego_pose, float)
    ground_z = float(ego_pose[2, 3])
    polys, dashes = _ground(road, ego_pose, ground_z, pal)
    b = raster.MeshBuilder()
    for actor in frame.actors:
        _add_actor(b, actor, ground_z, pal)
    for light in frame.lights:
        if np.hypot(*(np.asarray(light.position[:2]) - ego_pose[:2, 3])) <= LIGHT_RANGE_M:
            _add_light(b, light, road, ground_z)
    return b.build(polys, dashes, pal.line_white, lambda base: _surface(base, pal), SHADE)


@lru_cache(maxsize=64)
def _sky(width: int, height: int, horizon_px: float, top: Color, bottom: Color) -> np.ndarray:
    """A vertical sky gradient (H, W, 3) uint8 reaching ``bottom`` at the horizon row."""
    t = np.clip(np.arange(height, dtype=np.float64) / max(horizon_px, 1.0), 0.0, 1.0)[:, None]
    rows = (1.0 - t) * np.array(top, float) + t * np.array(bottom, float)
    img = np.repeat(np.rint(rows).astype(np.uint8)[:, None, :], width, axis=1)
    img.setflags(write=False)
    return img


def project_to_image(
    camera: CameraSpec, ego_pose: np.ndarray, points_global: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of global-frame points (N, 3) in ``camera`` on the car at ``ego_pose``.

    Returns uv (N, 2) in pixels (u right, v down; NaN where the point is not in front of the
    camera) and depth (N,), metres along the optical axis (camera-frame x).
    """
    view = raster.camera_view(camera, ego_pose)
    pc = raster.to_camera(view, np.asarray(points_global, float).reshape(-1, 3))
    depth = pc[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = raster.pinhole(camera, pc)
    uv[depth <= 0.0] = np.nan
    return uv, depth


def _render_camera(mesh: raster.Mesh, view: raster.CameraView, pal: Palette) -> np.ndarray:
    spec = view.spec
    img = _sky(spec.width, spec.height, spec.c_v, pal.sky_top, pal.sky_horizon).copy()
    raster.paint(img, mesh, view)
    return img


def render_arrays(
    frame: SceneFrame, road: Road, rig: list[CameraSpec], time_of_day: str, weather: str
) -> dict[str, np.ndarray]:
    """Camera name -> BGR image (height, width, 3) uint8 of ``frame`` through each of ``rig``."""
    pal = palette(time_of_day, weather)
    mesh = build_mesh(frame, road, pal)
    ego_pose = np.asarray(frame.ego_pose, float)
    return {
        spec.name: _render_camera(mesh, raster.camera_view(spec, ego_pose), pal) for spec in rig
    }


def encode_jpeg(img: np.ndarray) -> bytes:
    """JPEG bytes of a BGR image at the fixed ``JPEG_QUALITY`` (deterministic)."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def render_frame(
    frame: SceneFrame, road: Road, rig: list[CameraSpec], time_of_day: str, weather: str
) -> dict[str, bytes]:
    """Camera name -> JPEG bytes of ``frame`` through each camera of ``rig``.

    ``time_of_day`` is "Day" | "Dawn/Dusk" | "Night" and ``weather`` "sunny" | "rain" (the
    Segment's values). Deterministic: the same inputs give the same bytes.
    """
    images = render_arrays(frame, road, rig, time_of_day, weather)
    return {name: encode_jpeg(img) for name, img in images.items()}
