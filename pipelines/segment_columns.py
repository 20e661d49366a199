"""A segment's records as the ``frames`` table's columns: a pure function, without Beam.

The ETL's segment stage (pipelines/segment_stage.py) writes these columns; the server computes
the same for the frames a client posts (serving/frames.py), so the two cannot drift apart:
records.py decodes the frames, feature_store/features.py computes every feature.
"""

from __future__ import annotations

import numpy as np

from feature_store import schema
from feature_store.features import FeatureParams, segment_features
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
    }
    rows["pose"] = list(rows["pose"])
    return rows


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
