"""The ``runs`` table: one row per retraining cycle, one Parquet file per run in the store.

A cycle writes its row when it starts (status ``running``) and again when it ends, each time
the whole file replaced atomically (feature_store/store.py), so ``drivecast sql "SELECT * FROM
runs"`` and ``drivecast runs list`` always see complete rows. A cycle killed before its end
leaves its ``running`` row; the next cycle (holding the cycle lock, so the killed one is surely
gone) rewrites it as ``failed``, naming the step it was in.
"""

from __future__ import annotations

import json
import secrets
import time
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

from feature_store import fsio
from feature_store.schema import RUNS

LOCK_WAIT_S = 60.0  # how long a row's write waits for an ETL holding the store
OK, SKIPPED, FAILED, RUNNING = "ok", "skipped", "failed", "running"
PROMOTED, REJECTED = "promoted", "rejected"


def new_run_id() -> str:
    """``<UTC start, to the millisecond>Z-<6 hex digits>``: sorts by start time (two cycles
    in one second too), never repeats."""
    now = datetime.now(UTC)
    return f"{now:%Y%m%dT%H%M%S}.{now.microsecond // 1000:03d}Z-{secrets.token_hex(3)}"


@dataclass
class Run:
    """One row of the ``runs`` table (feature_store/schema.py says what each column means)."""

    run_id: str
    trigger: str
    started_at: str
    config_json: str
    code_version: str
    ended_at: str | None = None
    seconds: float | None = None
    segments_added: int = 0
    frames_added: int = 0
    embeddings_added: int = 0
    dataset_id: str = ""
    challengers: str = ""
    champion_before: str = ""
    champion_after: str = ""
    champion_mae_mps2: float | None = None
    best_mae_mps2: float | None = None
    decision: str = ""
    reason: str = ""
    status: str = RUNNING
    error: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    steps: dict[str, float] = field(default_factory=dict)
    _t0: float = field(default_factory=time.monotonic, repr=False)

    def row(self) -> dict[str, Any]:
        """The row as the table's columns."""
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        d["metrics_json"] = json.dumps(d.pop("metrics"), sort_keys=True, default=float)
        d["steps_json"] = json.dumps(d.pop("steps"), sort_keys=True)
        return d

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> Run:
        d = dict(row)
        d["metrics"] = json.loads(d.pop("metrics_json") or "{}")
        d["steps"] = json.loads(d.pop("steps_json") or "{}")
        return cls(**d)

    def finish(self, status: str) -> None:
        """Set the status, the end time and the wall time."""
        self.status = status
        self.ended_at = fsio.utc_now()
        self.seconds = round(time.monotonic() - self._t0, 3)


def write_run(store: str, run: Run) -> str:
    """Write (replace) the row of ``run``; waits up to ``LOCK_WAIT_S`` for an ETL holding the
    store (its start-up removes temporary files, a row's among them). Returns the file."""
    from feature_store import store as fstore

    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            with fstore.store_lock(store):
                return fstore.write_table(
                    store, RUNS, run.run_id, {k: [v] for k, v in run.row().items()}
                )
        except fstore.StoreBusy:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def read_runs(store: str) -> list[Run]:
    """Every run of the store, oldest first (an unreadable file is left out)."""
    from feature_store import fsio
    from feature_store import store as fstore

    out = []
    for path in fstore.table_files(store, RUNS) if fsio.isdir(store) else []:
        try:
            rows = fsio.read_table(path, schema=RUNS.arrow_schema()).to_pylist()
        except (OSError, ValueError):
            continue
        out.extend(Run.from_row(r) for r in rows)
    return sorted(out, key=lambda r: r.run_id)


def considered_datasets(runs: list[Run]) -> set[str]:
    """Dataset ids a finished cycle has already judged (promoted or rejected on)."""
    return {r.dataset_id for r in runs if r.status == OK and r.dataset_id}
