"""Frame reading: good segments, and every kind of bad input in raise and in skip mode."""

from __future__ import annotations

import pytest

from pipelines.waymo.reader import encode_varint, read_frames, select_fields
from pipelines.waymo.sources import list_sources
from pipelines.waymo.tfrecord import HEADER_BYTES, RecordError, encode_record


def _one_source(path):
    (source,) = list_sources(str(path))
    return source


def _read_both_ways(source):
    """(the error raise mode raises, [(index, Frame)] and [RecordError] of skip mode)."""
    with pytest.raises(RecordError) as info:
        list(read_frames(source))
    errors: list[RecordError] = []
    frames = list(read_frames(source, on_error="skip", report=errors.append))
    return info.value, frames, errors


def _timestamps(frames):
    return [(i, f.timestamp_micros) for i, f in frames]


def test_reads_every_frame_in_order(tmp_path, make_frames, make_records):
    frames = make_frames(5)
    path = make_records(tmp_path / "s.tfrecord", [f.SerializeToString() for f in frames])
    got = list(read_frames(_one_source(path)))
    assert [i for i, _ in got] == [0, 1, 2, 3, 4]
    assert [f for _, f in got] == frames


def test_flipped_data_byte_skips_only_that_record(tmp_path, make_frames, make_segment_bytes):
    frames = make_frames(3)
    blob = bytearray(make_segment_bytes(frames))
    second = len(encode_record(frames[0].SerializeToString()))
    blob[second + HEADER_BYTES + 5] ^= 0x10
    path = tmp_path / "s.tfrecord"
    path.write_bytes(bytes(blob))
    err, got, errors = _read_both_ways(_one_source(path))
    assert f"{path}: record 1 at byte {second}: data CRC mismatch" == str(err)
    assert _timestamps(got) == [(0, frames[0].timestamp_micros), (2, frames[2].timestamp_micros)]
    assert [(e.index, e.fatal) for e in errors] == [(1, False)]


def test_flipped_length_byte_stops_the_segment_and_says_so(
    tmp_path, make_frames, make_segment_bytes
):
    frames = make_frames(3)
    blob = bytearray(make_segment_bytes(frames))
    second = len(encode_record(frames[0].SerializeToString()))
    blob[second] ^= 0x01
    path = tmp_path / "s.tfrecord"
    path.write_bytes(bytes(blob))
    err, got, errors = _read_both_ways(_one_source(path))
    assert str(path) in str(err) and err.index == 1 and "length CRC" in err.reason
    assert f"{len(blob) - second} bytes" in err.reason  # how much is left unread
    assert _timestamps(got) == [(0, frames[0].timestamp_micros)]
    assert [(e.index, e.fatal) for e in errors] == [(1, True)]


@pytest.mark.parametrize("into_record", [5, HEADER_BYTES + 40], ids=["mid-header", "mid-record"])
def test_truncated_file(tmp_path, make_frames, make_segment_bytes, into_record):
    frames = make_frames(3)
    blob = make_segment_bytes(frames)
    third = len(make_segment_bytes(frames[:2]))
    path = tmp_path / "s.tfrecord"
    path.write_bytes(blob[: third + into_record])
    err, got, errors = _read_both_ways(_one_source(path))
    assert str(path) in str(err) and err.index == 2 and "truncated" in err.reason
    assert [i for i, _ in got] == [0, 1]
    assert [(e.index, e.fatal) for e in errors] == [(2, True)]


def test_non_tfrecord_tar_member(tmp_path, make_frames, make_segment_bytes, make_tar):
    good = make_segment_bytes(make_frames(2))
    tar = make_tar(
        tmp_path / "training_0000.tar",
        {"a.tfrecord": good, "README.tfrecord": b"This is a text file, not records.\n" * 3},
    )
    first, bad = list_sources(str(tar))
    assert len(list(read_frames(first))) == 2
    err, got, errors = _read_both_ways(bad)
    assert str(err).startswith(f"{tar}/README.tfrecord: record 0 at byte 0:")
    assert "not a TFRecord" in err.reason
    assert got == [] and [e.index for e in errors] == [0]


def test_empty_file_and_empty_member(tmp_path, make_tar):
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    tar = make_tar(tmp_path / "t.tar", {"empty.tfrecord": b""})
    for source in (_one_source(empty), _one_source(tar)):
        err, got, errors = _read_both_ways(source)
        assert str(err) == f"{source.display}: record 0 at byte 0: empty file: holds no records"
        assert got == [] and [e.index for e in errors] == [0]


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x0a\xff\xff\xff\xff\x0f", "undecodable protobuf"),  # length far past the end
        (b"\x10\x05", "not a Waymo Frame: no context.name"),  # parses: timestamp only
        (b"", "no context.name and no timestamp_micros"),
        (b"garbage that protobuf may parse", ""),  # either way it must not pass as a Frame
    ],
)
def test_intact_record_that_is_not_a_frame(tmp_path, make_frames, make_records, payload, reason):
    frames = make_frames(2)
    path = make_records(
        tmp_path / "s.tfrecord",
        [frames[0].SerializeToString(), payload, frames[1].SerializeToString()],
    )
    err, got, errors = _read_both_ways(_one_source(path))
    assert str(err).startswith(f"{path}: record 1 at byte ") and reason in err.reason
    assert [f for _, f in got] == frames
    assert [(e.index, e.fatal) for e in errors] == [(1, False)]


def test_skip_mode_reports_each_bad_record(tmp_path, make_frames, make_records):
    frames = make_frames(3)
    path = make_records(
        tmp_path / "s.tfrecord",
        [b"", frames[0].SerializeToString(), b"\x10\x01", frames[1].SerializeToString(), b""],
    )
    errors: list[RecordError] = []
    got = list(read_frames(_one_source(path), on_error="skip", report=errors.append))
    assert [i for i, _ in got] == [1, 3]
    assert [e.index for e in errors] == [0, 2, 4]


def test_skip_mode_needs_somewhere_to_report(tmp_path, make_frames, make_records):
    path = make_records(tmp_path / "s.tfrecord", [make_frames(1)[0].SerializeToString()])
    with pytest.raises(ValueError, match="report"):
        list(read_frames(_one_source(path), on_error="skip"))
    with pytest.raises(ValueError, match="on_error"):
        list(read_frames(_one_source(path), on_error="ignore"))


def test_field_selection_cuts_images_before_parsing(tmp_path, make_frames, make_records):
    frames = make_frames(2)
    path = make_records(tmp_path / "s.tfrecord", [f.SerializeToString() for f in frames])
    got = list(read_frames(_one_source(path), fields=["pose", "laser_labels"]))
    for (_, light), full in zip(got, frames, strict=True):
        assert len(full.images) == 2 and len(light.images) == 0
        assert light.pose == full.pose and list(light.laser_labels) == list(full.laser_labels)
        assert (light.context, light.timestamp_micros) == (full.context, full.timestamp_micros)
    with pytest.raises(ValueError, match="unknown Frame fields"):
        list(read_frames(_one_source(path), fields=["lidar"]))


def test_large_records_are_cut_before_parsing_small_ones_cleared_after(
    tmp_path, make_frames, make_records
):
    from google.protobuf.unknown_fields import UnknownFieldSet

    from pipelines.waymo.reader import SELECT_MIN_BYTES

    small, big = make_frames(2)
    big.images[0].image = bytes(SELECT_MIN_BYTES)  # a large JPEG-sized field
    lidar = b"\x2a\x03\x08\x01\x00"  # an undeclared field 5 (lasers), as real frames carry
    records = [small.SerializeToString() + lidar, big.SerializeToString() + lidar]
    path = make_records(tmp_path / "s.tfrecord", records)
    got = dict(read_frames(_one_source(path), fields=["pose", "laser_labels"]))
    for i, full in enumerate((small, big)):
        assert len(got[i].images) == 0
        assert got[i].pose == full.pose and list(got[i].laser_labels) == list(full.laser_labels)
    assert len(UnknownFieldSet(got[1])) == 0  # cut: the lidar bytes were never parsed
    whole = dict(read_frames(_one_source(path)))
    assert len(whole[1].images[0].image) == SELECT_MIN_BYTES


def test_select_fields_keeps_wire_bytes_of_chosen_fields(make_frame):
    frame = make_frame()
    data = frame.SerializeToString()
    assert select_fields(data, frozenset({1, 2, 3, 4, 6})) == data
    only_ts = select_fields(data, frozenset({2}))
    assert only_ts == b"\x10" + encode_varint(frame.timestamp_micros)


def test_malformed_wire_data_under_field_selection(tmp_path, make_frames, make_records):
    frames = make_frames(1)
    path = make_records(
        tmp_path / "s.tfrecord", [b"\x0a\x05ab", frames[0].SerializeToString()]
    )  # field 1 claims 5 bytes, has 2
    errors: list[RecordError] = []
    got = list(read_frames(_one_source(path), "skip", errors.append, fields=["pose"]))
    assert [i for i, _ in got] == [1]
    assert [e.index for e in errors] == [0] and "undecodable" in errors[0].reason


def test_own_velocity_falls_back_to_a_camera_that_has_one():
    from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame
    from pipelines.waymo.records import frames_to_records

    frame = Frame(timestamp_micros=1)
    frame.context.name = "s"
    frame.pose.transform.extend([1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0])
    frame.images.add(name=CameraName.Name.Value("FRONT"))  # no velocity on FRONT
    side = frame.images.add(name=CameraName.Name.Value("SIDE_LEFT"))
    side.velocity.v_x, side.velocity.v_y = 3.0, 4.0
    records = frames_to_records("s", [(0, frame)])
    assert records.inputs.velocity_global.tolist() == [[3.0, 4.0, 0.0]]


def test_varint_round_trip():
    from pipelines.waymo.reader import _read_varint

    for n in (0, 1, 127, 128, 300, 2**35 + 7, 2**63 - 1):
        data = encode_varint(n) + b"\x01"
        assert _read_varint(memoryview(data), 0) == (n, len(data) - 1)
