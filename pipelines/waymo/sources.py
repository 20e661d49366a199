"""Where segment files are: expand inputs into one ``SegmentSource`` per segment file.

Inputs are a ``.tar`` of ``.tfrecord`` members (the perception v1 distribution), a single
``.tfrecord`` file, a directory holding either, or a glob. Local paths are read with plain
``open``/``glob``; only URLs (``gs://``, ``s3://``, ...) go through Beam's ``FileSystems``, which
is imported on first use, so reading a local file never pays for importing Beam (~1.5 s).

A segment file is the unit of work: a tar is listed by reading its 512-byte member headers and
*seeking* over member data (a real tar is ~25 GB, often in object storage), and each member is
later read in place, without extracting it.

Everything here is picklable, so sources can be shipped to Beam workers.
"""

from __future__ import annotations

import glob
import importlib.util
import io
import os.path
import posixpath
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import BinaryIO

# Schemes whose Beam filesystem needs an extra, and a module that the extra installs.
_SCHEME_EXTRAS: dict[str, tuple[str, str]] = {
    "gs": ("gcp", "google.cloud.storage"),
    "s3": ("aws", "boto3"),
}
_GLOB_CHARS = frozenset("*?[")


class MissingFilesystemError(ImportError):
    """A path's scheme (gs://, s3://) needs an optional extra that is not installed."""


@dataclass(frozen=True)
class SegmentSource:
    """One segment file: a plain ``.tfrecord`` file, or one member of a ``.tar``.

    ``path`` is the file as FileSystems names it (local path or URL); ``member`` the member's
    name inside the tar, or None for a plain file. ``offset`` and ``size`` (bytes) locate the
    segment's data in ``path``: the member's data for a tar, 0 and the file's size otherwise.
    """

    path: str
    member: str | None
    offset: int
    size: int

    @property
    def display(self) -> str:
        """The name used in every message: ``path`` for a plain file, ``path/member`` for a
        tar member (e.g. ``/data/training_0000.tar/segment-..._with_camera_labels.tfrecord``).
        """
        return self.path if self.member is None else f"{self.path}/{self.member}"

    def open(self) -> BinaryIO:
        """A binary stream over exactly this segment's bytes (seekable within them)."""
        stream = open_file(self.path)
        try:
            return _BoundedReader(stream, self.offset, self.size)
        except BaseException:
            stream.close()
            raise


class _BoundedReader(io.RawIOBase):
    """Reads ``size`` bytes of ``stream`` from ``offset``, as if they were a whole file."""

    def __init__(self, stream: BinaryIO, offset: int, size: int):
        super().__init__()
        self._stream = stream
        self._offset = offset
        self._size = size
        self._pos = 0
        stream.seek(offset)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = min(max(base + pos, 0), self._size)
        self._stream.seek(self._offset + self._pos)
        return self._pos

    def read(self, n: int = -1) -> bytes:
        left = self._size - self._pos
        n = left if n is None or n < 0 else min(n, left)
        if n <= 0:
            return b""
        data = self._stream.read(n)
        self._pos += len(data)
        return data

    def readall(self) -> bytes:
        return self.read(-1)

    def readinto(self, buffer) -> int:
        data = self.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)

    def close(self) -> None:
        if not self.closed:
            self._stream.close()
        super().close()


def _scheme(path: str) -> str | None:
    head, sep, _ = path.partition("://")
    return head.lower() if sep else None


def _filesystems():
    """Beam's FileSystems, imported only for URLs (the import costs ~1.5 s).

    Outside a pipeline nobody has given FileSystems options, and the s3:// filesystem refuses
    to start without them: empty ones are set then, never over a pipeline's own.
    """
    from apache_beam.io.filesystems import FileSystems

    if getattr(FileSystems, "_pipeline_options", None) is None:
        from apache_beam.options.pipeline_options import PipelineOptions

        FileSystems.set_options(PipelineOptions([]))
    return FileSystems


def _module_available(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:  # a parent package (e.g. google.cloud) is missing
        return False


def check_filesystem(path: str) -> None:
    """Raise ``MissingFilesystemError`` naming the extra when ``path``'s scheme needs one.

    Beam registers its gs:// and s3:// filesystems even without their client libraries and
    only fails deep inside the first call, so the check is done here, up front.
    """
    scheme = _scheme(path)
    if scheme in _SCHEME_EXTRAS:
        extra, module = _SCHEME_EXTRAS[scheme]
        if not _module_available(module):
            raise MissingFilesystemError(
                f"{path}: reading {scheme}:// paths needs the {extra} extra: "
                f"pip install 'drivecast[{extra}]'"
            )
    elif scheme is not None:
        try:
            _filesystems().get_filesystem(path)
        except Exception as e:  # Beam raises ValueError or BeamIOError here
            raise MissingFilesystemError(f"{path}: no filesystem for {scheme}://: {e}") from e


def open_file(path: str) -> BinaryIO:
    """Open ``path`` for binary reading (a URL through Beam FileSystems), never decompressing it.

    Compression is never inferred from the name: ``.tar`` or ``.gz`` bytes are read as they are.
    """
    if _scheme(path) is None:
        return open(path, "rb")
    check_filesystem(path)
    from apache_beam.io.filesystem import CompressionTypes

    return _filesystems().open(path, compression_type=CompressionTypes.UNCOMPRESSED)


def is_tar(path: str) -> bool:
    """Whether ``path`` is read as a tar of segment files (by its name)."""
    return path.lower().endswith(".tar")


def _is_input_name(path: str) -> bool:
    name = posixpath.basename(path.rstrip("/")).lower()
    return name.endswith(".tar") or ".tfrecord" in name


def list_tar_members(stream: BinaryIO, path: str) -> list[SegmentSource]:
    """One source per regular-file member of the tar in ``stream``, in archive order.

    Reads only the members' headers and seeks over their data, so the bytes read are a few
    KB per member whatever the members' sizes. Non-file members (directories, links) are left
    out; every regular file is kept, so a stray non-TFRecord member is reported when read rather
    than dropped here. ``path`` names the tar in the sources and in errors. Raises
    ``ValueError`` for a stream that is not a tar, a truncated one, or one without files.
    """
    try:
        # "r:" (no compression detection), and a fileobj, so that tarfile seeks rather than
        # reading through member data.
        with tarfile.open(fileobj=stream, mode="r:") as archive:
            members = [
                SegmentSource(path, info.name, info.offset_data, info.size)
                for info in archive
                if info.isreg()
            ]
    except tarfile.TarError as e:
        raise ValueError(f"{path}: not a readable tar file: {e}") from e
    if not members:
        raise ValueError(f"{path}: tar file holds no member files")
    return members


def _match(pattern: str) -> list[tuple[str, int]]:
    """(path, size in bytes) of each file matching ``pattern``; [] when none."""
    if _scheme(pattern) is None:
        found = []
        paths = glob.glob(pattern) if any(c in _GLOB_CHARS for c in pattern) else [pattern]
        for path in paths:
            try:
                found.append((path, os.stat(path).st_size))
            except OSError:  # vanished, or a dangling link: not a file to read
                continue
        return found
    results = _filesystems().match([pattern])
    return [(m.path, m.size_in_bytes) for r in results for m in r.metadata_list]


def _join(directory: str, name: str) -> str:
    if _scheme(directory) is None:
        return os.path.join(directory, name)
    return _filesystems().join(directory, name)


def _is_local_dir(path: str) -> bool:
    return _scheme(path) is None and os.path.isdir(path)


def _expand(spec: str) -> list[tuple[str, int]]:
    """The files (path, size in bytes) that one input names."""
    check_filesystem(spec)
    if any(c in _GLOB_CHARS for c in spec):
        files = [(p, s) for p, s in _match(spec) if not _is_local_dir(p)]
        if not files:
            raise FileNotFoundError(f"{spec}: no files match this pattern")
        return files
    if _is_local_dir(spec) or spec.endswith("/"):
        return _expand_dir(spec)
    files = _match(spec)
    if not files:
        # Object stores have no directories: a bare prefix may still name one.
        if _scheme(spec) is not None:
            try:
                return _expand_dir(spec)
            except FileNotFoundError:
                pass
        raise FileNotFoundError(f"{spec}: no such file or directory")
    return files


def _expand_dir(directory: str) -> list[tuple[str, int]]:
    prefix = directory.rstrip("/")
    files = [
        (p, s) for p, s in _match(_join(prefix, "*")) if _is_input_name(p) and not _is_local_dir(p)
    ]
    if not files:
        raise FileNotFoundError(f"{directory}: directory holds no .tar or .tfrecord files")
    return files


def list_sources(inputs: str | Sequence[str]) -> list[SegmentSource]:
    """Expand inputs into segment sources, sorted by file path, tar members in archive order.

    Each input is a file (``.tar`` or TFRecord), a directory (its ``*.tar`` and
    ``*.tfrecord*`` files, not recursive), or a glob (every match). A file named twice is
    listed once. Raises ``FileNotFoundError`` naming an input that matches nothing, and
    ``MissingFilesystemError`` when a scheme's extra is missing.
    """
    specs = [inputs] if isinstance(inputs, str) else list(inputs)
    if not specs:
        raise FileNotFoundError("no inputs given")
    files: dict[str, int] = {}
    for spec in specs:
        files.update(_expand(spec))
    sources: list[SegmentSource] = []
    for path in sorted(files):
        if is_tar(path):
            with open_file(path) as stream:
                sources.extend(list_tar_members(stream, path))
        else:
            sources.append(SegmentSource(path, None, 0, files[path]))
    return sources
