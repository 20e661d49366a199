"""Waymo Motion dataset (WOMD) ``Scenario`` records → the same arrays and rows as ``Frame``s.

One scenario is one segment (``segment`` = ``scenario_id``). Its frames are the states of the
autonomous car's own track (``sdc_track_index``), one per *valid* state, in time order:

- ``timestamp_micros`` = round(``timestamps_seconds`` × 1e6);
- the pose from the state's centre and heading (yaw; z = ``center_z``; roll and pitch 0);
- the car's velocity = (``velocity_x``, ``velocity_y``, 0), global frame; no yaw rate (the
  feature code then takes it from the poses, as for a v1 frame without one);
- accelerations are not read (the layout has none): feature_store's kinematics difference the
  velocities over the real time steps, and a step left out (an invalid state) is a time gap,
  so no difference is ever taken across it.

Every other track's valid state at a frame's step is a label of that frame, as a v1 laser
label: its box in the car's vehicle frame at that step, its type mapped to the perception
``Label.Type`` (``TYPE_MAP``), its speed from its velocity and its acceleration from the
differences of its own velocities over its valid states (the same kinematics function), both
rotated into the vehicle frame; ``object_id`` is the track id. No lidar points (the objects'
``num_lidar_points_in_box`` is NULL, never 0), no images, no context stats (time of day,
weather, location are empty).

Human drivers as well (``--followers all``): every vehicle track other than the SDC that can
give a training window (``follower_tracks``) is also a segment of its own,
``<scenario id>/<track id>`` (``scenario_segment``), read by the same ``scenario_to_records``
with that track as the ego: its states are the frames, every other track (the SDC among them)
its labels, and every feature (front car, kinematics, signal ahead) comes from the same
functions as for the SDC.

The traffic signals' lane states (``dynamic_map_states``, one per step) and the map's lanes
(their polylines and exit lanes) become ``SegmentRecords.signals``: the ``signals`` table and
the signal-ahead features (feature_store/signals.py). The map is read only when some signal
state is there to place on it.

A state holding a NaN or infinite value in a kept field (or a stop point holding one) is left
out like an invalid one and named in ``SegmentRecords.rejected`` (keyed by the scenario's
record index).
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Callable

import numpy as np
from google.protobuf.message import DecodeError

from feature_store import kinematics as kin
from feature_store.features import SegmentInputs
from feature_store.geometry import (
    global_to_vehicle_direction,
    global_to_vehicle_point,
    pose_from_yaw,
    wrap_angle,
)
from feature_store.recipes import RECIPES
from feature_store.schema import MAX_TIMESTAMP_MICROS
from feature_store.signals import LaneGraph, SignalInputs
from pipelines.waymo.protos.drivecast_waymo_pb2 import Example, Frame, Scenario, Track
from pipelines.waymo.records import SegmentRecords, records_from_inputs
from pipelines.waymo.sources import SegmentSource
from pipelines.waymo.tfrecord import BufferStream, RecordError, iter_indexed_records

# WOMD Track.ObjectType -> the perception Label.Type the store's ``type`` column holds.
TYPE_MAP = {
    Track.TYPE_UNSET: 0,  # TYPE_UNKNOWN
    Track.TYPE_VEHICLE: 1,  # TYPE_VEHICLE
    Track.TYPE_PEDESTRIAN: 2,  # TYPE_PEDESTRIAN
    Track.TYPE_CYCLIST: 4,  # TYPE_CYCLIST (3 in WOMD, 4 in perception)
    Track.TYPE_OTHER: 0,  # TYPE_UNKNOWN
}
TF_EXAMPLE_LAYOUT = (
    "the motion dataset's tf.Example layout (fixed-size tensors: state/past/x, ...), not "
    "Scenario records: convert it to the Scenario layout to read it"
)
_TF_EXAMPLE_PREFIXES = ("state/", "roadgraph_samples/", "traffic_light_state/", "scenario/")
# A follower track (``--followers all``) needs a run of at least this many valid states, one
# window of the longest recipe (past + future frames, 10 + 5): a window never spans a time gap
# (kinematics.run_start), so a track with no such run gives no dataset a single window, and its
# segment would be rows no recipe can use (a parked car seen for 1 s, a car passing by).
MIN_FOLLOWER_STEPS = max(r.past + r.future for r in RECIPES.values())
_STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
                 "velocity_x", "velocity_y")  # fmt: skip


def is_frame(data: bytes | memoryview) -> bool:
    """Whether a record is a perception ``Frame`` (a context name and a timestamp)."""
    try:
        frame = Frame.FromString(data)
    except DecodeError:
        return False
    return bool(frame.context.name) and frame.HasField("timestamp_micros")


def is_tf_example(data: bytes | memoryview) -> bool:
    """Whether a record is a ``tf.Example`` of the motion dataset's tensor layout."""
    try:
        example = Example.FromString(data)
    except DecodeError:
        return False
    return any(key.startswith(_TF_EXAMPLE_PREFIXES) for key in example.features.feature)


def is_scenario(data: bytes | memoryview) -> bool:
    """Whether a record is a ``Scenario`` (an id and timestamps), usable or not."""
    try:
        scenario = Scenario.FromString(data)
    except DecodeError:
        return False
    return bool(scenario.scenario_id) and bool(scenario.timestamps_seconds)


def scenario_problem(scenario: Scenario) -> str | None:
    """Why a parsed message is not a usable Scenario (None: it is one)."""
    if not scenario.scenario_id:
        return "no scenario_id"
    if not scenario.timestamps_seconds:
        return "no timestamps_seconds"
    if not 0 <= scenario.sdc_track_index < len(scenario.tracks):
        return (
            f"sdc_track_index {scenario.sdc_track_index} is not a track "
            f"(there are {len(scenario.tracks)})"
        )
    return None


def parse_scenario(
    data: bytes | memoryview, path: str, index: int, offset: int | None = None
) -> Scenario:
    """One record's bytes as a ``Scenario``; a non-fatal ``RecordError`` naming what the
    record is instead (a perception Frame, a tf.Example, neither) when it is not one."""
    try:
        scenario = Scenario.FromString(data)
        problem = scenario_problem(scenario)
    except DecodeError as e:
        problem = f"undecodable protobuf ({e})"
    if problem is None:
        return scenario
    if is_scenario(data):
        reason = f"a Scenario that cannot be read: {problem}"
    elif is_frame(data):
        reason = "a perception v1 Frame inside a motion dataset shard, not a Scenario"
    elif is_tf_example(data):
        reason = f"a tf.Example record: {TF_EXAMPLE_LAYOUT}"
    else:
        reason = f"neither a Frame nor a Scenario: {problem}"
    raise RecordError(path, index, reason, offset, fatal=False)


def read_scenario(
    source: SegmentSource, report: Callable[[RecordError], None]
) -> tuple[int, Scenario] | None:
    """The ``(record index in the shard, Scenario)`` of a one-record source, CRC-checked; what
    cannot be read goes to ``report``, named by the shard and the record's index in it."""
    base = source.scenario_record or 0

    def shifted(e: RecordError) -> RecordError:
        offset = None if e.offset is None else source.offset + e.offset
        return RecordError(source.display, base + e.index, e.reason, offset, e.fatal)

    try:
        # The record in one read, framed in memory: the same checks as over a stream.
        stream = BufferStream(source.read_all())
        records = iter_indexed_records(
            stream, source.display, size=source.size, on_bad_data=lambda e: report(shifted(e))
        )
        for i, offset, data in records:
            index = base + i
            try:
                return index, parse_scenario(data, source.display, index, source.offset + offset)
            except RecordError as e:
                report(e)
                return None
    except RecordError as e:
        report(shifted(e))
        return None
    return None


_STATE_GETTER = operator.attrgetter(*_STATE_FIELDS, "valid")


def _track_accelerations(micros: np.ndarray, track: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Accelerations ``(N, 3)`` of states sorted by track then time: each track's velocity
    differences over its own real time steps (kinematics), never across two tracks.

    All tracks are differenced as one series whose k-th track is shifted by k times the
    scenario's span plus a gap, so that each track starts a run (acceleration 0, as at its
    first state); one call instead of one per track. A span too long for int64 (timestamps
    years apart) takes one call per track."""
    if not len(micros):
        return np.zeros((0, 3))
    base = int(micros.min())
    spacing = int(micros.max()) - base + 10**6
    if spacing * (int(track.max()) + 1) < 2**62:
        return kin.acceleration_from_velocity(micros - base + track * spacing, v)
    starts = np.flatnonzero(np.diff(track, prepend=-1))
    parts = np.split(np.arange(len(track)), starts[1:])
    return np.concatenate([kin.acceleration_from_velocity(micros[i], v[i]) for i in parts])


def _state_arrays(tracks, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(n_tracks, n_steps, 9)`` of ``_STATE_FIELDS`` and ``(n_tracks, n_steps)`` valid, of all
    tracks (missing states are invalid, their values 0).

    One ``attrgetter`` tuple per state and one array of them all: a scenario holds thousands of
    states, and a numpy call per track or an assignment per state was most of its reading."""
    counts = [min(len(t.states), n_steps) for t in tracks]
    rows = [
        _STATE_GETTER(s)
        for t, c in zip(tracks, counts, strict=True)
        for s in (t.states if c == len(t.states) else t.states[:c])
    ]
    flat = np.array(rows, dtype=float).reshape(-1, len(_STATE_FIELDS) + 1)
    out = np.zeros((len(tracks), n_steps, len(_STATE_FIELDS) + 1))
    mask = np.arange(n_steps)[None, :] < np.array(counts, dtype=np.int64).reshape(-1, 1)
    out[mask] = flat
    return out[..., :-1], out[..., -1] != 0


def _usable_states(scenario: Scenario):
    """``(seconds, micros, good_time, values, ok, finite)`` of a scenario: its timestamps
    (``(S,)``; micros 0 where ``good_time`` is False: not a time in [0, 2**53) us), every
    track's ``_STATE_FIELDS`` (``(K, S, 9)``), whether each state is valid at a good time and
    whether its values are finite (``(K, S)`` each). A state is used when ``ok & finite``."""
    seconds = np.asarray(scenario.timestamps_seconds, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        micros_f = np.round(seconds * 1e6)
    good_time = np.isfinite(micros_f) & (micros_f >= 0) & (micros_f < MAX_TIMESTAMP_MICROS)
    micros = np.where(good_time, micros_f, 0).astype(np.int64)
    values, valid = _state_arrays(scenario.tracks, len(seconds))  # (K, S, 9), (K, S)
    return (
        seconds,
        micros,
        good_time,
        values,
        valid & good_time[None, :],
        np.isfinite(values).all(axis=2),
    )


def follower_tracks(scenario: Scenario) -> list[int]:
    """The indices (in ``tracks``) of the scenario's follower segments (``--followers all``):
    every vehicle track (TYPE_VEHICLE) but the SDC whose used states (valid, finite, at a good
    time: those that become its frames) hold a run without a time gap of at least
    ``MIN_FOLLOWER_STEPS``, in track order."""
    _, micros, _, _, ok, finite = _usable_states(scenario)
    ok &= finite
    out = []
    for k, track in enumerate(scenario.tracks):
        if k == scenario.sdc_track_index or track.object_type != Track.TYPE_VEHICLE:
            continue
        ts = np.sort(micros[ok[k]])
        if len(ts) >= MIN_FOLLOWER_STEPS and (
            np.bincount(kin.run_index(ts)).max() >= MIN_FOLLOWER_STEPS
        ):
            out.append(k)
    return out


def scenario_segment(scenario: Scenario, ego: int | None = None) -> str:
    """The segment a scenario gives with the track at index ``ego`` as the ego: the scenario id
    for the SDC (None), ``<scenario id>/<track id>`` for a follower."""
    if ego is None or ego == scenario.sdc_track_index:
        return scenario.scenario_id
    return f"{scenario.scenario_id}/{scenario.tracks[ego].id}"


def scenario_to_records(
    segment: str, record_index: int, scenario: Scenario, ego: int | None = None
) -> SegmentRecords:
    """One scenario's frames of the ego, the track at index ``ego`` (None: the SDC's,
    ``sdc_track_index``), and every other track's labels as ``SegmentRecords`` (see the module
    docstring)."""
    seconds, micros, good_time, values, ok, finite = _usable_states(scenario)
    n_steps = len(seconds)
    reasons: list[str] = []
    for k in np.flatnonzero(~good_time):
        reasons.append(f"timestamps_seconds[{k}] = {seconds[k]} is not a time in [0, 2**53) us")
    tracks = scenario.tracks
    ego = scenario.sdc_track_index if ego is None else ego
    if not 0 <= ego < len(tracks):
        raise ValueError(f"ego track index {ego} is not a track (there are {len(tracks)})")
    bad = np.argwhere(ok & ~finite)  # by track, then step; the ego's first
    for t, k in bad[np.argsort(bad[:, 0] != ego, kind="stable")]:
        col = int(np.flatnonzero(~np.isfinite(values[t, k]))[0])
        reasons.append(
            f"non-finite value: tracks[{t}].states[{k}].{_STATE_FIELDS[col]} = {values[t, k, col]}"
        )
    ok &= finite

    own = values[ego]
    steps = np.flatnonzero(ok[ego])
    steps = steps[np.argsort(micros[steps], kind="stable")]
    frame_of_step = np.full(n_steps, -1, dtype=np.int64)
    frame_of_step[steps] = np.arange(len(steps))
    ts = micros[steps]
    zeros = np.zeros(len(steps))
    pose = pose_from_yaw(own[steps, 6], np.stack([own[steps, 0], own[steps, 1], own[steps, 2]], 1))
    velocity = np.stack([own[steps, 7], own[steps, 8], zeros], axis=1)

    # Every other track's own measurements, by track then time: its accelerations are the
    # differences of its own velocities, never across another track or an invalid state.
    ok[ego] = False
    track, step = np.nonzero(ok)
    order = np.lexsort((micros[step], track))
    track, step = track[order], step[order]
    v_global = np.stack([values[track, step, 7], values[track, step, 8], np.zeros(len(step))], 1)
    a_global = _track_accelerations(micros[step], track, v_global)
    seen = frame_of_step[step] >= 0  # states at a frame of the car
    track, step, v_global, a_global = track[seen], step[seen], v_global[seen], a_global[seen]
    fr = frame_of_step[step]
    p = pose[fr]
    state = values[track, step]
    ids = np.array([str(t.id) for t in tracks], dtype=object)
    types = np.array([TYPE_MAP.get(t.object_type, 0) for t in tracks], dtype=np.int64)
    order = np.argsort(fr, kind="stable")  # labels grouped by frame, as v1's
    inputs = SegmentInputs(
        timestamp_micros=ts,
        pose=pose,
        velocity_global=velocity,
        label_frame=fr[order],
        label_id=ids[track][order] if len(track) else np.zeros(0, dtype=object),
        label_type=types[track][order] if len(track) else np.zeros(0, dtype=np.int64),
        box_center=global_to_vehicle_point(p, state[:, 0:3])[order].reshape(-1, 3),
        box_size=state[order, 3:6].reshape(-1, 3),
        box_heading=wrap_angle(state[:, 6] - own[steps[fr], 6])[order],
        label_speed=global_to_vehicle_direction(p, v_global)[order].reshape(-1, 3),
        label_accel=global_to_vehicle_direction(p, a_global)[order].reshape(-1, 3),
        yaw_rate=np.full(len(ts), np.nan),
    )
    signals = scenario_signals(scenario, micros, good_time, reasons)
    context = {"time_of_day": "", "weather": "", "location": ""}
    records = records_from_inputs(
        segment,
        np.full(len(ts), record_index, dtype=np.int64),
        inputs,
        None,  # no lidar: NULL points, never 0
        context,
        np.zeros(len(ts), dtype=np.int32),
    )
    records = dataclasses.replace(records, signals=signals)
    if reasons:
        more = f" (and {len(reasons) - 1} more such states)" if len(reasons) > 1 else ""
        records.rejected[record_index] = f"{reasons[0]}: the state is left out{more}"
    return records


_XY = operator.attrgetter("x", "y")


def lane_graph(scenario: Scenario) -> LaneGraph:
    """The scenario map's lanes: id, centre polyline (x, y) and exit lanes of each."""
    features = scenario.map_features
    lanes = [(f.id, f.lane) for f in features if f.WhichOneof("feature_data") == "lane"]
    return LaneGraph(
        ids=np.array([i for i, _ in lanes], dtype=np.int64),
        polylines=tuple(
            np.array([_XY(p) for p in lane.polyline], dtype=float).reshape(-1, 2)
            for _, lane in lanes
        ),
        exits=tuple(tuple(lane.exit_lanes) for _, lane in lanes),
    )


def scenario_signals(
    scenario: Scenario, micros: np.ndarray, good_time: np.ndarray, reasons: list[str]
) -> SignalInputs:
    """The scenario's signal lane states, one row per controlled lane per step (steps of a
    bad timestamp left out), and its lanes. The map is read only when some signal state is
    there to place on it (a scenario without signals has no stop point ahead whatever its
    lanes). A stop point with a non-finite coordinate is left out, its reason in ``reasons``."""
    rows = []
    for k, dms in enumerate(scenario.dynamic_map_states[: len(micros)]):
        if not good_time[k]:
            continue
        for j, ls in enumerate(dms.lane_states):
            p = ls.stop_point
            if not (math.isfinite(p.x) and math.isfinite(p.y) and math.isfinite(p.z)):
                reasons.append(
                    f"non-finite value: dynamic_map_states[{k}].lane_states[{j}].stop_point"
                )
                continue
            rows.append((int(micros[k]), ls.lane, int(ls.state), p.x, p.y, p.z))
    if not rows:
        empty = LaneGraph(np.zeros(0, dtype=np.int64), (), ())
        return SignalInputs(
            empty, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
            np.zeros((0, 3)),
        )  # fmt: skip
    ts, lane, state = (np.array([r[i] for r in rows], dtype=np.int64) for i in range(3))
    point = np.array([r[3:] for r in rows], dtype=float)
    return SignalInputs(lane_graph(scenario), ts, lane, state, point)
