"""TFRecord framing: read and write records with both CRCs checked.

Each record is ``uint64 length | uint32 masked_crc32c(length bytes) | data[length] |
uint32 masked_crc32c(data)``, little-endian, with CRC-32C (Castagnoli) masked as
``((c >> 15) | (c << 17)) + 0xa282ead8`` mod 2**32.

Two kinds of bad record differ in what can follow them. A *framing* error (the length's CRC is
wrong, the length is implausible, or the stream ends inside a record) leaves no trustworthy
position for the next record, so reading must stop there. A *data* error (the data's CRC is
wrong under an intact, CRC-checked length) still tells where the next record starts, so the
record can be skipped and reading go on.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Callable, Iterator
from typing import BinaryIO


def _load_crc32c() -> Callable[[bytes | memoryview], int]:
    """The ``crc32c`` package's C function, loaded without running the package's ``__init__``.

    That ``__init__`` looks its own version up with ``importlib.metadata`` and imports its
    command line (argparse): ~0.1 s of ``drivecast inspect``'s start-up, for a version string
    nobody reads. The extension module is loaded from the package's folder as the package
    itself loads it; any other layout (another release of crc32c) takes the ordinary import.
    """
    if "crc32c" not in sys.modules:
        import importlib.machinery
        import importlib.util
        import os.path

        try:
            spec = importlib.util.find_spec("crc32c")
            folders = list(spec.submodule_search_locations or []) if spec else []
        except (ImportError, ValueError):
            folders = []
        for folder in folders:
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = os.path.join(folder, "_crc32c" + suffix)
                if not os.path.isfile(path):
                    continue
                ext = importlib.util.spec_from_file_location("crc32c._crc32c", path)
                if ext is None or ext.loader is None:
                    continue
                module = importlib.util.module_from_spec(ext)
                ext.loader.exec_module(module)
                return module.crc32c
    import crc32c

    return crc32c.crc32c


_crc32c = _load_crc32c()
_MASK_DELTA = 0xA282EAD8
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
HEADER_BYTES = 12  # length (8) + its masked CRC (4)
FOOTER_BYTES = 4  # the data's masked CRC
# A record longer than this is taken as a corrupt length field rather than read into memory.
MAX_RECORD_BYTES = 1 << 31


class RecordError(ValueError):
    """A record that cannot be read; names the file and the record's index in it.

    ``offset`` is the byte position of the record's header in the file (or tar member).
    ``fatal`` is True for framing errors, after which nothing more of the file can be read;
    False when the record's frame was intact and the records after it can still be read.
    """

    def __init__(
        self,
        path: str,
        index: int,
        reason: str,
        offset: int | None = None,
        fatal: bool = True,
    ):
        self.path = path
        self.index = index
        self.reason = reason
        self.offset = offset
        self.fatal = fatal
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: record {index}{where}: {reason}")

    def __reduce__(self):
        # Exceptions pickle as cls(*self.args) by default, which would lose the fields; Beam
        # ships errors between workers (dead-letter outputs), so keep them whole.
        return (type(self), (self.path, self.index, self.reason, self.offset, self.fatal))


def crc32c_unmasked(data: bytes | memoryview) -> int:
    """The plain CRC-32C (Castagnoli) of ``data``, before TFRecord's masking."""
    return _crc32c(data)


def mask_crc(crc: int) -> int:
    """TFRecord's masking of a CRC-32C: rotate right by 15 bits, add 0xa282ead8, mod 2**32."""
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def masked_crc(data: bytes | memoryview) -> int:
    """The masked CRC-32C that TFRecord stores."""
    return mask_crc(_crc32c(data))


def encode_record(data: bytes) -> bytes:
    """One framed record holding ``data``."""
    header = _U64.pack(len(data))
    return b"".join((header, _U32.pack(masked_crc(header)), data, _U32.pack(masked_crc(data))))


def _read_exact(stream: BinaryIO, n: int) -> bytes:
    """Read ``n`` bytes, fewer only at end of stream (some streams return short reads)."""
    first = stream.read(n)
    if len(first) == n or not first:
        return first
    parts = [first]
    got = len(first)
    while got < n:
        more = stream.read(n - got)
        if not more:
            break
        parts.append(more)
        got += len(more)
    return b"".join(parts)


class BufferStream:
    """A stream over bytes already in memory whose reads are views into them, not copies.

    ``iter_indexed_records`` over it frames records held in memory (a motion scenario read in
    one piece: ``SegmentSource.read_all``) with the same checks as over a file, and the data
    it yields is a view of the one buffer."""

    def __init__(self, data: bytes | memoryview):
        self._view = memoryview(data)
        self._pos = 0

    def read(self, n: int = -1) -> memoryview:
        end = len(self._view) if n < 0 else min(self._pos + n, len(self._view))
        out = self._view[self._pos : end]
        self._pos = end
        return out


def _unread_note(size: int | None, offset: int) -> str:
    if size is None:
        return "cannot resynchronise; the rest of the file is unread"
    return f"cannot resynchronise; {max(size - offset, 0)} bytes from here to the end are unread"


def iter_indexed_records(
    stream: BinaryIO,
    path: str,
    verify: bool = True,
    size: int | None = None,
    on_bad_data: Callable[[RecordError], None] | None = None,
) -> Iterator[tuple[int, int, memoryview]]:
    """Yield ``(index, offset, data)`` for each record of ``stream``.

    ``data`` is a read-only memoryview of the record's bytes: each record is read once, into
    its own buffer, and its CRC and any parsing work on that view (a real record is ~5 MB;
    slicing out a ``bytes`` copy was a quarter of the read path). Protobuf parses it as it
    is; ``bytes(data)`` makes a copy where one is needed.

    ``offset`` is the byte position of the record's header. ``path`` only names the source in
    errors; ``size`` (bytes in the stream, if known) lets a framing error say how much is left
    unread. A framing error always raises a fatal ``RecordError``. A data-CRC mismatch raises a
    non-fatal one, unless ``on_bad_data`` is given: then it receives the error and reading goes
    on with the next record (the skipped index is not yielded). A stream that ends inside a
    record is an error (a truncated file), never a silent partial read.
    """
    index = 0
    offset = 0
    while True:
        header = _read_exact(stream, HEADER_BYTES)
        if not header:
            return
        if len(header) < HEADER_BYTES:
            raise RecordError(
                path,
                index,
                f"truncated header: the file ends {len(header)} bytes into a "
                f"{HEADER_BYTES}-byte record header",
                offset,
            )
        length_bytes = header[:8]
        (length,) = _U64.unpack(length_bytes)
        (length_crc,) = _U32.unpack(header[8:])
        if verify and masked_crc(length_bytes) != length_crc:
            raise RecordError(
                path,
                index,
                "length CRC mismatch (not a TFRecord file, or corrupt); "
                + _unread_note(size, offset),
                offset,
            )
        end = offset + HEADER_BYTES + length + FOOTER_BYTES
        if length > MAX_RECORD_BYTES or (size is not None and end > size):
            raise RecordError(
                path,
                index,
                f"truncated or corrupt: a {length}-byte record would end at byte {end}, past "
                f"the end of the file; " + _unread_note(size, offset),
                offset,
            )
        body = _read_exact(stream, length + FOOTER_BYTES)
        if len(body) < length + FOOTER_BYTES:
            raise RecordError(
                path,
                index,
                f"truncated record: the file ends {len(body)} bytes into a "
                f"{length + FOOTER_BYTES}-byte record body",
                offset,
            )
        view = memoryview(body)
        data = view[:length]
        (data_crc,) = _U32.unpack_from(body, length)
        if verify and masked_crc(data) != data_crc:
            error = RecordError(path, index, "data CRC mismatch", offset, fatal=False)
            if on_bad_data is None:
                raise error
            on_bad_data(error)
        else:
            yield index, offset, data
        index += 1
        offset += HEADER_BYTES + length + FOOTER_BYTES


def iter_records(stream: BinaryIO, path: str, verify: bool = True) -> Iterator[memoryview]:
    """Yield each record's data (a memoryview, as ``iter_indexed_records``) from ``stream``;
    raise ``RecordError`` on the first bad one.

    ``path`` only names the source in errors. A stream that ends inside a record is an error
    (a truncated file), never a silent partial read.
    """
    for _, _, data in iter_indexed_records(stream, path, verify=verify):
        yield data


class TFRecordWriter:
    """Writes framed records to a binary stream (which the caller opens and closes)."""

    def __init__(self, stream: BinaryIO):
        self._stream = stream

    def write(self, data: bytes) -> None:
        self._stream.write(encode_record(data))
