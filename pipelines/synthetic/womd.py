"""The synthetic world's drives as Waymo Motion dataset ``Scenario`` records.

``drivecast synth --format womd`` writes the same segments as the perception layout (the same
seeds, the same drive, the same noisy labels and truth sidecars), each as one ``Scenario``:

- ``scenario_id`` is the segment's context name; ``timestamps_seconds`` its frames'
  ``timestamp_micros`` / 1e6 (exact to the microsecond);
- the car is the track at ``sdc_track_index`` (0), one valid state per frame: its centre is
  the origin of the perception vehicle frame (``Frame.pose``), so that both layouts carry the
  same vehicle frame (a real WOMD car's centre is its box centre), its heading the pose's
  yaw, its velocity the FRONT camera's (global);
- every labelled object is a track (ids 1, 2, ... in order of first appearance), valid where
  it was labelled: its box and its metadata speed taken into the global frame; the label's
  acceleration is not written (the layout has none); perception types map to WOMD's
  (``TYPE_TO_WOMD``: a sign is OTHER).

The map (``add_map``) holds the road's lanes over the part the car drives and ``MAP_AHEAD_M``
beyond: each lane of the car's direction cut at every junction's stop line and at its far side
(``signals.JUNCTION_WIDTH_M`` on), each piece a lane whose exit lane is the next piece, and one
lane per oncoming lane, all polylines of the lane centres every ``LANE_SAMPLE_M``. Each step's
``dynamic_map_states`` gives, for every junction within the map and every lane of the car's
direction, the state of that lane's light as the cameras see it (green GO, yellow CAUTION, red
STOP) on the piece crossing the junction, its stop point on the stop line at that lane's centre.

Images are never rendered for this layout (the labels' noise is drawn from its own generator,
so they are those of the perception files all the same).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from pipelines.synthetic.ego import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M
from pipelines.synthetic.roads import road_point
from pipelines.synthetic.scene import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, Segment
from pipelines.synthetic.signals import JUNCTION_WIDTH_M
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb

SDC_TRACK_INDEX = 0
CURRENT_TIME_INDEX = 10  # WOMD: 1 s of history (11 states) before the current one
# perception Label.Type -> WOMD Track.ObjectType
TYPE_TO_WOMD = {
    wpb.Label.TYPE_UNKNOWN: wpb.Track.TYPE_UNSET,
    wpb.Label.TYPE_VEHICLE: wpb.Track.TYPE_VEHICLE,
    wpb.Label.TYPE_PEDESTRIAN: wpb.Track.TYPE_PEDESTRIAN,
    wpb.Label.TYPE_SIGN: wpb.Track.TYPE_OTHER,
    wpb.Label.TYPE_CYCLIST: wpb.Track.TYPE_CYCLIST,
}


def _front_velocity(frame: wpb.Frame) -> wpb.Velocity:
    for image in frame.images:
        if image.name == wpb.CameraName.FRONT and image.HasField("velocity"):
            return image.velocity
    return next((i.velocity for i in frame.images if i.HasField("velocity")), wpb.Velocity())


def scenario_from_frames(frames: Iterable[wpb.Frame]) -> wpb.Scenario:
    """One segment's perception ``Frame``s (in time order) as one ``Scenario``."""
    frames = list(frames)
    n = len(frames)
    scenario = wpb.Scenario(
        scenario_id=frames[0].context.name if frames else "",
        timestamps_seconds=[f.timestamp_micros / 1e6 for f in frames],
        sdc_track_index=SDC_TRACK_INDEX,
        current_time_index=min(CURRENT_TIME_INDEX, max(n - 1, 0)),
    )
    sdc = scenario.tracks.add(id=0, object_type=wpb.Track.TYPE_VEHICLE)
    tracks: dict[str, wpb.Track] = {}
    for k, frame in enumerate(frames):
        pose = np.array(frame.pose.transform, dtype=float).reshape(4, 4)
        rot, origin = pose[:3, :3], pose[:3, 3]
        yaw = math.atan2(pose[1, 0], pose[0, 0])
        v = _front_velocity(frame)
        sdc.states.add(
            center_x=origin[0], center_y=origin[1], center_z=origin[2],
            length=EGO_LENGTH_M, width=EGO_WIDTH_M, height=EGO_HEIGHT_M,
            heading=yaw, velocity_x=v.v_x, velocity_y=v.v_y, valid=True,
        )  # fmt: skip
        for label in frame.laser_labels:
            track = tracks.get(label.id)
            if track is None:
                track = tracks[label.id] = scenario.tracks.add(
                    id=len(tracks) + 1, object_type=TYPE_TO_WOMD.get(label.type, 0)
                )
                track.states.extend(wpb.ObjectState() for _ in range(n))
            b, m = label.box, label.metadata
            centre = rot @ np.array([b.center_x, b.center_y, b.center_z]) + origin
            speed = rot @ np.array([m.speed_x, m.speed_y, m.speed_z])
            heading = (b.heading + yaw + math.pi) % (2 * math.pi) - math.pi
            track.states[k].CopyFrom(
                wpb.ObjectState(
                    center_x=centre[0], center_y=centre[1], center_z=centre[2],
                    length=b.length, width=b.width, height=b.height, heading=heading,
                    velocity_x=speed[0], velocity_y=speed[1], valid=True,
                )
            )  # fmt: skip
    return scenario


def shard_name(split: str, index: int, count: int) -> str:
    """A motion shard's file name, as in the release: ``training.tfrecord-00000-of-00002``."""
    return f"{split}.tfrecord-{index:05d}-of-{count:05d}"


def no_images(_frame, _road, rig, _time_of_day, _weather) -> dict[str, bytes]:
    """A renderer that draws nothing (the motion layout has no images)."""
    return {c.name: b"" for c in rig}


LANE_SAMPLE_M = 2.0
MAP_BEHIND_M = 50.0  # the map starts this far behind the car's first position
MAP_AHEAD_M = 200.0  # and ends this far beyond its last (past the 150 m a signal is sought)
_LIGHT_STATE = {
    LIGHT_GREEN: wpb.TrafficSignalLaneState.LANE_STATE_GO,
    LIGHT_YELLOW: wpb.TrafficSignalLaneState.LANE_STATE_CAUTION,
    LIGHT_RED: wpb.TrafficSignalLaneState.LANE_STATE_STOP,
}


def _lane_id(direction: int, lane: int, piece: int) -> int:
    """A map feature id that says what the lane is (1: the car's direction, 2: oncoming)."""
    return direction * 100_000 + lane * 1_000 + piece


def _polyline(segment: Segment, s_from: float, s_to: float, d: float) -> list[wpb.MapPoint]:
    n = max(2, int(math.ceil(abs(s_to - s_from) / LANE_SAMPLE_M)) + 1)
    xy, _ = road_point(segment.road, np.linspace(s_from, s_to, n), np.full(n, d))
    return [wpb.MapPoint(x=x, y=y, z=0.0) for x, y in xy]


def add_map(scenario: wpb.Scenario, segment: Segment) -> None:
    """Add ``segment``'s lanes and its lights' states to ``scenario`` (module docstring): one
    ``dynamic_map_states`` per timestamp, in the order of ``segment.frames``."""
    road = segment.road
    centre = np.array([f.ego_pose[:2, 3] for f in segment.frames]).reshape(-1, 2)
    if not len(centre):
        return
    # The car's first and last arc length along the road: its nearest centreline samples.
    nearest = [int(np.argmin(np.hypot(*(road.xy - p).T))) for p in (centre[0], centre[-1])]
    s_lo = max(float(road.s_m[0]), float(road.s_m[nearest[0]]) - MAP_BEHIND_M)
    s_hi = min(float(road.s_m[-1]), float(road.s_m[nearest[1]]) + MAP_AHEAD_M)
    junctions = [
        (i, g) for i, g in enumerate(segment.signals) if s_lo < g.stop_s_m < s_hi - JUNCTION_WIDTH_M
    ]
    cuts = sorted({s_lo, s_hi, *(g.stop_s_m for _, g in junctions),
                   *(g.stop_s_m + JUNCTION_WIDTH_M for _, g in junctions)})  # fmt: skip
    crossing = {}  # junction -> the piece that crosses it
    for i, g in junctions:
        crossing[i] = cuts.index(g.stop_s_m)
    for lane in range(road.n_lanes):
        d = road.lateral_offset_m(lane)
        for piece, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            exits = [_lane_id(1, lane, piece + 1)] if piece + 2 < len(cuts) else []
            scenario.map_features.add(
                id=_lane_id(1, lane, piece),
                lane=wpb.LaneCenter(
                    type=wpb.LaneCenter.TYPE_SURFACE_STREET,
                    polyline=_polyline(segment, a, b, d),
                    exit_lanes=exits,
                ),
            )
    for lane in range(road.n_oncoming_lanes):  # driven from the far end: reversed
        d = (lane + 0.5) * road.lane_width_m
        scenario.map_features.add(
            id=_lane_id(2, lane, 0),
            lane=wpb.LaneCenter(
                type=wpb.LaneCenter.TYPE_SURFACE_STREET, polyline=_polyline(segment, s_hi, s_lo, d)
            ),
        )
    stops = {}
    for i, g in junctions:
        for lane in range(road.n_lanes):
            xy, _ = road_point(
                road, np.float64(g.stop_s_m), np.float64(road.lateral_offset_m(lane))
            )
            stops[i, lane] = wpb.MapPoint(x=float(xy[0]), y=float(xy[1]), z=0.0)
    for frame in segment.frames:
        state = scenario.dynamic_map_states.add()
        for i, _ in junctions:
            for lane in range(road.n_lanes):
                light = frame.lights[i * road.n_lanes + lane]  # heads: per signal, per lane
                state.lane_states.add(
                    lane=_lane_id(1, lane, crossing[i]),
                    state=_LIGHT_STATE[light.state],
                    stop_point=stops[i, lane],
                )
