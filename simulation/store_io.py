"""What a replay reads from the store (the events' logged frames) and writes into it (the
``rollouts`` table)."""

from __future__ import annotations

import time

import numpy as np
import pyarrow as pa

from feature_store import catalog, schema
from feature_store import store as fstore
from feature_store.views import ident, literal
from simulation.events import dropouts, find_events
from simulation.replay import LOGGED_COLUMNS, EventData, Rollout

LOCK_WAIT_S = 60.0  # how long a rollouts write waits for an ETL holding the store
_KEYS = ("segment", "timestamp_micros", "frame_index", "run_index", "dt_s", "front_found",
         "front_id")  # fmt: skip


def load_events(
    store: str, segments: list[str], inputs: list[str], min_event_s: float, min_frames: int
) -> list[EventData]:
    """Every event (simulation/events.py) of ``segments``' frames in the store, in segment
    and time order, with the logged ``inputs`` columns (raw, float64) and those the replay
    reads (``LOGGED_COLUMNS``)."""
    if not segments:
        return []
    values = list(dict.fromkeys([*LOGGED_COLUMNS, *inputs]))
    cols = ", ".join(ident(c) for c in dict.fromkeys([*_KEYS, *values]))
    where = ", ".join(literal(s) for s in sorted(segments))
    table = catalog.query(
        store, f"SELECT {cols} FROM frames WHERE segment IN ({where}) "
        "ORDER BY segment, timestamp_micros",
    )  # fmt: skip
    seg = np.asarray(table.column("segment").to_pylist(), dtype=object)
    data = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    out: list[EventData] = []
    for name in dict.fromkeys(seg):
        rows = np.flatnonzero(seg == name)
        d = {c: v[rows] for c, v in data.items()}
        events = find_events(
            str(name), d["timestamp_micros"], d["run_index"], d["front_found"],
            d["front_id"], d["front_gap_m"], min_event_s, min_frames,
        )  # fmt: skip
        for e in events:
            s = slice(e.first, e.last + 1)
            cols = {c: np.asarray(d[c][s], np.float64) for c in values}
            out.append(
                EventData(
                    e,
                    np.asarray(d["timestamp_micros"][s], np.int64),
                    np.asarray(d["dt_s"][s], np.float64),
                    bridge(cols, dropouts(d["front_found"], d["front_id"], e)),
                )
            )
    return out


def bridge(columns: dict[str, np.ndarray], lost: np.ndarray) -> dict[str, np.ndarray]:
    """``columns`` with the front car's (``front_*``) linearly interpolated over the frames
    ``lost`` ``(n,)`` where the detector dropped it, and ``front_found`` 1 there."""
    if not lost.any():
        return columns
    out = dict(columns)
    at, known = np.flatnonzero(lost), np.flatnonzero(~lost)
    for c, v in columns.items():
        if c.startswith("front_"):
            v = v.copy()
            v[at] = 1.0 if c == "front_found" else np.interp(at, known, v[known])
            out[c] = v
    return out


def rollout_rows(rollouts: list[Rollout], model: str, version: str, dataset_id: str) -> pa.Table:
    """The ``rollouts`` table's rows of one model version's replay (event = its position)."""
    parts: dict[str, list[np.ndarray]] = {c: [] for c in schema.ROLLOUTS.names}
    for i, r in enumerate(rollouts):
        n = r.steps
        parts["model"].append(np.full(n, model, dtype=object))
        parts["version"].append(np.full(n, version, dtype=object))
        parts["dataset_id"].append(np.full(n, dataset_id, dtype=object))
        parts["event"].append(np.full(n, i, np.int32))
        parts["segment"].append(np.full(n, r.event.segment, dtype=object))
        parts["step"].append(np.arange(n, dtype=np.int32))
        for c in schema.ROLLOUTS.names[6:]:
            parts[c].append(np.asarray(getattr(r, c)))
    return pa.table({c: pa.array(np.concatenate(v) if v else []) for c, v in parts.items()}).cast(
        pa.schema([c.field() for c in schema.ROLLOUTS.columns])
    )


def write_rollouts(store: str, rows: pa.Table, model: str, version: str, dataset_id: str,
                   meta: dict) -> str:  # fmt: skip
    """Write one model version's rollouts on ``dataset_id`` as one file of the table
    (replacing an earlier replay of the same version on the same dataset); its path."""
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            with fstore.store_lock(store):
                parts = {"dataset_id": dataset_id, "model": model}
                return fstore.write_table(store, schema.ROLLOUTS, version, rows, parts, meta)
        except fstore.StoreBusy:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def free_road_speeds(store: str, segments: list[str]) -> np.ndarray:
    """``(n,)`` float64 logged ``speed_long_mps`` (m/s) of ``segments``' frames with no front car
    (``front_found`` false): where a car drives at the speed it wants (the IDM's ``v0``); every
    frame's speed when the segments have no such frame."""
    if not segments:
        return np.zeros(0)
    where = ", ".join(literal(s) for s in sorted(segments))
    table = catalog.query(
        store, f"SELECT speed_long_mps AS v, front_found AS f FROM frames WHERE segment IN "
        f"({where}) AND speed_long_mps IS NOT NULL",
    )  # fmt: skip
    v = table.column("v").to_numpy(zero_copy_only=False).astype(np.float64)
    free = ~table.column("f").to_numpy(zero_copy_only=False).astype(bool)
    return v[free] if free.any() else v
