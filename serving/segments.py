"""What the browser view shows of the store: its segments, each model's error on them, and one
segment's objects and rows. Queries on a catalog connection (feature_store.catalog.connect).

The ``predictions`` table (feature_store/schema.py: one row per model version, window, horizon
and target, with ``predicted`` and the true value ``actual``) holds what ``drivecast train`` and
``drivecast evaluate`` wrote; while it has no rows there are no errors to show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import duckdb
import pyarrow as pa

from feature_store import schema
from serving.visualize import TARGETS

PREDICTIONS = schema.PREDICTIONS.name
ROLLOUTS = schema.ROLLOUTS.name
# What a segment page overlays of each rollout (drivecast simulate): simulated and logged.
ROLLOUT_SERIES = ("speed_mps", "logged_speed_mps", "gap_m", "logged_gap_m")
# The objects table of a segment page: (column, heading, unit).
OBJECT_COLUMNS = (
    ("object_id", "id", ""),
    ("type", "type", ""),
    ("center_x_m", "x", "m"),
    ("center_y_m", "y", "m"),
    ("length_m", "length", "m"),
    ("width_m", "width", "m"),
    ("heading_rad", "heading", "rad"),
    ("speed_x_mps", "speed x", "m/s"),
    ("speed_y_mps", "speed y", "m/s"),
    ("num_lidar_points_in_box", "lidar points", ""),
)
BOX_COLUMNS = ("x0", "y0", "x1", "y1")


@dataclass(frozen=True)
class Segment:
    """One row of the segment list. ``front_share``: the fraction of frames with a front car
    (corrected detector); None for a segment that has only dead letters."""

    segment: str
    split: str | None
    time_of_day: str | None
    weather: str | None
    location: str | None
    frames: int
    front_share: float | None
    dead_letters: int


def view_columns(con: duckdb.DuckDBPyConnection, name: str) -> list[str]:
    """The columns of view ``name``, in order."""
    rows = con.execute(
        "SELECT column_name FROM information_schema.columns WHERE table_name = ? "
        "ORDER BY ordinal_position",
        [name],
    ).fetchall()
    return [r[0] for r in rows]


_SEGMENTS_SQL = """
    WITH f AS (
        SELECT segment, any_value(split) AS split, any_value(time_of_day) AS tod,
               any_value(weather) AS weather, any_value(location) AS location,
               count(*) AS frames, avg(CAST(front_found AS DOUBLE)) AS front_share
        FROM frames {where} GROUP BY segment),
    d AS (SELECT segment, count(*) AS n FROM dead_letters
          WHERE segment IS NOT NULL AND segment <> '' {and_where} GROUP BY segment)
    SELECT coalesce(f.segment, d.segment), f.split, f.tod, f.weather, f.location,
           coalesce(f.frames, 0), f.front_share, coalesce(d.n, 0)
    FROM f FULL OUTER JOIN d ON f.segment = d.segment
    ORDER BY f.split NULLS LAST, 1"""


def segments(con: duckdb.DuckDBPyConnection) -> tuple[list[Segment], int]:
    """Every segment of the store, by split and name, and the number of dead letters that name
    no segment (a file that could not be read at all)."""
    rows = con.execute(_SEGMENTS_SQL.format(where="", and_where="")).fetchall()
    (orphans,) = con.execute(
        "SELECT count(*) FROM dead_letters WHERE segment IS NULL OR segment = ''"
    ).fetchone()
    return [Segment(*r) for r in rows], int(orphans)


def segment(con: duckdb.DuckDBPyConnection, name: str) -> Segment | None:
    """The row of segment ``name``, or None when it has no frames in the store."""
    sql = _SEGMENTS_SQL.format(where="WHERE segment = $name", and_where="AND segment = $name")
    rows = con.execute(sql, {"name": name}).fetchall()
    return Segment(*rows[0]) if rows and rows[0][5] else None


def version_key(version: str) -> tuple[int, int | str]:
    """Versions in registry order: numbers by value, names (``v0003``) by text."""
    return (0, int(version)) if version.isdigit() else (1, version)


def model_versions(con: duckdb.DuckDBPyConnection, segment: str | None = None) -> list[str]:
    """``NAME:VERSION`` of every model version with predictions (for ``segment`` when given),
    by name, each model's newest version first."""
    where, params = ("WHERE segment = ?", [segment]) if segment is not None else ("", [])
    found = con.execute(
        f"SELECT DISTINCT model, CAST(version AS VARCHAR) FROM {PREDICTIONS} {where}", params
    ).fetchall()
    by_model: dict[str, list[str]] = {}
    for m, v in found:
        by_model.setdefault(m, []).append(v)
    return [f"{m}:{v}" for m in sorted(by_model)
            for v in sorted(by_model[m], key=version_key, reverse=True)]  # fmt: skip


def newest_versions(con: duckdb.DuckDBPyConnection) -> list[str]:
    """``NAME:VERSION`` of each model's newest version with predictions, by name."""
    newest: dict[str, str] = {}
    for mv in model_versions(con):
        newest.setdefault(mv.split(":", 1)[0], mv)
    return list(newest.values())


def errors(
    con: duckdb.DuckDBPyConnection,
) -> tuple[list[str], dict[str, dict[str, dict[str, float]]]]:
    """Each model's newest version (``NAME:VERSION``) and its mean absolute errors by segment:
    segment -> model version -> axis (``x``, ``y``: the paper's two accelerations, from the
    targets of serving.visualize.TARGETS) -> MAE in m/s^2 over every horizon predicted."""
    columns = newest_versions(con)
    if not columns:
        return [], {}
    axis_of = [(t, axis) for axis, targets in TARGETS.items() for t in targets]
    case = " ".join(f"WHEN '{t}' THEN '{axis}'" for t, axis in axis_of)
    rows = con.execute(
        f"""SELECT segment, model || ':' || CAST(version AS VARCHAR) AS mv,
                   CASE target {case} END AS axis, avg(abs(predicted - actual))
            FROM {PREDICTIONS}
            WHERE model || ':' || CAST(version AS VARCHAR) IN (SELECT unnest(?))
              AND target IN (SELECT unnest(?))
              AND isfinite(predicted) AND isfinite(actual)
            GROUP BY ALL""",
        [columns, [t for t, _ in axis_of]],
    ).fetchall()
    out: dict[str, dict[str, dict[str, float]]] = {}
    for segment, mv, axis, mae in rows:
        if mae is not None and math.isfinite(mae):
            out.setdefault(segment, {}).setdefault(mv, {})[axis] = float(mae)
    return columns, out


def objects_by_frame(
    con: duckdb.DuckDBPyConnection, segment: str, camera: str
) -> dict[int, list[list[Any]]]:
    """frame index -> the frame's objects, nearest first: the ``OBJECT_COLUMNS`` values, then
    the object's box in ``camera`` (full-image pixels, ``BOX_COLUMNS``; None where it is not
    in that camera's image)."""
    cols = ", ".join(f"o.{c}" for c, _, _ in OBJECT_COLUMNS)
    box = ", ".join(f"b.{c}" for c in BOX_COLUMNS)
    rows = con.execute(
        f"""SELECT o.frame_index, {cols}, {box}
            FROM objects o LEFT JOIN camera_boxes b
              ON b.segment = o.segment AND b.timestamp_micros = o.timestamp_micros
             AND b.label_id = o.object_id AND b.camera = ?
            WHERE o.segment = ?
            ORDER BY o.frame_index, o.center_x_m * o.center_x_m + o.center_y_m * o.center_y_m,
                     o.object_id""",
        [camera, segment],
    ).fetchall()
    out: dict[int, list[list[Any]]] = {}
    for frame, *values in rows:
        out.setdefault(int(frame), []).append([_plain(v) for v in values])
    return out


def _plain(value: Any) -> Any:
    """A value as JSON data: floats rounded to centimetres, NaN as None."""
    if isinstance(value, float):
        return round(value, 2) if math.isfinite(value) else None
    return value


def rollouts(con: duckdb.DuckDBPyConnection, segment: str) -> list[dict[str, Any]]:
    """The closed-loop replays of ``segment``'s events (the ``rollouts`` table, written by
    ``drivecast simulate``): one entry per model version, dataset and event, its steps' frame
    indices and ``ROLLOUT_SERIES`` (m/s, m bumper to bumper; NaN as None), by model."""
    cols = ", ".join(f"r.{c}" for c in ROLLOUT_SERIES)
    rows = con.execute(
        f"SELECT r.model, CAST(r.version AS VARCHAR), r.dataset_id, r.event, f.frame_index, "
        f"{cols} FROM {ROLLOUTS} r JOIN frames f ON f.segment = r.segment AND "
        "f.timestamp_micros = r.timestamp_micros WHERE r.segment = ? "
        "ORDER BY r.model, r.version, r.dataset_id, r.event, r.step",
        [segment],
    ).fetchall()
    out: dict[tuple, dict[str, Any]] = {}
    for model, version, dataset_id, event, frame, *values in rows:
        key = (model, version, dataset_id, event)
        entry = out.setdefault(key, {"model": f"{model}:{version}", "dataset_id": dataset_id,
                                     "event": event, "frame_index": [],
                                     **{c: [] for c in ROLLOUT_SERIES}})  # fmt: skip
        entry["frame_index"].append(frame)
        for c, v in zip(ROLLOUT_SERIES, values, strict=True):
            entry[c].append(v if v is not None and math.isfinite(v) else None)
    return list(out.values())


def segment_tables(con: duckdb.DuckDBPyConnection) -> list[str]:
    """The views with a ``segment`` column, whose rows a segment page offers to download."""
    rows = con.execute(
        "SELECT DISTINCT table_name FROM information_schema.columns WHERE column_name = "
        "'segment' ORDER BY 1"
    ).fetchall()
    return [r[0] for r in rows]


def segment_rows(con: duckdb.DuckDBPyConnection, table: str, segment: str) -> pa.Table:
    """The rows of ``segment`` in view ``table`` (one of ``segment_tables``; KeyError else)."""
    if table not in segment_tables(con):
        raise KeyError(table)
    order = [c for c in ("frame_index", "timestamp_micros") if c in view_columns(con, table)]
    sql = f'SELECT * FROM "{table}" WHERE segment = ?'
    if order:
        sql += " ORDER BY " + ", ".join(order)
    return con.sql(sql, params=[segment]).to_arrow_table()
