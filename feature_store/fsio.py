"""The store's filesystem: a local folder (``os``, exactly as before) or object storage (fsspec).

A store path with a scheme (``s3://bucket/prefix``, ``gs://bucket/prefix``, ``memory://x``) is
remote; anything else (``file://`` dropped) is a local path. Every function here takes full
paths as strings and returns them in the same form (with the scheme for a remote store), so the
modules above keep building paths by joining strings.

Object stores have no rename and no directories: a remote file is written with one upload of
its whole bytes (``write_bytes``: a single PUT, or a multipart upload that completes at once),
which readers see all or nothing; that replaces the temporary-name-then-rename rule.

Credentials and endpoint of ``s3://`` come from the standard variables as boto3 reads them
(``AWS_ENDPOINT_URL`` or ``AWS_ENDPOINT_URL_S3``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION``, profiles); ``gs://`` needs the ``gcsfs`` package and
takes Google's application default credentials, or ``STORAGE_EMULATOR_HOST`` for an emulator.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import glob as _glob
import json
import os
import posixpath
import uuid
from typing import IO, Any

SCHEME = "://"


class MissingBackend(RuntimeError):
    """A store URL whose filesystem package is not installed (the message says which)."""


def is_remote(path: str) -> bool:
    """Whether ``path`` names object storage (a URL other than ``file://``)."""
    return SCHEME in path and not path.startswith("file://")


def local(path: str) -> str:
    """``path`` without a ``file://`` scheme."""
    return path[len("file://") :] if path.startswith("file://") else path


def local_output(path: str) -> str:
    """``path`` (``file://`` dropped) for a verb that writes local files only (a report, a
    video, figures, a synthetic world); ValueError for a URL, which is never taken for a local
    folder named ``s3:``."""
    if is_remote(path):
        raise ValueError(f"{path} names object storage: this writes local files (name a folder)")
    return local(path)


def local_output_arg(text: str) -> str:
    """argparse ``type`` of such a path: ``local_output``, its refusal one line (exit 2)."""
    import argparse

    try:
        return local_output(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def protocol(path: str) -> str:
    return path.split(SCHEME, 1)[0]


def filesystem(path: str):
    """The fsspec filesystem of a remote ``path`` (one instance per process and scheme)."""
    import fsspec

    proto = protocol(path)
    # No listing cache: other processes (workers, the next command) write the store, and a
    # cached listing would hide their files from the plan, the ledger and the views.
    options: dict[str, Any] = {"use_listings_cache": False}
    if _is_gcs(path) and os.environ.get("STORAGE_EMULATOR_HOST"):
        # An emulator takes anonymous requests: no search for Google credentials, whose GCE
        # metadata probe logs a warning for each try before gcsfs falls back to anonymous
        options["token"] = "anon"
    try:
        return fsspec.filesystem(proto, **options)
    except ImportError as exc:
        extra = {"s3": "s3fs", "gs": "gcsfs", "gcs": "gcsfs"}.get(proto, f"fsspec's {proto}")
        raise MissingBackend(f"{path}: {proto}:// needs {extra} installed") from exc
    except ValueError as exc:  # fsspec's "Protocol not known"
        raise MissingBackend(f"{path}: {proto}:// is no filesystem fsspec knows") from exc


def _bare(path: str) -> str:
    """A remote path as fsspec lists it: no scheme."""
    return path.split(SCHEME, 1)[1]


def _url(like: str, bare: str) -> str:
    return f"{protocol(like)}{SCHEME}{bare}"


def join(root: str, *parts: str) -> str:
    """``os.path.join`` for a local path, ``/``-joined for a remote one."""
    if is_remote(root):
        return posixpath.join(root, *parts)
    return os.path.join(root, *parts)


def dirname(path: str) -> str:
    return posixpath.dirname(path) if is_remote(path) else os.path.dirname(path)


def relpath(path: str, root: str) -> str:
    """``path`` relative to ``root``, ``/``-separated."""
    if is_remote(root):
        return posixpath.relpath(_bare(path), _bare(root.rstrip("/")))
    return os.path.relpath(path, root).replace(os.sep, "/")


def canonical(path: str) -> str:
    """The one name of a store (or any folder in it), however it was named: a local path
    absolute with every symbolic link resolved (``os.path.realpath``; ``file://`` dropped), so
    ``store``, ``./store``, ``/abs/store`` and a link to it name the same store from any working
    directory; a URL (``s3://``, ``gs://``) as given less a trailing ``/``, never taken for a
    local folder."""
    if is_remote(path):
        return _url(path, _bare(path).rstrip("/"))
    return os.path.realpath(local(path))


def store_relative(path: str, store: str) -> str:
    """Where ``path`` lies, recorded so that ``store`` may be named another way (or moved)
    later: relative to the store (``/``-separated) when it lies inside it, else its canonical
    name. ``in_store`` reads it back."""
    root, target = canonical(store), canonical(path)
    if is_remote(root) or is_remote(target):
        inside = is_remote(root) and target.startswith(root.rstrip("/") + "/")
        return target[len(root.rstrip("/")) + 1 :] if inside else target
    if os.path.commonpath([root, target]) == root:
        return os.path.relpath(target, root).replace(os.sep, "/")
    return target


def in_store(location: str, store: str) -> str:
    """The path of a ``store_relative`` location under ``store`` as it is named now (an
    absolute path or a URL stands alone)."""
    if is_remote(location) or os.path.isabs(location):
        return location
    return join(store, *location.split("/"))


def escape(path: str) -> str:
    """``path`` with glob characters made literal (``glob.escape``; remote keys are plain)."""
    return path if is_remote(path) else _glob.escape(path)


def glob(pattern: str) -> list[str]:
    """Every file matching ``pattern`` (``**`` spans folders), sorted."""
    if not is_remote(pattern):
        return sorted(_glob.glob(pattern, recursive=True))
    found = filesystem(pattern).glob(_bare(pattern), detail=True)  # one listing, no HEADs
    return sorted(_url(pattern, p) for p, info in found.items() if info.get("type") == "file")


def find(root: str) -> list[str]:
    """Every file under ``root`` (none when it does not exist), sorted."""
    if not is_remote(root):
        return sorted(os.path.join(d, f) for d, _, files in os.walk(root) for f in files)
    return sorted(_url(root, p) for p in filesystem(root).find(_bare(root)))


def exists(path: str) -> bool:
    if not is_remote(path):
        return os.path.exists(path)
    return filesystem(path).exists(_bare(path))


def bucket_problem(store: str, flag: str = "--store", what: str = "the store") -> str | None:
    """One line when ``store`` is on object storage that cannot be reached as named: a
    filesystem fsspec does not know or whose package is missing (``MissingBackend``), a bucket
    that does not exist (a typo, or a bucket never made: a user's mistake, not the store's),
    an endpoint that does not answer, or credentials the server refuses; else None. ``flag``
    and ``what`` name the path in the line (``--models``, ``the model registry``), so every
    flag that takes a URL says it alike."""
    if not is_remote(store):
        return None
    bucket = _url(store, _bare(store).split("/", 1)[0])
    gs = _is_gcs(store)
    try:
        with _quiet_gcsfs():
            filesystem(bucket).info(_bare(bucket))
        return None
    except MissingBackend as exc:
        return f"{exc} (or name a local folder with {flag})"
    except FileNotFoundError:
        pass
    except PermissionError as exc:  # AccessDenied, as fsspec maps it
        return f"no access to {bucket} for {what} {store} ({exc}): check the credentials"
    except Exception as exc:  # noqa: BLE001 (botocore's NoCredentialsError is no OSError)
        text = str(exc).lower()
        unreachable = ("could not connect", "cannot connect")  # botocore's, aiohttp's words
        if any(u in text for u in unreachable) or isinstance(exc, ConnectionError):
            where = "STORAGE_EMULATOR_HOST" if gs else "AWS_ENDPOINT_URL"
            return (f"cannot reach the object storage of {bucket} ({what} {store}): "
                    f"{str(exc).splitlines()[0]}; check {where} and the network")  # fmt: skip
        if gs and text.startswith(("forbidden", "unauthorized")):  # gcsfs's 403, 401
            return f"no access to {bucket} for {what} {store}: check the credentials"
        if "credentials" not in text:
            raise
        return (
            f"no credentials for {bucket} ({what} {store}): set AWS_ACCESS_KEY_ID and "
            "AWS_SECRET_ACCESS_KEY (or a profile), and AWS_ENDPOINT_URL for a server that is "
            "not AWS"
        )
    make = f"gcloud storage buckets create {bucket}" if gs else f"aws s3 mb {bucket}"
    return (
        f"no bucket {bucket} for {what} {store}: create the bucket ({make}) "
        f"or name another with {flag}"
    )


@contextlib.contextmanager
def _quiet_gcsfs():
    """gcsfs logs each request it gives up on with a traceback (``logger.exception``); a probe
    whose failure ``bucket_problem`` reports in one line keeps those off stderr."""
    import logging

    log = logging.getLogger("gcsfs")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


def store_problem(
    store: str, table: str | None = None, *, create: bool = False, local_only: bool = False
) -> str | None:
    """One line saying why the store ``store`` cannot be opened, and how to make it; None when
    it can. Every verb that opens a store asks this, so each mistake reads the same: the store
    absent (fine with ``create``, for a verb that makes it), a file, in a bucket that does not
    exist, on object storage for a verb that reads a local folder only (``local_only``), or,
    with ``table``, holding no file of that table."""
    make = f"drivecast etl --input 'TARS' --store {store} (make etl builds the synthetic sample)"
    if is_remote(store):
        if local_only:
            return (f"the store {store} is on object storage, which this verb does not read: "
                    "name a local store folder with --store")  # fmt: skip
        problem = bucket_problem(store)  # a verb may make the store, never its bucket
        if problem or create:
            return problem
    elif not os.path.exists(local(store)):
        if create:
            return None
        return (f"no store at {store}: the folder does not exist, so there is no feature store "
                f"to read; create it with {make}")  # fmt: skip
    elif not os.path.isdir(local(store)):
        return f"--store {store!r} is a file, not a store folder"
    root = store if is_remote(store) else _glob.escape(local(store))  # a name may hold [ or *
    if table and not glob(join(root, table, "**", "*.parquet")):
        return f"the store {store} holds no {table}: fill it with {make}"
    return None


def isdir(path: str) -> bool:
    """A local folder; a remote store ``isdir`` always (a prefix exists once written to)."""
    return os.path.isdir(path) if not is_remote(path) else True


def isfile(path: str) -> bool:
    if not is_remote(path):
        return os.path.isfile(path)
    return filesystem(path).isfile(_bare(path))


def listdir(path: str) -> list[str]:
    """The names directly under ``path`` (empty when there is none)."""
    if not is_remote(path):
        return os.listdir(path) if os.path.isdir(path) else []
    fs = filesystem(path)
    try:
        return [posixpath.basename(p.rstrip("/")) for p in fs.ls(_bare(path), detail=False)]
    except FileNotFoundError:
        return []


def open_file(path: str, mode: str = "rb") -> IO[Any]:
    """A file object for reading (remote: streamed from the object store)."""
    if not is_remote(path):
        return open(path, mode)
    return filesystem(path).open(_bare(path), mode)


def read_bytes(path: str) -> bytes:
    """A file's whole content (remote: one GET, where opening a file costs a HEAD first)."""
    if is_remote(path):
        return filesystem(path).cat_file(_bare(path))
    with open_file(path) as f:
        return f.read()


def write_bytes(
    path: str, data: bytes, exclusive: bool = False, if_match: str | None = None
) -> None:
    """Write ``data`` at a remote ``path`` in one upload (readers see all of it or nothing).

    ``exclusive``: only if no object is there (S3's ``If-None-Match: *``, GCS's
    ``ifGenerationMatch=0``); FileExistsError when one is. ``if_match``: only if the object is
    still the one whose ``version_token`` that is (S3's ``If-Match`` its ETag, GCS's
    ``ifGenerationMatch`` its generation); ``Conflict`` when it changed or went. Together they
    are a compare-and-swap, which object storage offers where it has no lock and no rename.
    """
    fs = filesystem(path)
    if if_match is not None:
        _replace_if(fs, path, data, if_match)
        return
    try:
        if exclusive and _is_gcs(path):  # the one conditional upload of gs:// (if_match's too)
            _gcs_upload(fs, path, data, generation="0")
        else:
            fs.pipe_file(_bare(path), data, mode="create" if exclusive else "overwrite")
    except OSError as exc:
        if exclusive and _precondition_failed(exc):
            raise FileExistsError(path) from exc
        raise


class Conflict(RuntimeError):
    """A conditional write whose object changed since it was read (someone else wrote it)."""


def _is_gcs(path: str) -> bool:
    return protocol(path) in ("gs", "gcs")


def _precondition_failed(exc: BaseException) -> bool:
    """Whether a write failed on its precondition (HTTP 412): s3fs maps botocore's error to an
    OSError whose text varies, so the cause is asked too; gcsfs raises FileExistsError."""
    for e in (exc, exc.__cause__):
        if e is not None and (
            isinstance(e, FileExistsError) or "PreconditionFailed" in repr(e) or "412" in str(e)
        ):
            return True
    return False


def _gcs_upload(fs, path: str, data: bytes, generation: str) -> None:
    """One upload of ``data`` to the ``gs://`` object ``path`` only while its generation is
    ``generation`` (``"0"``: while there is none): GCS's ``ifGenerationMatch``, a 412 when it
    fails (gcsfs raises FileExistsError). gcsfs's own writes pass only ``ifGenerationMatch=0``
    and in the body of a multipart upload, so this is its JSON-API call with the precondition
    and the object's name in the query (``uploadType=media``: the whole object in one
    request)."""
    from urllib.parse import quote

    bucket, _, key = _bare(path).partition("/")
    upload = f"{fs._location}/upload/storage/v1/b/{quote(bucket, safe='')}/o"  # gcsfs's endpoint
    fs.call("POST", upload, uploadType="media", name=key, ifGenerationMatch=generation,
            data=data, headers={"Content-Type": "application/octet-stream"},
            json_out=True)  # fmt: skip


def _replace_if(fs, path: str, data: bytes, token: str) -> None:
    bucket, _, key = _bare(path).partition("/")
    try:
        if protocol(path) == "s3":
            fs.call_s3("put_object", Bucket=bucket, Key=key, Body=data, IfMatch=token)
        elif _is_gcs(path):
            _gcs_upload(fs, path, data, generation=token)
        else:  # a refusal, never an unconditional overwrite
            raise MissingBackend(
                f"{path}: a conditional replace on {protocol(path)}:// is not implemented "
                "(s3:// and gs:// only)"
            )
    except OSError as exc:  # FileNotFoundError too: the object went since it was read
        if _precondition_failed(exc) or isinstance(exc, FileNotFoundError):
            raise Conflict(f"{path} changed since it was read") from exc
        raise
    finally:
        fs.invalidate_cache(_bare(path))


def version_token(path: str) -> str | None:
    """What identifies the object at ``path`` as it is now (S3's ETag, GCS's generation; a local
    file's inode, mtime and the sha256 of its bytes), None when there is none: it changes
    whenever the file is written, so a watcher compares it, and ``write_bytes(if_match=)``
    takes it. A local file's inode and mtime alone can repeat: a file replaced by a rename
    within one tick of the kernel's coarse clock can get the inode just freed back, and two
    racing promoters then both saw "their" alias unchanged. The bytes are hashed, so a local
    token is for small files (the registry's alias records)."""
    if not is_remote(path):
        import hashlib

        try:
            with open(path, "rb") as f:
                st = os.fstat(f.fileno())
                digest = hashlib.sha256(f.read()).hexdigest()[:32]
        except FileNotFoundError:
            return None
        return f"{st.st_ino}:{st.st_mtime_ns}:{digest}"
    try:
        info = filesystem(path).info(_bare(path))
    except FileNotFoundError:
        return None
    # GCS's generation, not its etag: the etag changes with metadata too, and the generation
    # is what ifGenerationMatch compares
    token = info.get("generation") if _is_gcs(path) else info.get("ETag")
    return None if token is None else str(token)


def read_versioned(path: str) -> tuple[bytes, str] | None:
    """``(content, version_token)`` of the file at ``path``, None when there is none. The token
    is read first: should the file change in between, a write ``if_match`` it fails (a
    ``Conflict``) rather than replace content this caller never saw."""
    token = version_token(path)
    if token is None:
        return None
    try:  # (remote: a plain GET, without s3fs's own ETag check: the token is ours to check)
        return read_bytes(path), token
    except FileNotFoundError:
        return None


def upload(local_path: str, path: str) -> None:
    """Copy the local file ``local_path`` to the remote ``path`` (one upload)."""
    with open(local_path, "rb") as f:
        write_bytes(path, f.read())


def cached_copy(path: str, cache_root: str) -> str:
    """A local copy of the remote file ``path`` under ``cache_root`` (for a reader that needs a
    local file: ``torch.load`` of a checkpoint), downloaded once. Keyed by the URL and the
    object's version token, so a replaced object is never read from a stale copy."""
    import hashlib

    token = version_token(path)
    if token is None:
        raise FileNotFoundError(path)
    key = hashlib.sha256(f"{path}\0{token}".encode()).hexdigest()[:24]
    target = os.path.join(cache_root, key, posixpath.basename(path))
    if os.path.exists(target):
        return target
    os.makedirs(os.path.dirname(target), exist_ok=True)
    tmp = f"{target}.tmp-{uuid.uuid4().hex}"
    try:
        with open(tmp, "wb") as f:
            f.write(read_bytes(path))
        os.replace(tmp, target)  # two readers racing write the same bytes
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
    return target


def cache_root(*parts: str) -> str:
    """The user's cache folder for drivecast (``$XDG_CACHE_HOME/drivecast``, else
    ``~/.cache/drivecast``), joined with ``parts``: never inside a store or a registry."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "drivecast", *parts)


def remove(path: str) -> None:
    """Remove a file; FileNotFoundError when there is none."""
    if not is_remote(path):
        os.remove(path)
        return
    fs = filesystem(path)
    if not fs.exists(_bare(path)):
        raise FileNotFoundError(path)
    fs.rm_file(_bare(path))


def stat(path: str) -> tuple[int, int]:
    """(size in bytes, modification time in ns) of a file."""
    if not is_remote(path):
        st = os.stat(path)
        return st.st_size, st.st_mtime_ns
    info = filesystem(path).info(_bare(path))
    modified = info.get("LastModified") or info.get("mtime") or info.get("updated")
    ns = int(modified.timestamp() * 1e9) if hasattr(modified, "timestamp") else 0
    return int(info["size"]), ns


def arrow(paths: list[str]) -> tuple[Any, list[str]]:
    """(pyarrow filesystem or None, paths as it names them) for reading ``paths``."""
    if not paths or not is_remote(paths[0]):
        return None, paths
    from pyarrow.fs import FSSpecHandler, PyFileSystem

    return PyFileSystem(FSSpecHandler(filesystem(paths[0]))), [_bare(p) for p in paths]


def register(con, store: str) -> None:
    """Let a DuckDB connection read a remote store through its fsspec filesystem (DuckDB's
    own httpfs extension is not needed: it cannot be downloaded on a closed network)."""
    if is_remote(store):
        con.register_filesystem(filesystem(store))


def read_table(path: str, **kwargs: Any):
    """``pyarrow.parquet.read_table`` of one file, local or remote."""
    import pyarrow.parquet as pq

    filesystem, (name,) = arrow([path])
    return pq.read_table(name, filesystem=filesystem, **kwargs)


def dataset(paths: list[str], **kwargs: Any):
    """``pyarrow.dataset.dataset`` of Parquet files, local or remote."""
    import pyarrow.dataset as pds

    filesystem, names = arrow(list(paths))
    return pds.dataset(names, format="parquet", filesystem=filesystem, **kwargs)


# ----------------------------------------- JSON records (registry, runs, locks), local or remote


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def json_bytes(data: dict[str, Any]) -> bytes:
    """``data`` as the JSON every record is written in (sorted keys, indented, a newline)."""
    return (json.dumps(data, indent=2, sort_keys=True, default=float) + "\n").encode()


def read_json(path: str) -> dict[str, Any]:
    """A JSON file's content (FileNotFoundError when there is none)."""
    if is_remote(path):
        return json.loads(read_bytes(path))
    with open(path) as f:
        return json.load(f)


def write_json(path: str, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` atomically: locally a temporary file in the same folder, then
    a rename; remotely one upload."""
    if is_remote(path):
        write_bytes(path, json_bytes(data))
        return
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    try:
        with open(tmp, "wb") as f:
            f.write(json_bytes(data))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
