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
rotated into the vehicle frame; ``object_id`` is the track id. No lidar points, no images, no
context stats (time of day, weather, location are empty).

A state holding a NaN or infinite value in a kept field is left out like an invalid one and
named in ``SegmentRecords.rejected`` (keyed by the scenario's record index).
"""

from __future__ import annotations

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
from feature_store.schema import MAX_TIMESTAMP_MICROS
from pipelines.waymo.protos.drivecast_waymo_pb2 import Example, Frame, Scenario, Track
from pipelines.waymo.records import SegmentRecords, records_from_inputs
from pipelines.waymo.sources import SegmentSource
from pipelines.waymo.tfrecord import RecordError, iter_indexed_records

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
        with source.open() as stream:
            records = iter_indexed_records(
                stream, source.display, size=source.size, on_bad_data=lambda e: report(shifted(e))
            )
            for i, offset, data in records:
                index = base + i
                try:
                    return index, parse_scenario(
                        data, source.display, index, source.offset + offset
                    )
                except RecordError as e:
                    report(e)
                    return None
    except RecordError as e:
        report(shifted(e))
        return None
    return None


def _state_array(track: Track, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(n_steps, 9)`` of ``_STATE_FIELDS`` and ``(n_steps,)`` valid, of one track (missing
    states are invalid)."""
    values = np.zeros((n_steps, len(_STATE_FIELDS)))
    valid = np.zeros(n_steps, dtype=bool)
    for k, s in enumerate(track.states[:n_steps]):
        valid[k] = s.valid
        values[k] = (s.center_x, s.center_y, s.center_z, s.length, s.width, s.height,
                     s.heading, s.velocity_x, s.velocity_y)  # fmt: skip
    return values, valid


def scenario_to_records(segment: str, record_index: int, scenario: Scenario) -> SegmentRecords:
    """One scenario's SDC frames and other tracks' labels as ``SegmentRecords`` (see the
    module docstring)."""
    seconds = np.asarray(scenario.timestamps_seconds, dtype=float)
    n_steps = len(seconds)
    reasons: list[str] = []
    with np.errstate(invalid="ignore", over="ignore"):
        micros_f = np.round(seconds * 1e6)
    good_time = np.isfinite(micros_f) & (micros_f >= 0) & (micros_f < MAX_TIMESTAMP_MICROS)
    for k in np.flatnonzero(~good_time):
        reasons.append(f"timestamps_seconds[{k}] = {seconds[k]} is not a time in [0, 2**53) us")
    micros = np.where(good_time, micros_f, 0).astype(np.int64)

    def usable(t: int, values: np.ndarray, valid: np.ndarray) -> np.ndarray:
        ok = valid & good_time
        for k in np.flatnonzero(ok & ~np.isfinite(values).all(axis=1)):
            col = int(np.flatnonzero(~np.isfinite(values[k]))[0])
            reasons.append(
                f"non-finite value: tracks[{t}].states[{k}].{_STATE_FIELDS[col]} = {values[k, col]}"
            )
            ok[k] = False
        return ok

    sdc = scenario.sdc_track_index
    ego, ego_valid = _state_array(scenario.tracks[sdc], n_steps)
    ego_ok = usable(sdc, ego, ego_valid)
    steps = np.flatnonzero(ego_ok)
    steps = steps[np.argsort(micros[steps], kind="stable")]
    frame_of_step = np.full(n_steps, -1, dtype=np.int64)
    frame_of_step[steps] = np.arange(len(steps))
    ts = micros[steps]
    zeros = np.zeros(len(steps))
    pose = pose_from_yaw(ego[steps, 6], np.stack([ego[steps, 0], ego[steps, 1], ego[steps, 2]], 1))
    velocity = np.stack([ego[steps, 7], ego[steps, 8], zeros], axis=1)

    frames_l, ids_l, types_l, centre_l, size_l, heading_l, speed_l, accel_l = ([] for _ in range(8))
    for t, track in enumerate(scenario.tracks):
        if t == sdc:
            continue
        values, valid = _state_array(track, n_steps)
        ok = usable(t, values, valid)
        own = np.flatnonzero(ok)  # this track's own measurements, for its accelerations
        own = own[np.argsort(micros[own], kind="stable")]
        if not len(own):
            continue
        v_global = np.stack([values[own, 7], values[own, 8], np.zeros(len(own))], axis=1)
        a_global = kin.acceleration_from_velocity(micros[own], v_global)
        seen = ok[own] & (frame_of_step[own] >= 0)  # states at a frame of the car
        if not seen.any():
            continue
        at, fr = own[seen], frame_of_step[own[seen]]
        p = pose[fr]
        centre = np.stack([values[at, 0], values[at, 1], values[at, 2]], axis=1)
        frames_l.append(fr)
        ids_l.append(np.full(len(at), str(track.id), dtype=object))
        types_l.append(np.full(len(at), TYPE_MAP.get(track.object_type, 0), dtype=np.int64))
        centre_l.append(global_to_vehicle_point(p, centre))
        size_l.append(values[at, 3:6])
        heading_l.append(wrap_angle(values[at, 6] - ego[steps[fr], 6]))
        speed_l.append(global_to_vehicle_direction(p, v_global[seen]))
        accel_l.append(global_to_vehicle_direction(p, a_global[seen]))

    def cat(parts: list, shape: tuple, dtype=float) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(shape, dtype=dtype)

    label_frame = cat(frames_l, (0,), np.int64)
    order = np.argsort(label_frame, kind="stable")  # labels grouped by frame, as v1's
    inputs = SegmentInputs(
        timestamp_micros=ts,
        pose=pose,
        velocity_global=velocity,
        label_frame=label_frame[order],
        label_id=cat(ids_l, (0,), object)[order],
        label_type=cat(types_l, (0,), np.int64)[order],
        box_center=cat(centre_l, (0, 3))[order],
        box_size=cat(size_l, (0, 3))[order],
        box_heading=cat(heading_l, (0,))[order],
        label_speed=cat(speed_l, (0, 3))[order],
        label_accel=cat(accel_l, (0, 3))[order],
        yaw_rate=np.full(len(ts), np.nan),
    )
    context = {"time_of_day": "", "weather": "", "location": ""}
    records = records_from_inputs(
        segment,
        np.full(len(ts), record_index, dtype=np.int64),
        inputs,
        np.zeros(len(inputs.label_id), dtype=np.int32),
        context,
        np.zeros(len(ts), dtype=np.int32),
    )
    if reasons:
        more = f" (and {len(reasons) - 1} more such states)" if len(reasons) > 1 else ""
        records.rejected[record_index] = f"{reasons[0]}: the state is left out{more}"
    return records
