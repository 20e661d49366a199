"""Read the ``Frame`` records of a segment file, with every bad record named and accounted for.

``read_frames(source)`` yields ``(record_index, Frame)``. What can go wrong, and what follows:

- a framing error (the length's CRC is wrong, a file that ends inside a record, a member that is
  not a TFRecord at all): the position of the next record is unknown, so reading that segment
  stops, and the error says how many bytes are left unread;
- a data-CRC mismatch, an undecodable protobuf, or a record that parses but is not a Waymo
  Frame (no ``context.name`` or no ``timestamp_micros``: proto2 happily parses many garbage
  byte strings) under an intact frame: that one record is bad, the next can still be read;
- an empty file: no records at all, which is never taken for a segment with no frames.

With ``on_error="raise"`` (the default) the first of these raises ``RecordError``; with
``on_error="skip"`` each is passed to ``report`` and reading goes on where it can.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator
from typing import BinaryIO, Literal

from google.protobuf.message import DecodeError

from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame
from pipelines.waymo.sources import SegmentSource
from pipelines.waymo.tfrecord import RecordError, iter_indexed_records

OnError = Literal["raise", "skip"]
Report = Callable[[RecordError], None]

# Fields every parsed Frame must carry, and so every field selection keeps.
_REQUIRED_FIELDS = frozenset({"context", "timestamp_micros"})
_FRAME_FIELD_NUMBERS: dict[str, int] = {f.name: f.number for f in Frame.DESCRIPTOR.fields}
_IMAGES_FIELD = _FRAME_FIELD_NUMBERS["images"]
_CAMERAS = {v.number: v.name for v in CameraName.Name.DESCRIPTOR.values}


def _check_frame(frame: Frame, path: str, index: int, offset: int | None) -> Frame:
    missing = []
    if not frame.context.name:
        missing.append("context.name")
    if not frame.HasField("timestamp_micros"):
        missing.append("timestamp_micros")
    if missing:
        raise RecordError(
            path, index, f"not a Waymo Frame: no {' and no '.join(missing)}", offset, fatal=False
        )
    return frame


def _undecodable(path: str, index: int, offset: int | None, e: Exception) -> RecordError:
    return RecordError(path, index, f"undecodable protobuf, not a Frame ({e})", offset, fatal=False)


def parse_frame(
    data: bytes | memoryview, path: str, index: int, offset: int | None = None
) -> Frame:
    """Parse one record's bytes as a ``Frame``; ``RecordError`` (not fatal) when it is not one.

    ``path``, ``index`` and ``offset`` only name the record in the error.
    """
    try:
        frame = Frame.FromString(data)
    except DecodeError as e:
        raise _undecodable(path, index, offset, e) from e
    return _check_frame(frame, path, index, offset)


def _read_varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise DecodeError("truncated or overlong varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def encode_varint(n: int) -> bytes:
    """``n`` >= 0 as a protobuf base-128 varint (the inverse of the reader's)."""
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def wire_fields(buf: memoryview) -> Iterator[tuple[int, int, int, int, int]]:
    """``(number, wire_type, start, value, end)`` of each field of the serialized message
    ``buf``, without decoding any value: the field's bytes are ``buf[start:end]``; for a
    length-delimited field (wire type 2) its payload is ``buf[value:end]``, for a varint
    (wire type 0) ``value`` is the number itself. Raises ``DecodeError`` on malformed data."""
    pos, size = 0, len(buf)
    while pos < size:
        start = pos
        key, pos = _read_varint(buf, pos)
        wire_type = key & 7
        value = pos
        if wire_type == 0:
            value, pos = _read_varint(buf, pos)
        elif wire_type == 1:
            pos += 8
        elif wire_type == 2:
            length, value = _read_varint(buf, pos)
            pos = value + length
        elif wire_type == 5:
            pos += 4
        else:  # groups (3, 4) are not used by any Waymo message
            raise DecodeError(f"unsupported wire type {wire_type} at byte {start}")
        if pos > size:
            raise DecodeError(f"field at byte {start} runs past the end of the message")
        yield key >> 3, wire_type, start, value, pos


def image_sizes(record: bytes | memoryview) -> list[tuple[str, int]]:
    """``(camera name, JPEG size in bytes)`` of each image of a serialized Frame, read off the
    wire (CameraImage ``name`` [1] and ``image`` [2]) without parsing or copying the JPEGs.
    A camera code outside the enum reads as UNKNOWN, as protobuf parses it."""
    buf = memoryview(record)
    out = []
    for number, wire, _, value, end in wire_fields(buf):
        if number != _IMAGES_FIELD or wire != 2:
            continue
        name, size = 0, 0
        for inner, inner_wire, _, inner_value, inner_end in wire_fields(buf[value:end]):
            if inner == 1 and inner_wire == 0:
                name = inner_value
            elif inner == 2 and inner_wire == 2:
                size = inner_end - inner_value
        out.append((_CAMERAS.get(name, "UNKNOWN"), size))
    return out


def kept_runs(data: bytes | memoryview, keep: frozenset[int]) -> list[memoryview]:
    """The stretches of ``data`` (a serialized message) holding the top-level fields numbered
    in ``keep``, neighbours joined: views into ``data``, nothing copied. Parsing them one after
    another (``MergeFromString``) gives the message with only those fields."""
    buf = memoryview(data)
    runs: list[memoryview] = []
    run_start = run_end = -1
    for number, _, start, _, end in wire_fields(buf):
        if number not in keep:
            continue
        if start != run_end:
            if run_end >= 0:
                runs.append(buf[run_start:run_end])
            run_start = start
        run_end = end
    if run_end >= 0:
        runs.append(buf[run_start:run_end])
    return runs


def select_fields(data: bytes | memoryview, keep: frozenset[int]) -> bytes:
    """The serialized message ``data`` with only the top-level fields numbered in ``keep``.

    Walks the wire format's top-level tags without decoding any value. Raises
    ``DecodeError`` on malformed wire data.
    """
    return b"".join(kept_runs(data, keep))


def _field_numbers(fields: Collection[str]) -> frozenset[int]:
    unknown = set(fields) - _FRAME_FIELD_NUMBERS.keys()
    if unknown:
        raise ValueError(
            f"unknown Frame fields {sorted(unknown)}; known: {sorted(_FRAME_FIELD_NUMBERS)}"
        )
    return frozenset(_FRAME_FIELD_NUMBERS[name] for name in set(fields) | _REQUIRED_FIELDS)


# Below this size a record is parsed whole and the unselected fields cleared after: upb parses
# a small frame in ~6 us, while walking its top-level tags in Python (one per label) takes ~25.
# A real frame (~5 MB, most of it lidar) is far above it, and cutting before parsing saves
# copying megabytes (~35 us against ~350 us for a 3 MB frame).
SELECT_MIN_BYTES = 256 * 1024
_CLEARABLE = {num: name for name, num in _FRAME_FIELD_NUMBERS.items()}


def _decode(
    data: memoryview, display: str, index: int, offset: int, keep: frozenset[int] | None
) -> Frame:
    if keep is None:
        return parse_frame(data, display, index, offset)
    if len(data) < SELECT_MIN_BYTES:
        frame = parse_frame(data, display, index, offset)
        for num, name in _CLEARABLE.items():
            if num not in keep:
                frame.ClearField(name)
        return frame
    # The kept fields are parsed straight from the record's buffer, run by run (a message
    # parsed in parts is the message parsed whole), so nothing is copied before upb copies
    # the values it keeps.
    frame = Frame()
    try:
        for run in kept_runs(data, keep):
            frame.MergeFromString(run)
    except DecodeError as e:
        raise _undecodable(display, index, offset, e) from e
    return _check_frame(frame, display, index, offset)


def iter_frames(
    stream: BinaryIO,
    display: str,
    size: int | None = None,
    on_error: OnError = "raise",
    report: Report | None = None,
    verify: bool = True,
    fields: Collection[str] | None = None,
    with_data: bool = False,
) -> Iterator[tuple[int, Frame]] | Iterator[tuple[int, Frame, memoryview]]:
    """``read_frames`` over an open stream; ``display`` names it in errors, ``size`` is its
    length in bytes when known (so a framing error can say how much is left unread)."""
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', not {on_error!r}")
    if on_error == "skip" and report is None:
        raise ValueError("on_error='skip' needs a report callback, so that no record is lost")
    keep = None if fields is None else _field_numbers(fields)
    problems = 0

    def handle(error: RecordError) -> None:
        nonlocal problems
        problems += 1
        if on_error == "raise":
            raise error
        report(error)

    records = iter_indexed_records(
        stream,
        display,
        verify=verify,
        size=size,
        on_bad_data=handle if on_error == "skip" else None,
    )
    good = 0
    try:
        for index, offset, data in records:
            try:
                frame = _decode(data, display, index, offset, keep)
            except RecordError as e:
                handle(e)
                continue
            good += 1
            yield (index, frame, data) if with_data else (index, frame)
    except RecordError as e:
        # Raise mode: the first bad record, as raised. Skip mode: only a fatal framing error
        # gets here (data-CRC errors go to on_bad_data), and it ends this segment.
        if on_error == "raise":
            raise
        handle(e)
        return
    if good == 0 and problems == 0:
        handle(RecordError(display, 0, "empty file: holds no records", 0))


def read_frames(
    source: SegmentSource,
    on_error: OnError = "raise",
    report: Report | None = None,
    verify: bool = True,
    fields: Collection[str] | None = None,
    with_data: bool = False,
) -> Iterator[tuple[int, Frame]] | Iterator[tuple[int, Frame, memoryview]]:
    """Yield ``(record_index, Frame)`` for each good record of one segment file.

    ``on_error="raise"`` raises the first ``RecordError``; ``"skip"`` passes each to ``report``
    and reads on (a fatal framing error still ends that segment, after being reported).
    ``verify=False`` skips both CRC checks. ``fields`` names the top-level ``Frame`` fields to
    parse (``context`` and ``timestamp_micros`` are always kept); the others, e.g. ``images``
    or lidar, are left out: cut from the wire bytes before parsing when the record is large
    (``SELECT_MIN_BYTES``), which makes a pose-and-labels read of a real frame much cheaper,
    and cleared after parsing when it is small. ``with_data=True`` yields
    ``(record_index, Frame, record)`` with the record's bytes (a memoryview), for readers of
    fields left unparsed.
    """
    with source.open() as stream:
        yield from iter_frames(
            stream, source.display, source.size, on_error, report, verify, fields, with_data
        )
