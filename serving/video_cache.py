"""The browser view's videos (serving/visualize.py), made once and cached on disk.

A video's key is a hash of everything that changes it: the segment's files of each table the
video reads (path, size and modification time: the store replaces a file by renaming a new one
over it, so a rewrite changes them; a motion shard's segment: its shard's files, which its
ledger row lists), the ``predictions`` files of the model drawn, the camera,
the model asked for, and the code that draws it (drivecast's version, the source of
serving/visualize.py and serving/video.py, the versions of OpenCV, matplotlib and the ffmpeg
that encode it). A changed input gives a new key, so a stale video is never served; files of
old keys are left for the user to delete. The cache folder is outside the store
(``Settings.cache_dir``), and nothing a query runs can write there.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from functools import cache
from pathlib import Path
from urllib.parse import quote

import duckdb

from feature_store import fsio, schema
from feature_store import store as fstore
from serving import visualize

# The per-segment tables serving.visualize.load_series reads.
SEGMENT_TABLES = (schema.FRAMES, schema.IMAGES, schema.CALIBRATIONS, schema.CAMERA_BOXES)
# The modules whose source decides a video's pixels.
DRAWING_MODULES = ("serving.visualize", "serving.video")
_locks: dict[str, threading.Lock] = {}
_locks_guard = threading.Lock()


@cache
def code_version() -> str:
    """The version of the code and the libraries that draw and encode a video."""
    import cv2
    import imageio_ffmpeg
    import matplotlib

    from drivecast import version

    libs = (cv2.__version__, matplotlib.__version__, imageio_ffmpeg.__version__)
    return " ".join((version.code_version(DRAWING_MODULES), *libs))


def _fingerprint(store: str, path: str) -> tuple[str, int, int]:
    size, mtime_ns = fsio.stat(path)
    return fsio.relpath(path, store), size, mtime_ns


def prediction_files(store: str, model: str | None) -> list[str]:
    """The ``predictions`` files holding ``model``'s rows (``NAME[:VERSION]``; all files when
    None, or when the table's layout does not show the model in its paths)."""
    files = fstore.table_files(store, schema.PREDICTIONS.name)
    name, version = visualize.parse_model(model)
    if name is None:
        return files
    part = f"model={quote(name, safe='')}"
    mine = [p for p in files if part in Path(p).parts]
    if version is not None:
        mine = [p for p in mine if Path(p).name == fstore.file_stem(version) + fstore.PARQUET]
    return mine or files


def video_key(store: str, segment: str, camera: str, model: str | None) -> str:
    """The cache key of the video of ``segment`` (see the module's docstring)."""
    files = [f for t in SEGMENT_TABLES for f in fstore.segment_files(store, t, segment)]
    if not files:  # a segment of a motion shard: its shard's files, which its row lists
        row = fstore.segment_row(store, segment) or {}
        files = [fsio.join(store, f) for f in row.get("files") or []]
    files += prediction_files(store, model)
    stats = []
    for f in files:
        try:
            stats.append(_fingerprint(store, f))
        except FileNotFoundError:  # replaced while listing: the next request sees the new one
            continue
    what = {"segment": segment, "camera": camera, "model": model, "files": stats,
            "code": code_version()}  # fmt: skip
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()


def _lock(key: str) -> threading.Lock:
    with _locks_guard:
        return _locks.setdefault(key, threading.Lock())


def cached_video(
    con: duckdb.DuckDBPyConnection, store: str, cache_dir: str, segment: str,
    camera: str = "FRONT", model: str | None = None,
) -> Path:  # fmt: skip
    """The path of the MP4 of ``segment`` of ``store`` (``model``: ``NAME[:VERSION]`` whose
    predictions are drawn, as ``drivecast visualize --model``), made from ``con`` (a catalog
    connection to ``store``) when the cache has no video of its key. Raises
    visualize.VisualizeError for an unknown segment or camera, video.VideoError when no
    encoder is there."""
    key = video_key(store, segment, camera, model)
    folder = Path(cache_dir) / "videos"
    path = folder / f"{fstore.file_stem(segment)}-{key[:24]}.mp4"
    if path.exists():
        return path
    with _lock(key):
        if path.exists():  # made by the request this one waited for
            return path
        folder.mkdir(parents=True, exist_ok=True)
        series = visualize.load_series(con, segment, camera, model)
        # A name of this thread's own, renamed into place whole: another process making the
        # same video never writes into this one's file.
        tmp = folder / f".{key[:24]}-{os.getpid()}-{threading.get_ident()}.mp4"
        visualize.write_video(series, str(tmp), None)
        os.replace(tmp, path)
    return path
