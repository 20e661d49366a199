"""Video files that Chromium plays and OpenCV decodes, and PNG contact sheets.

OpenCV's own FFmpeg (opencv-python-headless) has no H.264 encoder, so ``.mp4`` is written by
the static ffmpeg that the ``imageio-ffmpeg`` package ships (libx264, yuv420p, ``+faststart``
so a browser starts playing before the whole file has arrived); ``.webm`` by the same ffmpeg
(libvpx, VP8): OpenCV's writer makes a valid WebM too, but prints FFmpeg's complaint that the
WebM muxer takes no ``VP80`` tag, which no argument silences. Every file is written under a
temporary name and renamed when complete, so a half-written video never carries the
asked-for name.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

FORMATS = (".mp4", ".webm")


class VideoError(ValueError):
    """A video cannot be written as asked (unknown format, no encoder)."""


def _partial(path: Path) -> Path:
    # The extension stays last: ffmpeg picks the container from it.
    return path.with_name(f".{path.stem}.partial{path.suffix}")


class VideoWriter:
    """Write BGR frames ``(height, width, 3)`` uint8 at ``fps`` into ``path`` (.mp4 or .webm).

    Use as a context manager: on a clean exit the file is renamed into place, on an error the
    partial file is removed. Width and height must be even (yuv420p).
    """

    def __init__(self, path: str | os.PathLike, size: tuple[int, int], fps: float = 10.0):
        self.path = Path(path)
        self.size = size
        self.fps = fps
        self.frames = 0
        ext = self.path.suffix.lower()
        if ext not in FORMATS:
            raise VideoError(f"{self.path}: write a {' or '.join(FORMATS)} file, not {ext!r}")
        if size[0] % 2 or size[1] % 2:
            raise VideoError(f"frame size {size} must be even")
        try:
            import imageio_ffmpeg
        except ImportError:
            raise VideoError(
                f"writing {ext} needs the imageio-ffmpeg package (pip install imageio-ffmpeg)"
            ) from None
        self._ffmpeg = imageio_ffmpeg
        self._tmp = _partial(self.path)
        self._gen = None

    def __enter__(self) -> VideoWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix.lower() == ".mp4":
            codec = "libx264"
            params = ["-crf", "23", "-preset", "veryfast", "-movflags", "+faststart"]
        else:
            codec, params = "libvpx", ["-crf", "10", "-b:v", "2M"]  # VP8: quality-bounded
        self._gen = self._ffmpeg.write_frames(
            str(self._tmp),
            self.size,
            pix_fmt_in="bgr24",
            pix_fmt_out="yuv420p",
            fps=self.fps,
            codec=codec,
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=params,
        )
        self._gen.send(None)
        return self

    def write(self, frame: np.ndarray) -> None:
        """Append one BGR frame of the writer's size."""
        if frame.shape != (self.size[1], self.size[0], 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame {frame.shape} {frame.dtype} is not {self.size} uint8 BGR")
        self._gen.send(np.ascontiguousarray(frame))
        self.frames += 1

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if self._gen is not None:
                self._gen.close()
        finally:
            if exc_type is None:
                os.replace(self._tmp, self.path)
            else:
                self._tmp.unlink(missing_ok=True)


def contact_sheet(
    frames: Sequence[np.ndarray], columns: int = 4, scale: float = 1 / 3
) -> np.ndarray:
    """One BGR image of ``frames`` (equal sizes), ``columns`` per row, each scaled by ``scale``;
    the last row is padded with white."""
    if not frames:
        raise ValueError("no frames for a contact sheet")
    h, w = frames[0].shape[:2]
    tw, th = max(1, round(w * scale)), max(1, round(h * scale))
    thumbs = [cv2.resize(f, (tw, th), interpolation=cv2.INTER_AREA) for f in frames]
    rows = -(-len(thumbs) // columns)
    sheet = np.full((rows * th, columns * tw, 3), 255, np.uint8)
    for k, t in enumerate(thumbs):
        r, c = divmod(k, columns)
        sheet[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = t
    return sheet


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write ``image`` (BGR) as a PNG, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise VideoError(f"{path}: PNG encoding failed")
    tmp = _partial(path)
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)
