"""Tests of the synthetic renderer (render.py) and its rasteriser (raster.py)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from pipelines.synthetic import raster
from pipelines.synthetic.cameras import CAMERA_NAMES, camera_rig, camera_spec
from pipelines.synthetic.render import (
    palette,
    project_to_image,
    render_arrays,
    render_frame,
)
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

LANE_W = 3.7
EGO_Y = -0.5 * LANE_W  # centre of the innermost same-direction lane of the straight road
CNN_WIDTH = 224


def straight_road() -> Road:
    """Along global +x from x = -200 to 400 m; two lanes east, one lane west."""
    s = np.arange(0.0, 600.0, 1.0)
    xy = np.stack([s - 200.0, np.zeros_like(s)], axis=1)
    return Road(xy, np.zeros_like(s), s, np.zeros_like(s), LANE_W, 2, 1)


def curved_road(radius_m: float = 150.0) -> Road:
    """Straight along +x up to x = 0, then a left curve of ``radius_m``."""
    s = np.arange(0.0, 600.0, 1.0)
    kappa = np.where(s < 200.0, 0.0, 1.0 / radius_m)
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1])])
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0) - [201.0, 0.0]
    return Road(xy, heading, s, kappa, LANE_W, 2, 1)


def pose(x: float = 0.0, y: float = EGO_Y, yaw: float = 0.0) -> np.ndarray:
    p = np.eye(4)
    p[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    p[:2, 3] = x, y
    return p


def car(x: float, y: float = EGO_Y, yaw: float = 0.0, **kw) -> Actor:
    """A grey car whose box centre is at (x, y), global frame."""
    return Actor(
        kw.pop("id", "car"), TYPE_VEHICLE, np.array([x, y, 0.75]), 4.6, 1.9, 1.5, yaw,
        np.zeros(3), np.zeros(3), color_bgr=(128, 128, 128), **kw,
    )  # fmt: skip


def frame(actors=(), lights=(), ego_pose=None) -> SceneFrame:
    ego_pose = pose() if ego_pose is None else ego_pose
    return SceneFrame(0, ego_pose, np.zeros(3), np.zeros(3), 0.0, list(actors), list(lights))


def front(width: int = 480):
    return camera_spec("FRONT", width)


def to_cnn(jpeg: bytes) -> tuple[np.ndarray, float]:
    """Decode and downscale to the CNN's width; returns the image and the scale applied."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    scale = CNN_WIDTH / img.shape[1]
    size = (CNN_WIDTH, int(round(img.shape[0] * scale)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA), scale


def window(img: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return img[max(v - half, 0) : v + half + 1, max(u - half, 0) : u + half + 1].astype(float)


@pytest.mark.parametrize("width", [480, 320])
def test_images_decode_at_the_rig_sizes(width):
    rig = camera_rig(width)
    jpegs = render_frame(frame([car(25.0)]), curved_road(), rig, "Day", "sunny")
    assert list(jpegs) == list(CAMERA_NAMES.values())
    for spec in rig:
        img = cv2.imdecode(np.frombuffer(jpegs[spec.name], np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (spec.height, spec.width, 3)
    # The real aspect ratios: 3:2 front cameras, 1920x886 side cameras.
    assert rig[0].height == round(width * 2 / 3)
    assert rig[3].height == round(width * 886 / 1920)


def test_same_inputs_give_the_same_bytes_and_scenes_differ():
    rig, road = camera_rig(480), curved_road()
    scene = frame([car(25.0, brake_light=True), car(40.0, -1.5 * LANE_W, id="b")])
    first = render_frame(scene, road, rig, "Dawn/Dusk", "rain")
    assert first == render_frame(scene, road, rig, "Dawn/Dusk", "rain")
    other = render_frame(frame([car(30.0)]), road, rig, "Dawn/Dusk", "rain")
    assert first["FRONT"] != other["FRONT"]


def test_project_to_image_matches_the_pinhole_formula():
    spec = front(480)
    ego = pose(10.0, -3.0, 0.4)
    cam_to_global = ego @ spec.extrinsic
    p_cam = np.array([[12.0, 2.0, -1.0], [-5.0, 0.0, 0.0]])  # one ahead, one behind
    p_global = p_cam @ cam_to_global[:3, :3].T + cam_to_global[:3, 3]
    uv, depth = project_to_image(spec, ego, p_global)
    np.testing.assert_allclose(depth, [12.0, -5.0], atol=1e-9)
    expected = [spec.c_u - spec.f_u * 2.0 / 12.0, spec.c_v - spec.f_v * -1.0 / 12.0]
    np.testing.assert_allclose(uv[0], expected, atol=1e-9)
    assert np.isnan(uv[1]).all()


def test_car_ahead_in_the_ego_lane_shows_in_front_only():
    rig, road = camera_rig(480), straight_road()
    empty = render_arrays(frame(), road, rig, "Day", "sunny")
    with_car = render_arrays(frame([car(25.0)]), road, rig, "Day", "sunny")
    uv, _ = project_to_image(rig[0], pose(), np.array([[25.0, EGO_Y, 0.75]]))
    near_centre = np.abs(window(with_car["FRONT"], uv[0], 3) - window(empty["FRONT"], uv[0], 3))
    assert near_centre.sum(axis=2).min() > 30  # every pixel around the centre is the car's
    np.testing.assert_array_equal(with_car["SIDE_LEFT"], empty["SIDE_LEFT"])
    np.testing.assert_array_equal(with_car["SIDE_RIGHT"], empty["SIDE_RIGHT"])


def test_nothing_behind_the_camera_is_drawn():
    rig, road = camera_rig(480), straight_road()
    empty = render_arrays(frame(), road, rig, "Night", "sunny")
    behind = [car(-10.0, brake_light=True), car(-10.0, -1.5 * LANE_W, yaw=math.pi, id="b")]
    lights = [TrafficLight(np.array([-15.0, EGO_Y, 5.5]), 0.0, LIGHT_RED)]
    drawn = render_arrays(frame(behind, lights), road, rig, "Night", "sunny")
    for name in ("FRONT", "FRONT_LEFT", "FRONT_RIGHT"):
        np.testing.assert_array_equal(drawn[name], empty[name])


@pytest.mark.parametrize("distance_m", [5.0, 20.0, 60.0])
@pytest.mark.parametrize("time_of_day", ["Day", "Night"])
def test_brake_lights_are_clearly_red_at_cnn_resolution(distance_m, time_of_day):
    rig, road = camera_rig(480, "FRONT"), straight_road()
    x = 1.5 + distance_m + 2.3  # the rear face is ``distance_m`` ahead of the FRONT camera
    # The rear lights sit on the back face, 0.75 of the way up the 0.9 m body, ~0.6 m off-centre.
    rear = np.array([[x - 2.3, EGO_Y + dy, 0.675] for dy in (0.6, -0.6)])
    uv, _ = project_to_image(rig[0], pose(), rear)
    red = {}
    for braking in (False, True):
        jpeg = render_frame(frame([car(x, brake_light=braking)]), road, rig, time_of_day, "sunny")
        img, scale = to_cnn(jpeg["FRONT"])
        half = max(1, int(round(0.3 * rig[0].f_u * scale / distance_m)))
        lamps = np.concatenate([window(img, p * scale, half).reshape(-1, 3) for p in uv])
        red[braking] = lamps[:, 2].mean(), (lamps[:, 2] - lamps[:, :2].max(axis=1)).mean()
    (r_off, redness_off), (r_on, redness_on) = red[False], red[True]
    assert r_on > r_off + 50.0, red
    assert redness_on > redness_off + 40.0, red


@pytest.mark.parametrize("distance_m", [30.0, 55.0, 80.0])
def test_red_and_green_lights_differ_in_colour_at_cnn_resolution(distance_m):
    rig, road = camera_rig(480, "FRONT"), straight_road()
    head = np.array([1.5 + distance_m, EGO_Y, 5.5])
    uv, _ = project_to_image(rig[0], pose(), head[None])
    colour = {}
    for state in (LIGHT_RED, LIGHT_GREEN):
        light = TrafficLight(head, math.pi, state)  # facing the approaching ego
        img, scale = to_cnn(render_frame(frame(lights=[light]), road, rig, "Day", "sunny")["FRONT"])
        half = max(2, int(round(1.2 * rig[0].f_u * scale / distance_m)))  # the whole head
        px = window(img, uv[0] * scale, half).reshape(-1, 3)  # B, G, R
        colour[state] = (px[:, 2] - px[:, 1]).max(), (px[:, 1] - px[:, 2]).max()  # red, green
    assert colour[LIGHT_RED][0] > 100 and colour[LIGHT_RED][1] < 60, colour
    assert colour[LIGHT_GREEN][1] > 100 and colour[LIGHT_GREEN][0] < 60, colour


def test_lamps_of_a_light_facing_away_are_not_drawn():
    rig, road = camera_rig(480, "FRONT"), straight_road()
    head = np.array([40.0, EGO_Y, 5.5])
    uv, _ = project_to_image(rig[0], pose(), head[None])
    away = render_arrays(frame(lights=[TrafficLight(head, 0.0, LIGHT_RED)]), road, rig, "Day",
                         "sunny")["FRONT"]  # fmt: skip
    toward = render_arrays(frame(lights=[TrafficLight(head, math.pi, LIGHT_RED)]), road, rig,
                           "Day", "sunny")["FRONT"]  # fmt: skip

    def max_redness(img):
        w = window(img, uv[0], 25).reshape(-1, 3)
        return (w[:, 2] - w[:, :2].max(axis=1)).max()

    assert max_redness(toward) > 150
    assert max_redness(away) < 30  # the back of the housing and the pole only
    # Beyond the render range a light is left out altogether.
    far = TrafficLight(np.array([300.0, EGO_Y, 5.5]), math.pi, LIGHT_RED)
    np.testing.assert_array_equal(
        render_arrays(frame(lights=[far]), road, rig, "Day", "sunny")["FRONT"],
        render_arrays(frame(), road, rig, "Day", "sunny")["FRONT"],
    )


def test_oncoming_headlights_shine_at_night_only():
    rig, road = camera_rig(480, "FRONT"), straight_road()
    oncoming = car(30.0, 0.5 * LANE_W, yaw=math.pi, id="oncoming")
    # Its headlights: on the front face (towards the ego), ~0.6 m either side of its axis.
    lamps = np.array([[30.0 - 2.3, 0.5 * LANE_W + dy, 0.54] for dy in (0.6, -0.6)])
    uv, _ = project_to_image(rig[0], pose(), lamps)
    bright = {}
    for tod in ("Day", "Night"):
        img = render_arrays(frame([oncoming]), road, rig, tod, "sunny")["FRONT"]
        bright[tod] = min(window(img, p, 1).sum(axis=2).max() for p in uv)
    assert bright["Night"] > 600 and bright["Night"] > bright["Day"] + 60, bright


def test_night_is_darker_and_rain_is_lower_contrast():
    rig, road = camera_rig(480), curved_road()
    scene = frame([car(20.0), car(35.0, -1.5 * LANE_W, id="b")])
    day = render_arrays(scene, road, rig, "Day", "sunny")
    night = render_arrays(scene, road, rig, "Night", "sunny")
    rain = render_arrays(scene, road, rig, "Day", "rain")
    for name in day:
        assert night[name].mean() < 0.5 * day[name].mean()
        grey = [cv2.cvtColor(x[name], cv2.COLOR_BGR2GRAY).std() for x in (day, rain)]
        assert grey[1] < 0.8 * grey[0]


def test_curved_road_surface_follows_the_curve():
    road, spec = curved_road(150.0), front(480)
    pal = palette("Day", "sunny")
    img = render_arrays(frame(), road, [spec], "Day", "sunny")["FRONT"]
    # Ego lane centre 60 m ahead along the curve (the curve starts at x = 0, the ego's x).
    i = 60
    h = road.heading_rad[200 + i]
    lane = road.xy[200 + i] + EGO_Y * np.array([-math.sin(h), math.cos(h)])
    off_road = road.xy[200 + i] - 20.0 * np.array([-math.sin(h), math.cos(h)])
    uv, depth = project_to_image(spec, pose(), np.array([[*lane, 0.0], [*off_road, 0.0]]))
    assert uv[0, 0] < spec.c_u - 20  # the curve bends left
    assert tuple(window(img, uv[0], 0)[0, 0]) == pal.road
    assert tuple(window(img, uv[1], 0)[0, 0]) == pal.ground


def test_pedestrian_cyclist_sign_and_parked_car_are_drawn_and_unknown_times_rejected():
    rig, road = camera_rig(480, "FRONT_RIGHT"), straight_road()

    def actor(kind, xyz, dims):
        return Actor(f"{kind}", kind, np.array(xyz), *dims, 0.0, np.zeros(3), np.zeros(3),
                     color_bgr=(20, 200, 20))  # fmt: skip

    ped = actor(TYPE_PEDESTRIAN, [12.0, -9.0, 0.9], (0.5, 0.6, 1.8))
    bike = actor(TYPE_CYCLIST, [25.0, -12.0, 0.85], (1.8, 0.6, 1.7))
    sign = actor(TYPE_SIGN, [30.0, -16.0, 2.4], (0.1, 0.8, 0.8))
    parked = car(18.0, -2.0 * LANE_W - 1.0, parked=True, id="q")
    empty = render_arrays(frame(), road, rig, "Day", "sunny")["FRONT_RIGHT"]
    drawn = render_arrays(frame([ped, bike, sign, parked]), road, rig, "Day", "sunny")
    drawn = drawn["FRONT_RIGHT"]
    centres = ([12.0, -9.0, 1.3], [25.0, -12.0, 1.3], [30.0, -16.0, 2.4], [30.0, -16.0, 1.0],
               [18.0, -2.0 * LANE_W - 1.0, 0.75])  # fmt: skip
    for centre in centres:
        uv, _ = project_to_image(rig[0], pose(), np.array([centre]))
        assert np.abs(window(drawn, uv[0], 1) - window(empty, uv[0], 1)).sum() > 0
    with pytest.raises(ValueError):
        render_frame(frame(), road, rig, "Noon", "sunny")


def test_clip_near_keeps_the_part_in_front():
    square = np.array([[-1.0, 1.0, 0.0], [3.0, 1.0, 0.0], [3.0, -1.0, 0.0], [-1.0, -1.0, 0.0]])
    clipped = raster.clip_near(square)
    assert clipped[:, 0].min() == pytest.approx(raster.NEAR_M)
    x, y = clipped[:, 0], clipped[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))  # shoelace
    assert area == pytest.approx(2.0 * (3.0 - raster.NEAR_M))
    assert len(raster.clip_near(square - [5.0, 0.0, 0.0])) == 0
    np.testing.assert_array_equal(raster.clip_near(square + [5.0, 0.0, 0.0]), square + [5, 0, 0])


def test_a_car_straddling_the_near_plane_is_clipped_not_wrapped():
    # A 12 m truck alongside the ego in the lane to its right, from 2 m behind the FRONT camera
    # to 10 m ahead of it: the part in front of the near plane lies wholly right of the image
    # centre; projecting the part behind without clipping would smear it across the left.
    rig, road = camera_rig(480, "FRONT"), straight_road()
    beside = Actor("truck", TYPE_VEHICLE, np.array([1.5 + 4.0, EGO_Y - LANE_W, 1.6]), 12.0, 2.5,
                   3.2, 0.0, np.zeros(3), np.zeros(3), color_bgr=(40, 40, 160))  # fmt: skip
    img = render_arrays(frame([beside]), road, rig, "Day", "sunny")["FRONT"]
    empty = render_arrays(frame(), road, rig, "Day", "sunny")["FRONT"]
    changed = np.abs(img.astype(int) - empty).sum(axis=2) > 0
    c_u = int(rig[0].c_u)
    assert changed[:, c_u:].mean() > 0.05
    assert not changed[:, :c_u].any()


def test_nearer_car_hides_the_farther_whatever_the_actor_order():
    rig, road = camera_rig(480, "FRONT"), straight_road()
    near = car(15.0, id="near")
    far = Actor("far", TYPE_VEHICLE, np.array([30.0, EGO_Y, 0.75]), 4.6, 1.9, 1.5, 0.0,
                np.zeros(3), np.zeros(3), color_bgr=(0, 220, 0))  # fmt: skip
    both = render_arrays(frame([near, far]), road, rig, "Day", "sunny")["FRONT"]
    swapped = render_arrays(frame([far, near]), road, rig, "Day", "sunny")["FRONT"]
    near_only = render_arrays(frame([near]), road, rig, "Day", "sunny")["FRONT"]
    np.testing.assert_array_equal(both, swapped)
    # Seen from 2.1 m up, the far car's centre lies behind the near car's cabin.
    uv, _ = project_to_image(rig[0], pose(), np.array([[30.0, EGO_Y, 0.75]]))
    np.testing.assert_array_equal(window(both, uv[0], 2), window(near_only, uv[0], 2))
    # Its roof still shows above the near car.
    roof, _ = project_to_image(rig[0], pose(), np.array([[30.0, EGO_Y, 1.5]]))
    assert np.abs(window(both, roof[0], 0) - window(near_only, roof[0], 0)).sum() > 0


def _amberness(px: np.ndarray) -> float:
    """Largest (red + green) / 2 - blue over BGR pixels (N, 3): high for amber, ~0 for grey."""
    return float(((px[:, 2] + px[:, 1]) / 2 - px[:, 0]).max())


@pytest.mark.parametrize("distance_m", [15.0, 40.0])
@pytest.mark.parametrize("time_of_day", ["Day", "Night"])
def test_indicators_are_amber_on_the_signalling_side_at_cnn_resolution(distance_m, time_of_day):
    # A car in the lane to the right, indicating left (towards the ego's lane).
    rig, road = camera_rig(480, "FRONT"), straight_road()
    x, y = 1.5 + distance_m + 2.3, EGO_Y - LANE_W
    corners = np.array([[x - 2.3, y + dy, 0.95] for dy in (0.85, -0.85)])  # left, right
    uv, _ = project_to_image(rig[0], pose(), corners)
    amber = {}
    for side in (0, 1):
        scene = frame([car(x, y, indicator=side)])
        img, scale = to_cnn(render_frame(scene, road, rig, time_of_day, "sunny")["FRONT"])
        half = max(1, int(round(0.3 * rig[0].f_u * scale / distance_m)))
        amber[side] = [_amberness(window(img, p * scale, half).reshape(-1, 3)) for p in uv]
    assert amber[1][0] > amber[0][0] + 60, amber  # lit on the left
    assert amber[1][1] < amber[1][0] - 40, amber  # not on the right


def test_a_works_vehicle_beacon_shows_beyond_label_range_at_cnn_resolution():
    rig, road = camera_rig(480, "FRONT"), straight_road()
    x = 1.5 + 120.0 + 4.0
    truck = Actor("works", TYPE_VEHICLE, np.array([x, EGO_Y, 1.5]), 8.0, 2.5, 3.0, 0.0,
                  np.zeros(3), np.zeros(3), color_bgr=(200, 200, 200), beacon=True)  # fmt: skip
    roof, _ = project_to_image(rig[0], pose(), np.array([[x, EGO_Y, 3.25]]))
    amber = {}
    for beacon in (False, True):
        scene = frame([dataclasses.replace(truck, beacon=beacon)])
        img, scale = to_cnn(render_frame(scene, road, rig, "Day", "sunny")["FRONT"])
        amber[beacon] = _amberness(window(img, roof[0] * scale, 2).reshape(-1, 3))
    assert amber[True] > amber[False] + 80, amber


@pytest.mark.parametrize("distance_m", [20.0, 50.0, 80.0])
def test_a_light_turning_yellow_shows_where_its_head_is_drawn(distance_m):
    # The light cue: the head the Waymo car sees turn, over the range it turns at (20-80 m).
    rig, road = camera_rig(480, "FRONT"), straight_road()
    head = np.array([1.5 + distance_m, EGO_Y, 5.5])
    uv, _ = project_to_image(rig[0], pose(), head[None])
    px = {}
    for state in (LIGHT_GREEN, LIGHT_YELLOW):
        light = TrafficLight(head, math.pi, state)
        img, scale = to_cnn(render_frame(frame(lights=[light]), road, rig, "Day", "sunny")["FRONT"])
        half = max(2, int(round(1.2 * rig[0].f_u * scale / distance_m)))
        px[state] = window(img, uv[0] * scale, half).reshape(-1, 3)  # B, G, R

    def yellowness(p: np.ndarray) -> float:
        return float((np.minimum(p[:, 1], p[:, 2]) - p[:, 0]).max())  # min(G, R) - B

    assert yellowness(px[LIGHT_YELLOW]) > 100, yellowness(px[LIGHT_YELLOW])
    assert yellowness(px[LIGHT_GREEN]) < 60, yellowness(px[LIGHT_GREEN])


@pytest.mark.parametrize("distance_m", [90.0, 140.0])
def test_a_stopped_queue_beyond_label_range_is_drawn_in_the_front_preview(distance_m):
    # The far-queue cue: cars the labels (75 m) do not reach still show in the image.
    rig, road = camera_rig(480, "FRONT"), straight_road()
    x = 1.5 + distance_m + 2.3
    queue = [car(x, id="a", brake_light=True), car(x + 6.5, id="b", brake_light=True)]
    uv, _ = project_to_image(rig[0], pose(), np.array([[x - 2.3, EGO_Y, 0.75]]))
    img = {}
    for actors in ((), queue):
        jpeg = render_frame(frame(actors), road, rig, "Day", "sunny")["FRONT"]
        img[bool(actors)], scale = to_cnn(jpeg)
    diff = np.abs(img[True].astype(float) - img[False].astype(float)).sum(axis=2)
    near = window(diff[..., None], uv[0] * scale, 3)
    assert near.max() > 60, near.max()
    # Only there: the rest of the image is the same road.
    u, v = np.round(uv[0] * scale).astype(int)
    away = diff.copy()
    away[max(v - 8, 0) : v + 9, max(u - 8, 0) : u + 9] = 0
    assert away.max() < 30, away.max()
