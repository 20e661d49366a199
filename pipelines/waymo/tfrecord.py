"""TFRecord framing: read and write records with both CRCs checked.

Each record is ``uint64 length | uint32 masked_crc32c(length bytes) | data[length] |
uint32 masked_crc32c(data)``, little-endian, with CRC-32C (Castagnoli) masked as
``((c >> 15) | (c << 17)) + 0xa282ead8`` mod 2**32.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import BinaryIO

import crc32c

_MASK_DELTA = 0xA282EAD8
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_HEADER_BYTES = 12  # length + its crc
# A record longer than this is taken as a corrupt length field rather than read into memory.
MAX_RECORD_BYTES = 1 << 31


class RecordError(ValueError):
    """A record that cannot be read; names the file and the record's index in it."""

    def __init__(self, path: str, index: int, reason: str, offset: int | None = None):
        self.path = path
        self.index = index
        self.reason = reason
        self.offset = offset
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: record {index}{where}: {reason}")


def masked_crc(data: bytes) -> int:
    """The masked CRC-32C that TFRecord stores."""
    c = crc32c.crc32c(data)
    return (((c >> 15) | (c << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def encode_record(data: bytes) -> bytes:
    """One framed record holding ``data``."""
    header = _U64.pack(len(data))
    return b"".join((header, _U32.pack(masked_crc(header)), data, _U32.pack(masked_crc(data))))


def iter_records(stream: BinaryIO, path: str, verify: bool = True) -> Iterator[bytes]:
    """Yield each record's data from ``stream``; raise ``RecordError`` on the first bad one.

    ``path`` only names the source in errors. A stream that ends inside a record is an error
    (a truncated file), never a silent partial read.
    """
    index = 0
    offset = 0
    while True:
        header = stream.read(_HEADER_BYTES)
        if not header:
            return
        if len(header) < _HEADER_BYTES:
            raise RecordError(path, index, f"truncated header ({len(header)} of 12 bytes)", offset)
        length_bytes = header[:8]
        (length,) = _U64.unpack(length_bytes)
        (length_crc,) = _U32.unpack(header[8:])
        if verify and masked_crc(length_bytes) != length_crc:
            raise RecordError(path, index, "length CRC mismatch (not a TFRecord, or corrupt)", offset)
        if length > MAX_RECORD_BYTES:
            raise RecordError(path, index, f"implausible record length {length}", offset)
        body = stream.read(length + 4)
        if len(body) < length + 4:
            raise RecordError(
                path, index, f"truncated record ({len(body)} of {length + 4} bytes)", offset
            )
        data = body[:length]
        (data_crc,) = _U32.unpack(body[length:])
        if verify and masked_crc(data) != data_crc:
            raise RecordError(path, index, "data CRC mismatch", offset)
        yield data
        index += 1
        offset += _HEADER_BYTES + length + 4


class TFRecordWriter:
    """Writes framed records to a binary stream."""

    def __init__(self, stream: BinaryIO):
        self._stream = stream

    def write(self, data: bytes) -> None:
        self._stream.write(encode_record(data))
