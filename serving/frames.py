"""TFRecord bytes of consecutive Waymo ``Frame``s → the ETL's features and model instances.

The body is read with the project's reader (pipelines/waymo/reader.py, both CRCs checked) and
turned into ``frames``-table columns by the ETL's own stage function
(``pipelines.segment_columns.frames_columns``: records.py, then feature_store/features.py), so
the features of a whole segment file are exactly the ones ``drivecast etl`` stored for it. On a
slice of a file, the first frames are a run's start to these functions (accelerations 0, as
after any time break), as they would be for an ETL run over that slice.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipelines.segment_columns import SEGMENT_FIELDS, frames_columns
from pipelines.waymo.reader import iter_frames
from pipelines.waymo.records import SegmentRecords, camera_images
from pipelines.waymo.tfrecord import RecordError
from serving.inputs import Arrays
from serving.predictor import Predictor, smooth

SOURCE = "request body"
# Not features: where the ETL found the file (the request has no file).
_NOT_RETURNED = ("source",)


class FramesError(ValueError):
    """A body that is not consecutive Frames of one segment; names the record index."""


@dataclass
class ParsedFrames:
    """The request's frames in time order: records, frames-table columns, camera JPEGs."""

    segment: str
    records: SegmentRecords
    columns: dict[str, Any]
    jpegs: list[dict[str, bytes]]  # per frame in time order: camera -> JPEG

    @property
    def n_frames(self) -> int:
        return self.records.inputs.n_frames

    def rows(self) -> list[dict[str, Any]]:
        """One JSON-able object per frame; the ETL's NaN (e.g. no velocity) becomes null."""
        names = [k for k in self.columns if k not in _NOT_RETURNED]
        cols = {k: _json_column(self.columns[k]) for k in names}
        return [{k: cols[k][i] for k in names} for i in range(self.n_frames)]


def _json_value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [_json_value(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list):
        return [_json_value(x) for x in v]
    return v


def _json_column(values: Any) -> list[Any]:
    if isinstance(values, np.ndarray) and values.dtype.kind == "f":
        out = values.astype(object)
        out[~np.isfinite(values)] = None
        return out.tolist()
    return [_json_value(v) for v in values]


def parse_frames(body: bytes, tolerance_m: float, cameras: tuple[str, ...] = ()) -> ParsedFrames:
    """Parse ``body``; ``FramesError`` names the first bad record (framing, CRC, not a Frame,
    another segment's frame) or says the body holds none. ``cameras``: keep their JPEGs."""
    indexed = []
    jpegs_by_record: dict[int, dict[str, bytes]] = {}
    segment = None
    stream = io.BytesIO(body)
    try:
        for index, frame in iter_frames(stream, SOURCE, len(body), fields=SEGMENT_FIELDS):
            if segment is None:
                segment = frame.context.name
            elif frame.context.name != segment:
                raise FramesError(
                    f"record {index}: a frame of segment {frame.context.name!r} after frames of "
                    f"{segment!r}: send frames of one segment"
                )
            if cameras:
                jpegs_by_record[index] = dict(camera_images(frame, cameras))
            for image in frame.images:
                image.ClearField("image")
            indexed.append((index, frame))
    except RecordError as exc:
        raise FramesError(f"record {exc.index}: {exc.reason}") from exc
    try:
        records, columns = frames_columns(segment, indexed, tolerance_m, SOURCE)
    except Exception as exc:  # noqa: BLE001 (client data: a 400 naming the cause, never a 500)
        raise FramesError(
            f"the frames' features cannot be computed: {type(exc).__name__}: {exc}"
        ) from exc
    jpegs = [jpegs_by_record.get(int(r), {}) for r in records.record_index]
    return ParsedFrames(segment, records, columns, jpegs)


def windows(parsed: ParsedFrames, past: int, history: int, every: bool) -> list[np.ndarray]:
    """Frame rows (time order) of each instance to predict: the last frame's, or (``every``)
    each frame's with at least ``past`` frames of its run up to it. Each instance is up to
    ``history`` frames of one run, the frame predicted after last."""
    run = np.asarray(parsed.columns["run_index"])
    n = len(run)
    ends = range(n) if every else range(n - 1, n)
    out = []
    for t in ends:
        if t < 0:
            continue
        start = t
        while start > 0 and run[start - 1] == run[t] and t - start + 1 < history:
            start -= 1
        if t - start + 1 >= past:
            out.append(np.arange(start, t + 1))
    return out


def frames_arrays(
    parsed: ParsedFrames, p: Predictor, every: bool, preview_width: int | None
) -> tuple[list, Arrays]:
    """The windows to predict from parsed frames, as the predictor's arrays."""
    rows = windows(parsed, p.past, p.history, every)
    if not rows:
        raise FramesError(_too_short(np.asarray(parsed.columns["run_index"]), every, p))
    cols = parsed.columns
    series = np.stack([np.asarray(cols[n], np.float64) for n in p.inputs], axis=1)  # (T, F)
    for r in rows:
        bad = ~np.isfinite(series[r]).all(axis=0)
        if bad.any():
            names = [n for n, b in zip(p.inputs, bad, strict=True) if b]
            ts = int(cols["timestamp_micros"][r[-1]])
            raise FramesError(f"the window ending at {ts} has no finite value of {names}")
    x_raw = np.zeros((len(rows), p.past, len(p.inputs)), np.float32)
    by_length: dict[int, list[int]] = {}
    for i, r in enumerate(rows):
        by_length.setdefault(len(r), []).append(i)
    for _, idx in by_length.items():
        x_raw[idx] = smooth(np.stack([series[rows[i]] for i in idx]), p.recipe)
    arrays = Arrays(x_raw)
    if p.cameras:
        arrays = _frames_cameras(parsed, p, rows, arrays, preview_width)
    return rows, arrays


def _too_short(run: np.ndarray, every: bool, p: Predictor) -> str:
    """Why no window could be predicted: the frames of the last run (or, with ``every``, of the
    longest), against the whole request's frames and runs (a time gap or a repeated timestamp
    starts a run, feature_store.kinematics)."""
    _, sizes = np.unique(run, return_counts=True)
    which, n = (
        ("the longest run", int(sizes.max()))
        if every
        else ("the last run", int((run == run[-1]).sum()))
    )
    return (
        f"{which} has {n} frame{'' if n == 1 else 's'} (of the request's {len(run)} frames, in "
        f"{len(sizes)} run{'' if len(sizes) == 1 else 's'}): {p.name} needs at least {p.past}"
    )


def _frames_cameras(
    parsed: ParsedFrames, p: Predictor, rows: list, arrays: Arrays, preview_width: int | None
) -> Arrays:
    if p.images_unavailable or (p.encode is None and "emb" in p.model_inputs):
        raise FramesError(f"this server cannot embed images for {p.name}: {p.images_unavailable}")
    need = sorted({int(t) for r in rows for t in r[-p.past :]})
    if "img" in p.model_inputs:
        need = sorted({int(r[-1]) for r in rows})
    jpegs, names = [], []
    for t in need:
        for cam in p.cameras:
            if cam not in parsed.jpegs[t]:
                raise FramesError(f"frame {t} (time order) has no {cam} camera image")
            jpegs.append(parsed.jpegs[t][cam])
            names.append(f"frame {t} {cam}")
    try:
        if "img" in p.model_inputs:
            img = p.decode_front(jpegs, names, preview_width)
            arrays.img = img[[need.index(int(r[-1])) for r in rows]]
            return arrays
        vec = p.encode(jpegs, names).reshape(len(need), len(p.cameras), -1)  # (M, C, D)
    except ValueError as exc:  # ImageDecodeError
        raise FramesError(str(exc)) from exc
    pos = {t: i for i, t in enumerate(need)}
    arrays.emb = np.stack([vec[[pos[int(t)] for t in r[-p.past :]]] for r in rows])
    return arrays
