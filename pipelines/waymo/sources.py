"""Where segment files are: expand inputs into one ``SegmentSource`` per segment file.

Inputs are a ``.tar`` of ``.tfrecord`` members (the perception v1 distribution), a single
``.tfrecord`` file, a directory holding either, or a glob; or a directory of perception v2
component folders (pipelines/waymo/v2.py: one ``ComponentSource`` per segment). Local paths are
read with plain ``open``/``glob``; only URLs (``gs://``, ``s3://``, ...) go through Beam's
``FileSystems``, which is imported on first use, so reading a local file never pays for importing
Beam (~1.5 s).

A segment file is the unit of work: a tar is listed by reading its 512-byte member headers and
*seeking* over member data (a real tar is ~25 GB, often in object storage), and each member is
later read in place, without extracting it.

Everything here is picklable, so sources can be shipped to Beam workers.
"""

from __future__ import annotations

import functools
import glob
import importlib.util
import io
import os.path
import posixpath
from collections.abc import Sequence
from typing import BinaryIO, NamedTuple

# Schemes whose Beam filesystem needs an extra, and a module that the extra installs. gs://:
# Beam's GCS credentials need google_auth_httplib2; google.cloud.storage comes with gcsfs too
# (a store on gs://), without which Beam connects anonymously and retries for minutes.
_SCHEME_EXTRAS: dict[str, tuple[str, str]] = {
    "gs": ("gcp", "google_auth_httplib2"),
    "s3": ("aws", "boto3"),
}
_GLOB_CHARS = frozenset("*?[")
# tarfile.BLOCKSIZE: tarfile itself is imported only to list a tar (a plain .tfrecord, the
# common input of ``drivecast inspect``, never needs it).
_TAR_BLOCK = 512


class MissingFilesystemError(ImportError):
    """A path's scheme (gs://, s3://) cannot be used here: it needs an optional extra that is
    not installed, or (s3://) credentials that are not configured."""


# The records below are NamedTuples (immutable, hashable, picklable) rather than dataclasses:
# ``dataclasses`` imports ``inspect`` and ``ast``, ~10-20 ms of ``drivecast inspect``'s start-up,
# which imports this module to read one file.

_READ_FLAGS = os.O_RDONLY | getattr(os, "O_BINARY", 0)  # O_BINARY: Windows only


class SegmentSource(NamedTuple):
    """One segment file: a plain ``.tfrecord`` file, or one member of a ``.tar``.

    ``path`` is the file as FileSystems names it (local path or URL); ``member`` the member's
    name inside the tar, or None for a plain file. ``offset`` and ``size`` (bytes) locate the
    segment's data in ``path``: the member's data for a tar, 0 and the file's size otherwise.
    ``mtime_ns`` is the file's modification time (ns since the epoch; 0 when unknown).
    ``missing_bytes`` > 0 says the tar ends inside this member: ``size`` bytes are present, that
    many more were declared in its header.
    ``scenario_record``: set for one record of a motion dataset (WOMD) shard, whose index in
    the shard it is (the source's bytes are that one record, framed): one scenario is one
    segment (pipelines/waymo/layouts.py lists a shard's records); None for a segment file.
    ``ego_track``: set (with ``scenario_record``) for a follower segment of that scenario
    (``--followers all``): the index in its ``tracks`` of the vehicle that is the ego; None for
    the scenario's own segment, whose ego is the SDC (pipelines/waymo/scenarios.py).
    """

    path: str
    member: str | None
    offset: int
    size: int
    mtime_ns: int = 0
    missing_bytes: int = 0
    scenario_record: int | None = None
    ego_track: int | None = None

    @property
    def display(self) -> str:
        """The name used in every message: ``path`` for a plain file, ``path/member`` for a
        tar member (e.g. ``/data/training_0000.tar/segment-..._with_camera_labels.tfrecord``).
        """
        return self.path if self.member is None else f"{self.path}/{self.member}"

    @property
    def fingerprint(self) -> str:
        """What identifies the bytes read, wherever the file is mounted: the file or member
        name, offset, size and the file's mtime. The ledger keeps it, so a source that changed
        (cut, completed, replaced) is processed again, and a moved tar is not. A follower
        segment's source reads the same bytes with another ego: its track index is added."""
        name = self.member if self.member is not None else posixpath.basename(self.path)
        ego = "" if self.ego_track is None else f"/ego{self.ego_track}"
        return f"{name}@{self.offset}+{self.size}:{self.mtime_ns}{ego}"

    def read_all(self) -> bytes:
        """This source's bytes in one read (fewer if the file is shorter than ``size``).

        For a motion scenario, one record of ~0.1-5 MB: a local file is read with one
        ``pread`` on a bare descriptor, without the file object, the buffered stream and the
        two framing reads that ``open`` costs per record (a small scenario parses in ~0.2 ms:
        those were a fifth of its read, the file object alone ~17 us)."""
        if _scheme(self.path) is None:
            fd = os.open(self.path, _READ_FLAGS)
            try:
                return os.pread(fd, self.size, self.offset)
            finally:
                os.close(fd)
        with self.open() as stream:
            return stream.read()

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


def _s3_configured() -> bool:
    """Whether Beam's S3 client has credentials: from the pipeline's options or boto3's chain."""
    from apache_beam.options.pipeline_options import S3Options

    options = getattr(_filesystems(), "_pipeline_options", None)
    if options is not None and options.view_as(S3Options).s3_access_key_id:
        return True
    return _boto3_has_credentials()


@functools.cache
def _boto3_has_credentials() -> bool:
    try:
        import boto3

        return boto3.session.Session().get_credentials() is not None
    except Exception:  # noqa: BLE001 (a broken AWS config file: no usable credentials)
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
        if scheme == "s3" and not _s3_configured():
            # Beam's S3 client would retry the missing credentials for minutes, with tracebacks.
            raise MissingFilesystemError(
                f"{path}: no AWS credentials found (set AWS_ACCESS_KEY_ID and "
                "AWS_SECRET_ACCESS_KEY, ~/.aws/credentials, or pass -- --s3_access_key_id=... "
                "--s3_secret_access_key=... [--s3_endpoint_url=...])"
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


def is_segment_name(path: str) -> bool:
    """Whether a tar member (or a file in a directory) is a segment file, by its name:
    ``*.tfrecord*``. Others (a ``LICENSE`` member) are skipped and reported, not read."""
    return ".tfrecord" in posixpath.basename(path.rstrip("/")).lower()


def _is_input_name(path: str) -> bool:
    return is_tar(path.rstrip("/")) or is_segment_name(path)


class InputProblem(NamedTuple):
    """A file, or part of one, that cannot be read as segments (a dead letter of the listing).

    ``source``: the file, or ``file/member``. ``environmental``: an I/O failure (permission,
    EIO) rather than the bytes themselves, so the next run tries again.
    """

    source: str
    reason: str
    environmental: bool = False


class InputListing:
    """What the inputs hold: the segment sources, what could not be read, what was skipped.

    ``files``: every file listed (tars and segment files), so letters of an earlier problem
    with a file can be cleared once it reads. ``skipped``: tar members that are not segment
    files by name (``LICENSE``), as ``path/member``.
    """

    __slots__ = ("sources", "problems", "skipped", "files")

    def __init__(
        self,
        sources: list[SegmentSource] | None = None,
        problems: list[InputProblem] | None = None,
        skipped: list[str] | None = None,
        files: list[str] | None = None,
    ):
        self.sources = [] if sources is None else sources
        self.problems = [] if problems is None else problems
        self.skipped = [] if skipped is None else skipped
        self.files = [] if files is None else files

    def __repr__(self) -> str:
        return (
            f"InputListing(sources={self.sources!r}, problems={self.problems!r}, "
            f"skipped={self.skipped!r}, files={self.files!r})"
        )

    def extend(self, other: InputListing) -> None:
        self.sources.extend(other.sources)
        self.problems.extend(other.problems)
        self.skipped.extend(other.skipped)
        self.files.extend(other.files)


def _blocks(size: int) -> int:
    """Bytes a member of ``size`` bytes occupies in a tar (whole 512-byte blocks)."""
    return -(-size // _TAR_BLOCK) * _TAR_BLOCK


def _is_zero_block(stream: BinaryIO, offset: int) -> bool:
    stream.seek(offset)
    return not stream.read(_TAR_BLOCK).strip(b"\0")


def _stream_size(stream: BinaryIO) -> int:
    pos = stream.tell()
    end = stream.seek(0, io.SEEK_END)
    stream.seek(pos)
    return end


def list_tar_members(
    stream: BinaryIO, path: str, size: int | None = None, mtime_ns: int = 0
) -> InputListing:
    """One source per segment-file member of the tar in ``stream``, in archive order.

    Reads only the members' headers and seeks over their data, so the bytes read are a few
    KB per member whatever the members' sizes. Directories and links are left out; a regular
    member that is not a segment file by name (``LICENSE``) is listed in ``skipped``. Whatever
    cannot be read costs only itself and is a problem of the listing: a file that is not a tar
    at all, an empty tar, a damaged member header (the members after it are still found), and
    the end of a truncated tar (its complete members are sources; the member it cuts is a source
    of the bytes present, with ``missing_bytes`` set). ``path`` names the tar in the sources
    and problems; ``size`` is its length in bytes (found by seeking when not given).
    """
    import tarfile

    out = InputListing(files=[path])
    size = _stream_size(stream) if size is None else size
    first = stream.read(_TAR_BLOCK)
    if not first.strip(b"\0"):
        out.problems.append(InputProblem(path, "tar file holds no member files"))
        return out
    try:
        tarfile.TarInfo.frombuf(first, tarfile.ENCODING, "surrogateescape")
    except tarfile.HeaderError as e:
        out.problems.append(InputProblem(path, f"not a readable tar file: {e}"))
        return out
    stream.seek(0)
    expected = 0  # where the next member header should start
    last = ""
    # "r:" (no compression detection), and a fileobj, so that tarfile seeks rather than reading
    # through member data; ignore_zeros so that a damaged header is skipped, not the end.
    with tarfile.open(fileobj=stream, mode="r:", ignore_zeros=True) as archive:
        while True:
            try:
                info = archive.next()
            except tarfile.TarError:  # the data of the member before runs past the end
                break
            if info is None:
                break
            if info.offset > expected and not _is_zero_block(stream, expected):
                out.problems.append(
                    InputProblem(
                        path,
                        f"bytes {expected} to {info.offset} hold no valid member header (a "
                        "damaged tar header): the member stored there is lost",
                    )
                )
            expected = info.offset_data + _blocks(info.size)
            last = info.name
            if not info.isreg():
                continue
            if not is_segment_name(info.name):
                out.skipped.append(f"{path}/{info.name}")
                continue
            present = max(0, min(info.size, size - info.offset_data))
            out.sources.append(
                SegmentSource(
                    path, info.name, info.offset_data, present, mtime_ns, info.size - present
                )
            )  # a cut one is a source of what is there; the segment stage dead-letters the rest
        stop = archive.offset
    if expected > size and not (out.sources and out.sources[-1].missing_bytes):
        out.problems.append(
            InputProblem(path, f"the tar ends inside member {last!r}: any later members are lost")
        )
    elif stop < size and expected <= stop and not _is_zero_block(stream, stop):
        out.problems.append(
            InputProblem(path, f"the tar ends inside a member header at byte {stop}")
        )
    if not out.sources and not out.skipped and not out.problems:
        out.problems.append(InputProblem(path, "tar file holds no member files"))
    return out


def _match(pattern: str) -> list[tuple[str, int, int]]:
    """(path, size in bytes, mtime in ns) of each file matching ``pattern``; [] when none."""
    if _scheme(pattern) is None:
        found = []
        paths = glob.glob(pattern) if any(c in _GLOB_CHARS for c in pattern) else [pattern]
        for path in paths:
            try:
                st = os.stat(path)
            except OSError:  # vanished, or a dangling link: not a file to read
                continue
            found.append((path, st.st_size, st.st_mtime_ns))
        return found
    results = _filesystems().match([pattern])
    return [
        (m.path, m.size_in_bytes, int((m.last_updated_in_seconds or 0) * 1e9))
        for r in results
        for m in r.metadata_list
    ]


def _join(directory: str, name: str) -> str:
    if _scheme(directory) is None:
        return os.path.join(directory, name)
    return _filesystems().join(directory, name)


def _is_local_dir(path: str) -> bool:
    return _scheme(path) is None and os.path.isdir(path)


def _expand(spec: str) -> list[tuple[str, int, int]]:
    """The files (path, size in bytes, mtime in ns) that one input names."""
    check_filesystem(spec)
    if any(c in _GLOB_CHARS for c in spec):
        files = [f for f in _match(spec) if not _is_local_dir(f[0])]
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


def _expand_dir(directory: str) -> list[tuple[str, int, int]]:
    prefix = directory.rstrip("/")
    files = [
        f for f in _match(_join(prefix, "*")) if _is_input_name(f[0]) and not _is_local_dir(f[0])
    ]
    if not files:
        raise FileNotFoundError(
            f"{directory}: directory holds no .tar or .tfrecord files (nor v2 component folders)"
        )
    return files


def _is_v2_root(spec: str) -> bool:
    if not _is_local_dir(spec):  # a file or a glob: never v2 (nor its imports)
        return False
    from pipelines.waymo import v2

    return bool(v2.component_roots(spec))


def _list_v2(directory: str) -> InputListing:
    from pipelines.waymo import v2

    out = InputListing()
    for root in v2.component_roots(directory):
        sources, problems, files = v2.list_components(root)
        out.extend(InputListing(sources, [InputProblem(f, r) for f, r in problems], [], files))
    return out


def check_inputs(inputs: Sequence[str]) -> None:
    """Raise what ``scan_inputs`` raises for inputs that match nothing, reading no file: only
    the listings (a caller that must refuse a typo before it starts any work)."""
    if not inputs:
        raise FileNotFoundError("no inputs given")
    for spec in inputs:
        if not _is_v2_root(spec):
            _expand(spec)


def scan_inputs(inputs: str | Sequence[str]) -> InputListing:
    """Expand inputs into segment sources, sorted by file path, tar members in archive order.

    Each input is a file (``.tar`` or TFRecord), a directory (its ``*.tar`` and
    ``*.tfrecord*`` files, not recursive), or a glob (every match). A file named twice is
    listed once. A file that cannot be listed (not a tar, truncated, unreadable) is a problem
    of the listing, and the other files are still listed. Raises ``FileNotFoundError`` naming
    an input that matches nothing, and ``MissingFilesystemError`` when a scheme's extra is
    missing: mistakes in the command line, not in the data.
    """
    specs = [inputs] if isinstance(inputs, str) else list(inputs)
    if not specs:
        raise FileNotFoundError("no inputs given")
    files: dict[str, tuple[int, int]] = {}
    out = InputListing()
    for spec in specs:
        if _is_v2_root(spec):  # perception v2 (Parquet): component folders, pipelines/waymo/v2.py
            out.extend(_list_v2(spec))
            continue
        files.update({path: (size, mtime) for path, size, mtime in _expand(spec)})
    for path in sorted(files):
        size, mtime_ns = files[path]
        if not is_tar(path):
            out.files.append(path)
            out.sources.append(SegmentSource(path, None, 0, size, mtime_ns))
            continue
        try:
            with open_file(path) as stream:
                out.extend(list_tar_members(stream, path, size, mtime_ns))
        except OSError as e:
            out.files.append(path)
            out.problems.append(InputProblem(path, f"cannot read the file: {e}", True))
    return out


def list_sources(inputs: str | Sequence[str]) -> list[SegmentSource]:
    """``scan_inputs``' sources, for callers that take any problem of the listing as an error:
    raises ``ValueError`` naming the first problem's file (and ``FileNotFoundError`` /
    ``MissingFilesystemError`` as ``scan_inputs``)."""
    listing = scan_inputs(inputs)
    if listing.problems:
        first = listing.problems[0]
        raise ValueError(f"{first.source}: {first.reason}")
    for source in listing.sources:
        if source.missing_bytes:
            raise ValueError(f"{source.display}: {truncation_reason(source)}")
    return listing.sources


def truncation_reason(source: SegmentSource) -> str:
    """Why a member cut by the end of its tar is incomplete (for its dead letter)."""
    declared = source.size + source.missing_bytes
    return (
        f"the tar ends inside this member: {source.size} of its {declared} bytes are present, "
        "the records after them (and any later members of the tar) are missing"
    )
