"""The proto subset: not stale, parses richer (real-like) Frames, matches waymo-format.md."""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2, unknown_fields
from google.protobuf.descriptor import FieldDescriptor
from grpc_tools import protoc

from feature_store.schema import CAMERAS, SIGNAL_STATES
from pipelines.waymo.protos import drivecast_waymo_pb2 as pb

PROTOS = Path(pb.__file__).parent
PROTO_NAME = "drivecast_waymo.proto"


def _protoc(include: Path, proto_name: str, out: Path) -> None:
    status = protoc.main(
        ["protoc", f"-I{include}", f"--python_out={out}", f"--pyi_out={out}", proto_name]
    )
    assert status == 0, f"protoc failed on {proto_name}"


def test_generated_module_is_not_stale(tmp_path):
    _protoc(PROTOS, str(PROTOS / PROTO_NAME), tmp_path)
    for suffix in (".py", ".pyi"):
        name = "drivecast_waymo_pb2" + suffix
        assert (tmp_path / name).read_bytes() == (PROTOS / name).read_bytes(), (
            f"{name} is stale: regenerate it from {PROTO_NAME} with grpc_tools.protoc"
        )


# A richer schema, shaped like Waymo's own: the fields our subset declares, plus fields it
# leaves out (lasers, no_label_zones, laser_calibrations, more Label fields), some of them
# packed repeated scalars, and our repeated doubles written packed.
RICH_PROTO = """
syntax = "proto2";
package drivecast.test.rich;
message Transform { repeated double transform = 1 [packed = true]; }
message Box {
  optional double center_x = 1; optional double center_y = 2; optional double center_z = 3;
  optional double width = 4; optional double length = 5; optional double height = 6;
  optional double heading = 7;
}
message Association { optional string laser_object_id = 1; }
message Label {
  optional Box box = 1;
  optional int32 type = 3;
  optional string id = 4;
  optional int32 detection_difficulty_level = 5;
  optional int32 num_lidar_points_in_box = 7;
  optional Association association = 8;
  repeated int32 extra_ids = 20 [packed = true];
}
message RangeImage {
  optional bytes range_image_compressed = 2;
  repeated float values = 9 [packed = true];
}
message Laser { optional int32 name = 1; optional RangeImage ri_return1 = 2; }
message LaserCalibration {
  optional int32 name = 1;
  repeated double beam_inclinations = 2 [packed = true];
  optional Transform extrinsic = 3;
}
message CameraCalibration {
  optional int32 name = 1;
  repeated double intrinsic = 2 [packed = true];
  optional Transform extrinsic = 3;
  optional int32 width = 4;
  optional int32 height = 5;
}
message Stats {
  optional string time_of_day = 2; optional string location = 3; optional string weather = 4;
}
message Context {
  optional string name = 1;
  repeated CameraCalibration camera_calibrations = 2;
  repeated LaserCalibration laser_calibrations = 3;
  optional Stats stats = 4;
}
message CameraImage {
  optional int32 name = 1;
  optional bytes image = 2;
  optional Transform pose = 3;
  optional double pose_timestamp = 5;
  optional bytes camera_segmentation_label = 10;
}
message Polygon { repeated double x = 1 [packed = true]; repeated double y = 2 [packed = true]; }
message Frame {
  optional Context context = 1;
  optional int64 timestamp_micros = 2;
  optional Transform pose = 3;
  repeated CameraImage images = 4;
  repeated Laser lasers = 5;
  repeated Label laser_labels = 6;
  repeated Polygon no_label_zones = 7;
  optional Transform map_pose_offset = 11;
}
"""


@pytest.fixture(scope="module")
def rich(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rich")
    (tmp / "rich_waymo.proto").write_text(textwrap.dedent(RICH_PROTO))
    _protoc(tmp, str(tmp / "rich_waymo.proto"), tmp)
    spec = importlib.util.spec_from_file_location("rich_waymo_pb2", tmp / "rich_waymo_pb2.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("rich_waymo_pb2", module)
    spec.loader.exec_module(module)
    return module


def test_subset_parses_a_richer_frame(rich):
    pose = [1.0, 0, 0, 5.5, 0, 1, 0, -2.25, 0, 0, 1, 0.75, 0, 0, 0, 1]
    src = rich.Frame(timestamp_micros=1_557_855_899_375_000)
    src.pose.transform.extend(pose)
    src.context.name = "1024360143612057520_3580_000_3600_000"
    cal = src.context.camera_calibrations.add(name=1, width=1920, height=1280)
    cal.intrinsic.extend([2055.0, 2055.0, 960.0, 640.0, 0.01, -0.02, 0, 0, 0])
    cal.extrinsic.transform.extend(pose)
    src.context.laser_calibrations.add(name=1, beam_inclinations=[-0.3, -0.1, 0.2])
    src.context.stats.time_of_day = "Day"
    src.context.stats.location = "location_phx"
    src.images.add(name=1, image=b"\xff\xd8jpeg", pose_timestamp=1557855899.37, pose=src.pose)
    src.images[0].camera_segmentation_label = b"seg"
    src.lasers.add(name=1).ri_return1.values.extend([0.5] * 64)
    src.lasers[0].ri_return1.range_image_compressed = b"zlib" * 10
    label = src.laser_labels.add(type=2, id="ped-1", detection_difficulty_level=1)
    label.num_lidar_points_in_box = 42
    label.box.center_x, label.box.heading = 12.5, -0.5
    label.association.laser_object_id = "x"
    label.extra_ids.extend([7, 8, 9])
    src.no_label_zones.add(x=[1.0, 2.0], y=[3.0, 4.0])
    src.map_pose_offset.transform.extend(pose)

    ours = pb.Frame.FromString(src.SerializeToString())

    assert ours.context.name == src.context.name
    assert ours.timestamp_micros == src.timestamp_micros
    assert list(ours.pose.transform) == pose
    (ours_cal,) = ours.context.camera_calibrations
    assert (ours_cal.name, ours_cal.width, ours_cal.height) == (pb.CameraName.FRONT, 1920, 1280)
    assert list(ours_cal.intrinsic) == list(cal.intrinsic)
    assert list(ours_cal.extrinsic.transform) == pose
    assert (ours.context.stats.time_of_day, ours.context.stats.location) == ("Day", "location_phx")
    (image,) = ours.images
    assert (image.name, image.image, image.pose_timestamp) == (1, b"\xff\xd8jpeg", 1557855899.37)
    (ours_label,) = ours.laser_labels
    assert ours_label.type == pb.Label.TYPE_PEDESTRIAN and ours_label.id == "ped-1"
    assert ours_label.detection_difficulty_level == pb.Label.LEVEL_1
    assert ours_label.num_lidar_points_in_box == 42
    assert (ours_label.box.center_x, ours_label.box.heading) == (12.5, -0.5)

    # The fields the subset does not declare are kept aside as unknown, not misread.
    def unknown(message):
        return sorted({f.field_number for f in unknown_fields.UnknownFieldSet(message)})

    assert unknown(ours) == [5, 7, 11]
    assert unknown(ours.context) == [3]
    assert unknown(ours_label) == [8, 20]
    assert unknown(image) == [10]
    ours.DiscardUnknownFields()
    expected = pb.Frame(timestamp_micros=src.timestamp_micros)
    expected.context.name = src.context.name
    expected.pose.transform.extend(pose)
    exp_cal = expected.context.camera_calibrations.add(name=1, width=1920, height=1280)
    exp_cal.intrinsic.extend(cal.intrinsic)
    exp_cal.extrinsic.transform.extend(pose)
    expected.context.stats.time_of_day = "Day"
    expected.context.stats.location = "location_phx"
    expected.images.add(name=1, image=b"\xff\xd8jpeg", pose_timestamp=1557855899.37)
    expected.images[0].pose.transform.extend(pose)
    exp_label = expected.laser_labels.add(type=2, id="ped-1", detection_difficulty_level=1)
    exp_label.num_lidar_points_in_box = 42
    exp_label.box.center_x, exp_label.box.heading = 12.5, -0.5
    assert ours == expected


# waymo-format.md's table, transcribed: message -> field -> (number, type, repeated).
# Fields the table marks as present in the real schema but that the subset leaves out (Frame
# lasers [5], Context laser_calibrations [3]) are listed in OMITTED.
_D, _F, _I32, _I64 = "double", "float", "int32", "int64"
_S, _B, _E, _M = "string", "bytes", "enum", "message"
FORMAT: dict[str, dict[str, tuple[int, str, bool]]] = {
    "Frame": {
        "context": (1, _M, False),
        "timestamp_micros": (2, _I64, False),
        "pose": (3, _M, False),
        "images": (4, _M, True),
        "lasers": (5, _M, True),
        "laser_labels": (6, _M, True),
        "camera_labels": (8, _M, True),
        "projected_lidar_labels": (9, _M, True),
    },
    "Context": {
        "name": (1, _S, False),
        "camera_calibrations": (2, _M, True),
        "laser_calibrations": (3, _M, True),
        "stats": (4, _M, False),
    },
    "Context.Stats": {
        "laser_object_counts": (1, _M, True),
        "time_of_day": (2, _S, False),
        "location": (3, _S, False),
        "weather": (4, _S, False),
        "camera_object_counts": (5, _M, True),
    },
    "Context.Stats.ObjectCount": {"type": (1, _E, False), "count": (2, _I32, False)},
    "CameraCalibration": {
        "name": (1, _E, False),
        "intrinsic": (2, _D, True),
        "extrinsic": (3, _M, False),
        "width": (4, _I32, False),
        "height": (5, _I32, False),
        "rolling_shutter_direction": (6, _E, False),
    },
    "Transform": {"transform": (1, _D, True)},
    "CameraImage": {
        "name": (1, _E, False),
        "image": (2, _B, False),
        "pose": (3, _M, False),
        "velocity": (4, _M, False),
        "pose_timestamp": (5, _D, False),
        "shutter": (6, _D, False),
        "camera_trigger_time": (7, _D, False),
        "camera_readout_done_time": (8, _D, False),
    },
    "Velocity": {
        "v_x": (1, _F, False),
        "v_y": (2, _F, False),
        "v_z": (3, _F, False),
        "w_x": (4, _D, False),
        "w_y": (5, _D, False),
        "w_z": (6, _D, False),
    },
    "CameraLabels": {"name": (1, _E, False), "labels": (2, _M, True)},
    "Label": {
        "box": (1, _M, False),
        "metadata": (2, _M, False),
        "type": (3, _E, False),
        "id": (4, _S, False),
        "detection_difficulty_level": (5, _E, False),
        "tracking_difficulty_level": (6, _E, False),
        "num_lidar_points_in_box": (7, _I32, False),
        "num_top_lidar_points_in_box": (13, _I32, False),
        "most_visible_camera_name": (11, _S, False),
        "camera_synced_box": (12, _M, False),
    },
    "Label.Box": {
        name: (i, _D, False)
        for i, name in enumerate(
            ["center_x", "center_y", "center_z", "width", "length", "height", "heading"], 1
        )
    },
    "Label.Metadata": {
        name: (i, _D, False)
        for i, name in enumerate(
            ["speed_x", "speed_y", "accel_x", "accel_y", "speed_z", "accel_z"], 1
        )
    },
    # The Motion dataset's map and signals (waymo-format.md's WOMD table): of MapFeature's
    # oneof only the lane is declared.
    "MapPoint": {"x": (1, _D, False), "y": (2, _D, False), "z": (3, _D, False)},
    "LaneCenter": {
        "speed_limit_mph": (1, _D, False),
        "type": (2, _E, False),
        "interpolating": (3, "bool", False),
        "polyline": (8, _M, True),
        "entry_lanes": (9, _I64, True),
        "exit_lanes": (10, _I64, True),
    },
    "MapFeature": {"id": (1, _I64, False), "lane": (3, _M, False)},
    "DynamicMapState": {"lane_states": (1, _M, True)},
    "TrafficSignalLaneState": {
        "lane": (1, _I64, False),
        "state": (2, _E, False),
        "stop_point": (3, _M, False),
    },
}
OMITTED = {("Frame", "lasers"), ("Context", "laser_calibrations")}
ENUMS = {
    "CameraName.Name": {
        "UNKNOWN": 0,
        "FRONT": 1,
        "FRONT_LEFT": 2,
        "FRONT_RIGHT": 3,
        "SIDE_LEFT": 4,
        "SIDE_RIGHT": 5,
    },
    "Label.Type": {
        "TYPE_UNKNOWN": 0,
        "TYPE_VEHICLE": 1,
        "TYPE_PEDESTRIAN": 2,
        "TYPE_SIGN": 3,
        "TYPE_CYCLIST": 4,
    },
    "Label.DifficultyLevel": {"UNKNOWN": 0, "LEVEL_1": 1, "LEVEL_2": 2},
}
_TYPE_NAMES = {
    FieldDescriptor.TYPE_DOUBLE: _D,
    FieldDescriptor.TYPE_FLOAT: _F,
    FieldDescriptor.TYPE_INT32: _I32,
    FieldDescriptor.TYPE_INT64: _I64,
    FieldDescriptor.TYPE_STRING: _S,
    FieldDescriptor.TYPE_BYTES: _B,
    FieldDescriptor.TYPE_ENUM: _E,
    FieldDescriptor.TYPE_MESSAGE: _M,
    FieldDescriptor.TYPE_BOOL: "bool",
}
_PACKAGE = pb.DESCRIPTOR.package + "."


def _message(name: str):
    return pb.DESCRIPTOR.pool.FindMessageTypeByName(_PACKAGE + name)


@pytest.mark.parametrize("message_name", sorted(FORMAT))
def test_fields_match_the_format_table(message_name):
    descriptor = _message(message_name)
    declared = {f.name: (f.number, _TYPE_NAMES[f.type], f.is_repeated) for f in descriptor.fields}
    expected = {
        name: spec
        for name, spec in FORMAT[message_name].items()
        if (message_name, name) not in OMITTED
    }
    assert declared == expected


def test_format_table_spot_checks():
    # The easy-to-get-wrong ones, stated outright.
    velocity = _message("Velocity").fields_by_name
    assert velocity["v_x"].type == FieldDescriptor.TYPE_FLOAT
    assert velocity["w_x"].type == FieldDescriptor.TYPE_DOUBLE
    assert _message("Frame").fields_by_name["timestamp_micros"].type == FieldDescriptor.TYPE_INT64
    assert all(f.type == FieldDescriptor.TYPE_DOUBLE for f in _message("Label.Box").fields)
    assert _message("Label").fields_by_name["num_top_lidar_points_in_box"].number == 13


def test_message_and_enum_references():
    frame = _message("Frame").fields_by_name
    assert frame["images"].message_type.name == "CameraImage"
    assert frame["pose"].message_type.name == "Transform"
    assert frame["camera_labels"].message_type.name == "CameraLabels"
    label = _message("Label").fields_by_name
    assert label["type"].enum_type.full_name == _PACKAGE + "Label.Type"
    assert label["camera_synced_box"].message_type.full_name == _PACKAGE + "Label.Box"
    count = _message("Context.Stats.ObjectCount").fields_by_name
    assert count["type"].enum_type.full_name == _PACKAGE + "Label.Type"
    for message_name, field_name in [("CameraImage", "name"), ("CameraCalibration", "name")]:
        field = _message(message_name).fields_by_name[field_name]
        assert field.enum_type.full_name == _PACKAGE + "CameraName.Name"


def test_the_stores_signal_states_are_the_protos():
    """The signals table's state names (schema.SIGNAL_STATES) are the enum's, by code."""
    enum = pb.TrafficSignalLaneState.State.DESCRIPTOR
    assert SIGNAL_STATES == tuple(v.name.removeprefix("LANE_STATE_") for v in enum.values)
    assert [v.number for v in enum.values] == list(range(len(SIGNAL_STATES)))
    assert SIGNAL_STATES[4] == "STOP" and SIGNAL_STATES[6] == "GO"  # waymo-format.md


def test_the_stores_camera_names_are_the_protos():
    """feature_store imports no pipeline, so it types the names once: they must be the enum's."""
    assert CAMERAS == tuple(v.name for v in pb.CameraName.Name.DESCRIPTOR.values[1:])
    assert pb.CameraName.Name.DESCRIPTOR.values[0].name == "UNKNOWN"


@pytest.mark.parametrize("enum_name", sorted(ENUMS))
def test_enum_values_match(enum_name):
    enum = pb.DESCRIPTOR.pool.FindEnumTypeByName(_PACKAGE + enum_name)
    assert {v.name: v.number for v in enum.values} == ENUMS[enum_name]


def test_package_is_our_own():
    assert pb.DESCRIPTOR.package == "drivecast.waymo.v1"
    file_proto = descriptor_pb2.FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(file_proto)
    assert file_proto.syntax in ("", "proto2")  # protoc leaves it empty for proto2
