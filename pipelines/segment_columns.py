"""A segment's records as the ``frames`` table's columns: a pure function, without Beam.

The ETL's segment stage (pipelines/segment_stage.py) writes these columns; the server computes
the same for the frames a client posts (serving/frames.py), so the two cannot drift apart:
records.py decodes the frames, feature_store/features.py computes every feature.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from feature_store import schema
from feature_store.features import FeatureParams, segment_features, signal_features
from pipelines.waymo.records import SegmentRecords, frames_to_records

# Top-level Frame fields a segment's columns need; lidar and the rest are cut before parsing.
SEGMENT_FIELDS = ("context", "timestamp_micros", "pose", "images", "laser_labels")


def frame_rows(segment: str, source: str, records: SegmentRecords, tolerance_m: float) -> dict:
    """The ``frames`` table's columns (all but the ``split`` partition) of a segment's records,
    in time order. The ETL writes these; the server computes the same for frames it is sent."""
    t = records.inputs.n_frames
    features = segment_features(records.inputs, FeatureParams(tolerance_m=tolerance_m))
    rows = {
        schema.SEGMENT.name: [segment] * t,
        schema.TIMESTAMP.name: records.inputs.timestamp_micros,
        schema.FRAME_INDEX.name: np.arange(t, dtype=np.int32),
        schema.SOURCE.name: [source] * t,
        **{k: [v] * t for k, v in records.context.items()},
        **records.frame_columns,
        **features,
        **{
            name: _nullable(values, pa.types.is_integer(schema.FRAMES.column(name).type))
            for name, values in signal_features(records.inputs, records.signals).items()
        },
    }
    rows["pose"] = list(rows["pose"])
    return rows


def signal_rows(segment: str, records: SegmentRecords) -> dict:
    """The ``signals`` table's columns (all but ``split``) of a motion scenario's records."""
    sig = records.signals
    n = 0 if sig is None else len(sig.lane_id)
    point = np.zeros((0, 3)) if sig is None else np.asarray(sig.stop_point, dtype=float)
    empty = np.zeros(0, dtype=np.int64)
    return {
        schema.SEGMENT.name: [segment] * n,
        schema.TIMESTAMP.name: empty if sig is None else sig.timestamp_micros,
        "lane_id": empty if sig is None else sig.lane_id,
        "state": (empty if sig is None else sig.state).astype(np.int32),
        "stop_point_x_m": point[:, 0],
        "stop_point_y_m": point[:, 1],
        "stop_point_z_m": point[:, 2],
    }


def _nullable(values: np.ndarray, integer: bool) -> np.ndarray:
    """A feature's NaNs as None, so that the store writes NULL (a quantity that does not
    exist, never a number); an object array, which the server's JSON also reads as null."""
    values = np.asarray(values, dtype=float)
    missing = np.isnan(values)
    filled = np.where(missing, 0.0, values)
    out = (filled.astype(np.int64) if integer else filled).astype(object)
    out[missing] = None
    return out


def frames_columns(
    segment: str, indexed, tolerance_m: float, source: str
) -> tuple[SegmentRecords, dict]:
    """``(record_index, Frame)`` pairs of one segment → its records and ``frames`` columns.

    Raises ValueError naming the record when a frame cannot enter the store (the ETL instead
    dead-letters such frames, one by one)."""
    records = frames_to_records(segment, indexed)
    if records.rejected:
        index, reason = min(records.rejected.items())
        raise ValueError(f"record {index}: {reason}")
    return records, frame_rows(segment, source, records, tolerance_m)
