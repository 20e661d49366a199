"""TFRecord framing: round trip, CRC-32C and its masking, framing errors."""

from __future__ import annotations

import io
import pickle
import struct

import pytest

from pipelines.waymo.tfrecord import (
    HEADER_BYTES,
    BufferStream,
    RecordError,
    TFRecordWriter,
    crc32c_unmasked,
    encode_record,
    iter_indexed_records,
    iter_records,
    mask_crc,
    masked_crc,
)


def _crc32c_bitwise(data: bytes) -> int:
    """Reference CRC-32C, one bit at a time (reflected polynomial 0x82F63B78)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


class _Trickle(io.RawIOBase):
    """A stream that returns at most 3 bytes per read, like some network streams."""

    def __init__(self, data: bytes):
        self._data = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def read(self, n: int = -1) -> bytes:
        return self._data.read(3 if n < 0 else min(n, 3))


def test_crc32c_check_value_and_masking():
    c = crc32c_unmasked(b"123456789")
    assert c == 0xE3069283  # the standard CRC-32C check value
    assert c == _crc32c_bitwise(b"123456789")
    assert crc32c_unmasked(bytes(8)) == _crc32c_bitwise(bytes(8))
    # Masking: rotate right by 15 bits, then add 0xa282ead8 mod 2**32.
    rotated = (c >> 15) + ((c & 0x7FFF) << 17)
    assert mask_crc(c) == (rotated + 0xA282EAD8) % 2**32 == 0xC78AB0E5
    assert masked_crc(b"123456789") == 0xC78AB0E5
    assert masked_crc(b"") == 0xA282EAD8  # CRC of nothing is 0: only the delta remains


def test_encode_record_layout():
    data = b"hello frame"
    record = encode_record(data)
    length, length_crc = struct.unpack("<QI", record[:HEADER_BYTES])
    assert length == len(data)
    assert length_crc == masked_crc(struct.pack("<Q", len(data)))
    assert record[HEADER_BYTES:-4] == data
    assert struct.unpack("<I", record[-4:])[0] == masked_crc(data)
    assert encode_record(b"").hex() == "0000000000000000" + "29039807" + "d8ea82a2"


def test_round_trip_through_writer():
    payloads = [b"", b"a", bytes(range(256)) * 40, b"last"]
    buf = io.BytesIO()
    writer = TFRecordWriter(buf)
    for p in payloads:
        writer.write(p)
    buf.seek(0)
    assert list(iter_records(buf, "mem")) == payloads


def test_indexed_records_give_offsets_and_survive_short_reads():
    payloads = [b"x" * 5, b"y" * 100, b"z"]
    blob = b"".join(encode_record(p) for p in payloads)
    got = list(iter_indexed_records(_Trickle(blob), "mem", size=len(blob)))
    assert [(i, d) for i, _, d in got] == list(enumerate(payloads))
    assert [o for _, o, _ in got] == [0, 21, 21 + 116]


def test_data_crc_error_is_not_fatal_and_can_be_skipped():
    blob = bytearray(encode_record(b"first") + encode_record(b"second") + encode_record(b"3"))
    second = len(encode_record(b"first"))
    blob[second + HEADER_BYTES + 2] ^= 0x01  # inside "second"
    with pytest.raises(RecordError) as info:
        list(iter_records(io.BytesIO(bytes(blob)), "f.tfrecord"))
    assert (info.value.index, info.value.offset, info.value.fatal) == (1, second, False)
    assert "f.tfrecord: record 1" in str(info.value) and "data CRC" in str(info.value)

    seen: list[RecordError] = []
    got = list(iter_indexed_records(io.BytesIO(bytes(blob)), "f", on_bad_data=seen.append))
    assert [(i, d) for i, _, d in got] == [(0, b"first"), (2, b"3")]
    assert [e.index for e in seen] == [1]


def test_length_crc_error_is_fatal_and_says_what_is_unread():
    blob = bytearray(encode_record(b"first") + encode_record(b"second"))
    second = len(encode_record(b"first"))
    blob[second + 1] ^= 0x40  # a length byte of record 1
    seen: list[RecordError] = []
    stream = io.BytesIO(bytes(blob))
    with pytest.raises(RecordError) as info:
        list(iter_indexed_records(stream, "f", size=len(blob), on_bad_data=seen.append))
    err = info.value
    assert (err.index, err.offset, err.fatal) == (1, second, True)
    assert "length CRC" in err.reason and f"{len(blob) - second} bytes" in err.reason
    assert seen == []  # fatal errors are raised, never passed on as skippable


@pytest.mark.parametrize("cut", [3, HEADER_BYTES + 2])
def test_truncation_is_an_error_with_or_without_known_size(cut):
    blob = encode_record(b"whole") + encode_record(b"cut short")
    truncated = blob[: len(encode_record(b"whole")) + cut]
    for size in (None, len(truncated)):
        with pytest.raises(RecordError) as info:
            list(iter_indexed_records(io.BytesIO(truncated), "t", size=size))
        assert info.value.index == 1 and info.value.fatal
        assert "truncated" in info.value.reason


def test_records_in_memory_are_framed_as_from_a_file_and_are_views_of_the_buffer():
    blob = bytearray(encode_record(b"first") + encode_record(b"second") + encode_record(b"3"))
    blob[len(encode_record(b"first")) + HEADER_BYTES] ^= 1  # the data of record 1: its CRC fails
    seen: list[RecordError] = []
    got = list(iter_indexed_records(BufferStream(bytes(blob)), "m", on_bad_data=seen.append))
    want = list(iter_indexed_records(io.BytesIO(bytes(blob)), "m", on_bad_data=[].append))
    assert [(i, o, bytes(d)) for i, o, d in got] == [(i, o, bytes(d)) for i, o, d in want]
    assert [bytes(d) for _, _, d in got] == [b"first", b"3"] and [e.index for e in seen] == [1]
    assert all(isinstance(d.obj, bytes) for _, _, d in got)  # slices of the one buffer
    with pytest.raises(RecordError) as info:  # cut inside record 2
        list(iter_indexed_records(BufferStream(bytes(blob[:-2])), "m", on_bad_data=[].append))
    assert info.value.index == 2 and "truncated" in info.value.reason


def test_record_error_pickles_whole():
    err = RecordError("gs://b/x.tar/seg.tfrecord", 7, "data CRC mismatch", 1234, fatal=False)
    back = pickle.loads(pickle.dumps(err))
    assert (back.path, back.index, back.reason, back.offset, back.fatal) == (
        err.path,
        7,
        err.reason,
        1234,
        False,
    )
    assert (
        str(back)
        == str(err)
        == "gs://b/x.tar/seg.tfrecord: record 7 at byte 1234: data CRC mismatch"
    )


@pytest.mark.parametrize("package_first", [False, True], ids=["extension alone", "package"])
def test_crc32c_is_the_same_however_it_was_loaded(package_first):
    """tfrecord loads crc32c's C function without the package's __init__ (start-up), or takes
    the package's when it is already imported: the check value is the same either way."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        ("import crc32c\n" if package_first else "") + "import sys\n"
        "from pipelines.waymo.tfrecord import crc32c_unmasked\n"
        "print(hex(crc32c_unmasked(b'123456789')), 'importlib.metadata' in sys.modules)\n"
    )
    repo = str(Path(__file__).resolve().parents[3])
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": repo},
        timeout=60,
    )
    assert proc.stdout.split() == ["0xe3069283", str(package_first)], proc.stderr
