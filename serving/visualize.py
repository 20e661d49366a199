"""``drivecast visualize``: the paper's video of one segment, from the store alone.

    drivecast visualize --segment S [--model NAME[:VERSION]|champion] [--models DIR]
                        [--camera FRONT] [--store DIR] --out FILE.mp4 [--png SHEET.png]

One video frame per segment frame at 10 fps (1280x720): the camera preview (the ``images``
table) with the front car's box (``camera_boxes``) of the corrected detector in green and the
paper ray's pick in magenta where it differs; beside it the true and predicted longitudinal (x)
and lateral (y) accelerations against frame index (y fixed to [-2, 2] m/s^2, the current frame
marked), the speed and the front gap below. Predictions are the store's ``predictions`` rows of
horizon 1 (the frame after the last observed one); without any, the true values are drawn
alone and the frame says so. The plots are drawn once per video with matplotlib; each frame
only pastes the image and draws the boxes and the cursor with OpenCV.

``--model`` is read by the registry's parser and looked up in the registry (``--models``), as
``evaluate`` and ``serve`` do: a typo, or a version that does not exist, is one line and exit
status 2; ``champion`` is the version its alias names; a bare ``NAME`` draws its newest
version with predictions for the segment.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field

import cv2
import duckdb
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from drivecast.errors import UsageError
from feature_store import catalog, fsio
from feature_store.fsio import local_output_arg
from serving.video import VideoError, VideoWriter, contact_sheet, write_png
from training.cli import models_flag
from training.registry import (
    CHAMPION,
    DEFAULT_ROOT,
    BadReference,
    ModelRef,
    NotRegistered,
    Registry,
    normalise_version,
    parse_ref,
    registry_problem,
)

DEFAULT_STORE = os.path.join("data", "store")
FPS = 10.0
SIZE = (1280, 720)  # video width, height (even, 16-aligned)
CAMERA_RECT = (0, 0, 640, 427)  # x, y, width, height in video pixels
PANELS = {  # panel -> (x, y, width, height) in video pixels
    "x": (640, 0, 640, 213),
    "y": (640, 213, 640, 214),
    "speed": (0, 427, 640, 293),
    "gap": (640, 427, 640, 293),
}
ACCEL_LIMITS = (-2.0, 2.0)  # m/s^2, the paper's fixed range
# The targets a model may predict, by plot axis; the first is drawn when there are no
# predictions. Each is also a frames column (recipes' targets are frames features).
TARGETS = {"x": ("accel_long_mps2", "ax"), "y": ("accel_lat_mps2", "ay")}
SHEET_FRAMES = 12
# BGR for OpenCV, hex for matplotlib
FRONT_BGR, PAPER_BGR, CURSOR_BGR = (0, 200, 0), (255, 0, 255), (0, 0, 230)
TRUE_BGR, PRED_BGR = (34, 34, 34), (14, 127, 255)
TRUE_HEX, PRED_HEX = "#222222", "#ff7f0e"


class VisualizeError(UsageError, ValueError):
    """A user's mistake (unknown segment, camera, model spec): one line, exit 2."""


@dataclass
class SegmentSeries:
    """What the video of one segment shows, one entry per frame (T frames, time order).

    Accelerations in m/s^2 (vehicle frame for accel_long/lat, the paper's global frame for
    ax/ay), ``speed_mps`` along the car's heading, ``gap_m`` NaN where no front car was found.
    ``boxes`` maps (frame index, label id) to x0, y0, x1, y1 in preview pixels.
    """

    segment: str
    camera: str
    frame_index: np.ndarray
    timestamp_micros: np.ndarray
    true: dict[str, np.ndarray]  # axis -> (T,)
    target: dict[str, str]  # axis -> frames column drawn as true
    speed_mps: np.ndarray
    gap_m: np.ndarray
    front_id: list[str]
    paper_front_id: list[str]
    previews: list[bytes | None]
    preview_size: tuple[int, int]  # width, height
    boxes: dict[tuple[int, str], tuple[float, float, float, float]]
    has_boxes: bool
    predicted: dict[str, np.ndarray] | None = None  # axis -> (T,), NaN where not predicted
    model: str = ""  # NAME:VERSION of the predictions
    notes: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.frame_index)


def parse_model(spec: str | None) -> tuple[str | None, str | None]:
    """``NAME[:VERSION]`` -> (name, version ``v0003`` or None), read by the registry's parser
    (``training.registry.parse_ref``); VisualizeError for a malformed one."""
    if spec is None:
        return None, None
    try:
        ref = parse_ref(spec)
    except BadReference as exc:
        raise VisualizeError(
            f"--model must be NAME or NAME:VERSION or {CHAMPION}, got {exc.text!r}: {exc.reason}"
        ) from None
    return ref.name, ref.version


def registered_model(models_dir: str, spec: str) -> str:
    """``--model`` looked up in the registry at ``models_dir``: a version or an alias
    (``champion``) → the ``NAME:VERSION`` it names; a bare ``NAME`` → itself, once registered.
    VisualizeError for a malformed reference or one that names nothing registered."""
    name, version = parse_model(spec)
    registry = Registry(models_dir)
    try:
        entry = registry.resolve(ModelRef(name, version))
    except NotRegistered as exc:
        hint = (
            ""
            if registry_problem(models_dir) is None
            else " (no registry there: name it with --models)"
        )
        raise VisualizeError(f"{exc}{hint}") from None
    return name if version is None and name not in registry.aliases() else entry.ref


def _normal_version(version: str) -> str:
    """``3``, ``v3`` and ``v0003`` alike as ``v0003`` (another text as it is)."""
    try:
        return normalise_version(version)
    except ValueError:
        return version


def _version_key(version: str) -> tuple[int, int | str]:
    """Versions in registry order: by number (``3``, ``v3``, ``v0003`` alike), others by text."""
    try:
        return (0, int(normalise_version(version)[1:]))
    except ValueError:
        return (1, version)


def _predictions(
    con: duckdb.DuckDBPyConnection, segment: str, n_frames: int, model: str | None,
    version: str | None,
) -> tuple[dict[str, np.ndarray] | None, str, dict[str, str], str]:  # fmt: skip
    """(axis -> predicted (T,), NAME:VERSION, axis -> target, note) from ``predictions``.

    Its rows (issue 9's layout): model, version, segment, timestamp_micros of the last observed
    frame, horizon 1..5, target, predicted. Horizon 1 predicts the next frame.
    """
    rows = con.execute(
        """SELECT p.model, CAST(p.version AS VARCHAR), p.target, f.frame_index + p.horizon,
                  p.predicted
           FROM predictions p JOIN frames f USING (segment, timestamp_micros)
           WHERE p.segment = ? AND p.horizon = 1""",
        [segment],
    ).fetchall()
    found = sorted({(m, v) for m, v, *_ in rows}, key=lambda mv: (mv[0], _version_key(mv[1])))
    if model is not None:
        found = [
            mv for mv in found if mv[0] == model and version in (None, _normal_version(mv[1]))
        ]  # fmt: skip
    if not found:
        what = f"of {model}{':' + version if version else ''} " if model else ""
        return None, "", {}, f"no predictions {what}for this segment: true values only"
    if model is None and len({m for m, _ in found}) > 1:
        names = ", ".join(sorted({m for m, _ in found}))
        return None, "", {}, f"predictions of several models ({names}): pick one with --model"
    chosen = found[-1]  # the newest version
    predicted: dict[str, np.ndarray] = {}
    targets: dict[str, str] = {}
    for axis, names in TARGETS.items():
        sel = [(i, p) for m, v, t, i, p in rows if (m, v) == chosen and t in names]
        if not sel:
            continue
        targets[axis] = next(t for m, v, t, *_ in rows if (m, v) == chosen and t in names)
        series = np.full(n_frames, np.nan)
        idx = np.array([i for i, _ in sel], dtype=np.int64)
        ok = idx < n_frames
        series[idx[ok]] = np.array([p for _, p in sel], dtype=float)[ok]
        predicted[axis] = series
    return predicted or None, f"{chosen[0]}:{chosen[1]}", targets, ""


def load_series(
    con: duckdb.DuckDBPyConnection,
    segment: str,
    camera: str = "FRONT",
    model: str | None = None,
    images: bool = True,
) -> SegmentSeries:
    """Everything the video of ``segment`` shows, read from a catalog connection
    (feature_store.catalog.connect). Raises VisualizeError for an unknown segment or camera.
    ``images=False``: the series alone, no previews and no boxes (the browser's page of a
    segment without camera images, as a WOMD scenario is)."""
    name, version = parse_model(model)
    frames = con.execute(
        "SELECT * FROM frames WHERE segment = ? ORDER BY frame_index", [segment]
    ).fetchnumpy()
    n = len(frames["frame_index"])
    if n == 0:
        raise VisualizeError(
            f"segment {segment!r} is not in the store "
            '(drivecast sql "SELECT DISTINCT segment FROM frames" lists them)'
        )
    rows = con.execute(
        "SELECT frame_index, preview_jpeg, preview_width, preview_height FROM images "
        "WHERE segment = ? AND camera = ? ORDER BY frame_index",
        [segment, camera],
    ).fetchall() if images else []  # fmt: skip
    if images and not rows:
        have = [r[0] for r in con.execute(
            "SELECT DISTINCT camera FROM images WHERE segment = ? ORDER BY 1", [segment]
        ).fetchall()]  # fmt: skip
        raise VisualizeError(
            f"segment {segment!r} has no {camera} images (cameras: "
            f"{', '.join(have) or 'none; rerun drivecast etl with previews'})"
        )
    previews: list[bytes | None] = [None] * n
    for i, jpeg, _, _ in rows:
        if 0 <= i < n:
            previews[i] = jpeg
    predicted, model_label, targets, note = _predictions(con, segment, n, name, version)
    target = {axis: targets.get(axis, names[0]) for axis, names in TARGETS.items()}
    has_boxes = images and (
        con.execute(
            "SELECT count(*) FROM calibrations WHERE segment = ? AND camera = ?", [segment, camera]
        ).fetchall()[0][0]
        > 0
    )
    boxes = {
        (int(i), lid): (x0, y0, x1, y1)
        for i, lid, x0, y0, x1, y1 in con.execute(
            "SELECT frame_index, label_id, preview_x0, preview_y0, preview_x1, preview_y1 "
            "FROM camera_boxes WHERE segment = ? AND camera = ?",
            [segment, camera],
        ).fetchall()
    } if images else {}  # fmt: skip
    notes = [note] if note else []
    if images and not has_boxes:
        notes.append("no camera boxes in the store: rerun drivecast etl --force")
    gap = np.where(frames["front_found"], frames["front_gap_m"], np.nan)
    return SegmentSeries(
        segment=segment,
        camera=camera,
        frame_index=frames["frame_index"].astype(np.int64),
        timestamp_micros=frames["timestamp_micros"].astype(np.int64),
        true={axis: frames[col].astype(float) for axis, col in target.items()},
        target=target,
        speed_mps=frames["speed_long_mps"].astype(float),
        gap_m=gap.astype(float),
        front_id=[str(s) for s in frames["front_id"]],
        paper_front_id=[str(s) for s in frames["paper_front_id"]],
        previews=previews,
        preview_size=(int(rows[0][2]), int(rows[0][3])) if rows else (0, 0),
        boxes=boxes,
        has_boxes=has_boxes,
        predicted=predicted,
        model=model_label,
        notes=notes,
    )


@dataclass(frozen=True)
class _Axes:
    """One plot's data-to-pixel map: the axes' pixel box in the video frame and its limits."""

    left: float
    right: float
    top: float
    bottom: float
    xlim: tuple[float, float]
    ylim: tuple[float, float]

    def px(self, x: float, y: float) -> tuple[int, int]:
        u = self.left + (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (
            self.right - self.left
        )
        t = (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        v = self.bottom - min(max(t, 0.0), 1.0) * (self.bottom - self.top)
        return int(round(u)), int(round(v))


_UNITS = {
    "accel_long_mps2": "vehicle frame", "accel_lat_mps2": "vehicle frame",
    "ax": "global frame, the paper's", "ay": "global frame, the paper's",
}  # fmt: skip


def background(s: SegmentSeries) -> tuple[np.ndarray, dict[str, _Axes]]:
    """The static part of every video frame (BGR ``SIZE``) and each plot's pixel map."""
    w, h = SIZE
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    fig.patch.set_facecolor("white")
    frames = np.arange(s.n_frames)
    xlim = (-0.5, max(s.n_frames - 0.5, 0.5))
    titles = {
        "x": f"x acceleration (m/s², {_UNITS.get(s.target['x'], s.target['x'])})",
        "y": f"y acceleration (m/s², {_UNITS.get(s.target['y'], s.target['y'])})",
        "speed": "speed (m/s)",
        "gap": "front gap (m, corrected detector)",
    }
    series = {"x": s.true["x"], "y": s.true["y"], "speed": s.speed_mps, "gap": s.gap_m}
    axes: dict[str, object] = {}
    for panel, (px, py, pw, ph) in PANELS.items():
        left, right, top, bottom = 52, 12, 22, 26
        ax = fig.add_axes(
            ((px + left) / w, 1 - (py + ph - bottom) / h, (pw - left - right) / w,
             (ph - top - bottom) / h)
        )  # fmt: skip
        ax.plot(frames, series[panel], color=TRUE_HEX, lw=1.2, label="true")
        if panel in ("x", "y") and s.predicted is not None and panel in s.predicted:
            ax.plot(frames, s.predicted[panel], color=PRED_HEX, lw=1.2,
                    label=f"predicted, {s.model} (1 frame ahead)")  # fmt: skip
        ax.set_title(titles[panel], fontsize=9, loc="left", pad=3)
        ax.set_xlim(*xlim)
        ax.tick_params(labelsize=7, pad=1)
        ax.grid(alpha=0.3, lw=0.5)
        if panel in ("x", "y"):
            ax.set_ylim(*ACCEL_LIMITS)
            ax.legend(fontsize=7, loc="upper right", frameon=False)
        elif not np.isfinite(series[panel]).any():
            ax.set_ylim(0.0, 1.0)
            ax.text(0.5, 0.5, "no front car in this segment", ha="center", va="center",
                    transform=ax.transAxes, fontsize=9, color="#888888")  # fmt: skip
        if panel in ("speed", "gap"):
            ax.set_xlabel("frame index", fontsize=7, labelpad=1)
        axes[panel] = ax
    if s.notes:  # on the acceleration plot, where the missing series would be
        axes["x"].text(0.01, 0.04, "\n".join(s.notes), transform=axes["x"].transAxes,
                       fontsize=8, color="#b00000", ha="left", va="bottom")  # fmt: skip
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = cv2.cvtColor(np.asarray(canvas.buffer_rgba())[..., :3], cv2.COLOR_RGB2BGR)
    maps = {}
    for panel, ax in axes.items():
        box = ax.get_window_extent()
        maps[panel] = _Axes(box.x0, box.x1, h - box.y1, h - box.y0, ax.get_xlim(), ax.get_ylim())
    return np.ascontiguousarray(img), maps


def _text(img: np.ndarray, text: str, org: tuple[int, int], color=(255, 255, 255)) -> None:
    """White text on a dark strip, so it reads over any image."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    x, y = org
    cv2.rectangle(img, (x - 3, y - th - 4), (x + tw + 3, y + base + 1), (0, 0, 0), -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)


def _camera(s: SegmentSeries, i: int) -> np.ndarray:
    """The camera panel of frame ``i``: the preview scaled into ``CAMERA_RECT``, the boxes."""
    _, _, cw, ch = CAMERA_RECT
    pw, ph = s.preview_size
    scale = cw / pw
    panel = np.full((ch, cw, 3), 60, np.uint8)
    jpeg = s.previews[i]
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) if jpeg else None
    if img is None:
        _text(panel, f"no {s.camera} image for this frame", (cw // 3, ch // 2))
    else:
        img = cv2.resize(img, (cw, round(img.shape[0] * cw / img.shape[1])), cv2.INTER_LINEAR)
        panel[: min(ch, img.shape[0])] = img[:ch]
    front, paper = s.front_id[i], s.paper_front_id[i]
    picks = [(front, FRONT_BGR, "front car (corrected)" if front else "no front car (corrected)")]
    if paper and paper != front:
        picks.append((paper, PAPER_BGR, "paper ray's pick"))
    for k, (label_id, color, name) in enumerate(picks):
        box = s.boxes.get((i, label_id)) if label_id else None
        if box is not None:
            x0, y0, x1, y1 = (round(v * scale) for v in box)
            cv2.rectangle(panel, (x0, y0), (x1, y1), color, 2, cv2.LINE_AA)
        elif label_id and s.has_boxes:
            name += f": not in the {s.camera} image"
        _text(panel, name, (8 + 230 * k, ch - 8), color)
    return panel


def render_frame(s: SegmentSeries, static: np.ndarray, axes: dict[str, _Axes], i: int):
    """Video frame ``i`` (BGR ``SIZE``): the static plots, the camera panel and the cursor."""
    img = static.copy()
    x, y, cw, ch = CAMERA_RECT
    img[y : y + ch, x : x + cw] = _camera(s, i)
    t_s = (s.timestamp_micros[i] - s.timestamp_micros[0]) / 1e6
    _text(img, f"{s.segment}  {s.camera}  frame {i}/{s.n_frames - 1}  t={t_s:.1f} s", (8, 18))
    values = {"x": [s.true["x"]], "y": [s.true["y"]], "speed": [s.speed_mps], "gap": [s.gap_m]}
    for axis in ("x", "y"):
        if s.predicted is not None and axis in s.predicted:
            values[axis].append(s.predicted[axis])
    for panel, ax in axes.items():
        u, _ = ax.px(i, ax.ylim[0])
        cv2.line(img, (u, round(ax.top)), (u, round(ax.bottom)), CURSOR_BGR, 1, cv2.LINE_AA)
        for k, v in enumerate(values[panel]):
            if np.isfinite(v[i]):
                cv2.circle(img, ax.px(i, v[i]), 4, PRED_BGR if k else TRUE_BGR, -1, cv2.LINE_AA)
    return img


def write_video(s: SegmentSeries, out: str | None, png: str | None) -> int:
    """Write the video (``out``: .mp4 or .webm) and/or the contact sheet (``png``); returns the
    number of video frames."""
    static, axes = background(s)
    picks = set(np.linspace(0, s.n_frames - 1, min(SHEET_FRAMES, s.n_frames)).round().astype(int))
    sheet = []
    if out is not None:
        with VideoWriter(out, SIZE, FPS) as video:
            for i in range(s.n_frames):
                frame = render_frame(s, static, axes, i)
                video.write(frame)
                if i in picks:
                    sheet.append(frame)
    else:
        sheet = [render_frame(s, static, axes, i) for i in sorted(picks)]
    if png is not None:
        write_png(png, contact_sheet(sheet))
    return s.n_frames


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the verb's arguments."""
    parser.add_argument("--segment", required=True, help="the segment's context name")
    parser.add_argument("--model", metavar="NAME[:VERSION]|champion",
                        help="the registered model whose predictions to draw (a bare NAME: its "
                        "newest version with predictions for the segment; default: the only "
                        "model with predictions for the segment)")  # fmt: skip
    parser.add_argument("--camera", default="FRONT", help="camera (default: %(default)s)")
    parser.add_argument("--store", default=DEFAULT_STORE, help="store root (default: %(default)s)")
    models_flag(
        parser, DEFAULT_ROOT, "model registry, where --model is looked up (default: %(default)s)"
    )
    parser.add_argument("--out", type=local_output_arg,
                        help="the video: FILE.mp4 (H.264) or FILE.webm (VP8)")  # fmt: skip
    parser.add_argument("--png", type=local_output_arg,
                        help="also (or only) a contact sheet of 12 frames: FILE.png")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Write the video; 0 on success, VisualizeError (a UsageError: one line, exit 2) for a
    user's mistake."""
    try:
        if args.out is None and args.png is None:
            raise VisualizeError("give --out FILE.mp4 and/or --png FILE.png")
        if args.out is not None and os.path.splitext(args.out)[1].lower() not in (".mp4", ".webm"):
            raise VisualizeError(f"--out must end in .mp4 or .webm, got {args.out!r}")
        problem = fsio.store_problem(args.store, local_only=True)
        if problem:
            raise VisualizeError(problem)
        model = None if args.model is None else registered_model(args.models_dir, args.model)
        with catalog.connect(args.store) as con:
            series = load_series(con, args.segment, args.camera, model)
        for note in series.notes:
            print(f"note: {note}", file=sys.stderr)
        n = write_video(series, args.out, args.png)
    except VideoError as exc:
        raise VisualizeError(exc) from None
    wrote = " and ".join(p for p in (args.out, args.png) if p)
    print(f"wrote {wrote}: {n} frames of {args.segment} ({args.camera})", file=sys.stderr)
    return 0
