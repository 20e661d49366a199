"""The Frame of drivecast's proto subset plus Waymo's lidar messages, to check records against.

drivecast's ``.proto`` subset leaves out ``Frame.lasers`` (field 5), so its parser skips any
bytes there; Waymo's own schema does not: ``Laser`` is ``name`` [1] (LaserName), ``ri_return1``
[2] and ``ri_return2`` [3] (RangeImage), and ``RangeImage`` holds ``range_image_compressed``
[2], ``camera_projection_compressed`` [3] and ``range_image_pose_compressed`` [4] as bytes
(docs/waymo-format.md). ``waymo_frame_class()`` builds that wider Frame at run time (no
generated module, no TensorFlow), for the benchmarks and the tests that must know a synthetic
record is one Waymo's reader accepts, and ``laser_field`` writes such a field.
"""

from __future__ import annotations

import functools

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from pipelines.waymo.protos import drivecast_waymo_pb2

LASERS_FIELD = 5  # Frame.lasers
LASER_NAMES = (1, 2, 3, 4, 5)  # LaserName: TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR
_BYTES = descriptor_pb2.FieldDescriptorProto.TYPE_BYTES
_MESSAGE = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
_ENUM = descriptor_pb2.FieldDescriptorProto.TYPE_ENUM
_OPTIONAL = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
_REPEATED = descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED


@functools.cache
def waymo_frame_class() -> type:
    """A Frame message class: drivecast's subset with ``lasers`` (Laser, RangeImage) added."""
    file = descriptor_pb2.FileDescriptorProto()
    drivecast_waymo_pb2.DESCRIPTOR.CopyToProto(file)
    package = file.package
    file.name = "drivecast_waymo_with_lidar.proto"
    file.package = package + ".lidar"

    def qualified(name: str) -> str:
        return f".{file.package}.{name}"

    # The copied messages refer to each other by their old package: point them at the new one.
    for message in file.message_type:
        _repackage(message, f".{package}.", f".{file.package}.")

    laser_name = file.enum_type.add(name="LaserName")
    for number, name in enumerate(("UNKNOWN", "TOP", "FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR")):
        laser_name.value.add(name=f"LASER_{name}", number=number)
    range_image = file.message_type.add(name="RangeImage")
    for name, number in (
        ("range_image_compressed", 2),
        ("camera_projection_compressed", 3),
        ("range_image_pose_compressed", 4),
    ):
        range_image.field.add(name=name, number=number, type=_BYTES, label=_OPTIONAL)
    laser = file.message_type.add(name="Laser")
    laser.field.add(
        name="name", number=1, type=_ENUM, label=_OPTIONAL, type_name=qualified("LaserName")
    )
    for name, number in (("ri_return1", 2), ("ri_return2", 3)):
        laser.field.add(
            name=name,
            number=number,
            type=_MESSAGE,
            label=_OPTIONAL,
            type_name=qualified("RangeImage"),
        )
    frame = next(m for m in file.message_type if m.name == "Frame")
    frame.field.add(
        name="lasers",
        number=LASERS_FIELD,
        type=_MESSAGE,
        label=_REPEATED,
        type_name=qualified("Laser"),
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(file.package + ".Frame"))


def _repackage(message: descriptor_pb2.DescriptorProto, old: str, new: str) -> None:
    for field in message.field:
        if field.type_name.startswith(old):
            field.type_name = new + field.type_name[len(old) :]
    for nested in message.nested_type:
        _repackage(nested, old, new)


def length_delimited(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field: its key, its length, ``payload``."""
    from pipelines.waymo.reader import encode_varint

    return encode_varint(number << 3 | 2) + encode_varint(len(payload)) + payload


def laser_field(name: int, range_image_compressed: bytes) -> bytes:
    """One serialized ``Frame.lasers`` field: a Laser whose ``ri_return1`` is a RangeImage
    holding ``range_image_compressed`` (zlib bytes in real data)."""
    range_image = length_delimited(2, range_image_compressed)
    laser = bytes([0x08, name]) + length_delimited(2, range_image)
    return length_delimited(LASERS_FIELD, laser)
