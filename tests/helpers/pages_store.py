"""A tiny store for the browser view's tests (tests/serving/test_pages*.py), built once per
session: one training and one validation segment of ``N_FRAMES`` frames with a FRONT camera
(the real ETL, previews only), dead letters (one naming the training segment, one naming no
segment), and ``predictions`` files of three model versions on the validation segment in the
layout ``drivecast evaluate`` writes (``predictions/dataset_id=.../model=.../VERSION.parquet``),
each off the true value by a known amount, so every MAE the pages show is known.

Until ``predictions`` is declared in feature_store/schema.py the catalog has no view of it;
``with_predictions`` adds one over those files to the pages' connection (a dependency
override), and does nothing once the catalog has its own.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

N_FRAMES = 20
HISTORY, FUTURE = 10, 5
TARGETS = ("accel_long_mps2", "accel_lat_mps2")
# model -> version -> how far every prediction is off the true value (m/s^2): its MAE.
OFFSETS = {"lstm_12": {"v0001": 0.3, "v0002": 0.1}, "idm": {"v0001": 0.5}}


@dataclass(frozen=True)
class PagesWorld:
    root: Path
    store: str
    models: str
    cache: str
    segments: dict[str, str]  # split -> segment

    @property
    def test_segment(self) -> str:
        return self.segments["validation"]


def build(root: Path) -> PagesWorld:
    """Write the world's tars, run the ETL, add dead letters and predictions."""
    from drivecast.config import ETLConfig
    from feature_store import catalog
    from feature_store import store as fs
    from pipelines import etl
    from pipelines.synthetic.writer import write_world

    write_world(root / "world", tars=1, segments_per_tar=1, frames=N_FRAMES, seed=7,
                image_width=320, cameras="FRONT")  # fmt: skip
    store, models = str(root / "store"), str(root / "models")
    os.makedirs(models)
    etl.run(ETLConfig(input=[str(root / "world" / "*.tar")], store=store, cameras="none",
                      preview_width=160))  # fmt: skip
    with catalog.connect(store) as con:
        segments = dict(con.execute("SELECT split, any_value(segment) FROM frames GROUP BY 1")
                        .fetchall())  # fmt: skip
    cols = ("source", "record_index", "segment", "stage", "reason")
    letters = [("training_0000.tar", 3, segments["training"], "parse", "not a Frame"),
               ("broken.tar", -1, None, "list", "not a readable tar")]  # fmt: skip
    for name, row in zip(("training-letters", "broken"), letters, strict=True):
        fs.write_dead_letters(store, name, {c: [v] for c, v in zip(cols, row, strict=True)})
    _write_predictions(store, segments["validation"])
    return PagesWorld(root, store, models, str(root / "cache"), segments)


def _write_predictions(store: str, segment: str) -> None:
    """One file per model version: every window of the segment, horizons 1..5, both targets,
    ``predicted = actual + offset`` (the offset's sign alternating by horizon)."""
    from feature_store import catalog

    with catalog.connect(store) as con:
        f = con.execute(
            "SELECT frame_index, timestamp_micros, accel_long_mps2, accel_lat_mps2 FROM frames "
            "WHERE segment = ? ORDER BY frame_index",
            [segment],
        ).fetchnumpy()
    for model, versions in OFFSETS.items():
        for version, offset in versions.items():
            rows: dict[str, list] = {k: [] for k in ("version", "segment", "timestamp_micros",
                                                     "frame_index", "horizon", "target",
                                                     "predicted", "actual")}  # fmt: skip
            for last in range(HISTORY - 1, N_FRAMES - FUTURE):
                for h in range(1, FUTURE + 1):
                    for target in TARGETS:
                        actual = float(f[target][last + h])
                        rows["version"].append(version)
                        rows["segment"].append(segment)
                        rows["timestamp_micros"].append(int(f["timestamp_micros"][last]))
                        rows["frame_index"].append(int(f["frame_index"][last]))
                        rows["horizon"].append(h)
                        rows["target"].append(target)
                        rows["predicted"].append(actual + offset * (-1) ** h)
                        rows["actual"].append(actual)
            folder = Path(store, "predictions", "dataset_id=ds0", f"model={model}")
            folder.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(rows), folder / f"{version}.parquet")


def add_predictions_view(con: duckdb.DuckDBPyConnection, store: str) -> None:
    """A ``predictions`` view over the store's files, where the catalog has none yet."""
    from serving.segments import has_view

    if not has_view(con, "predictions"):
        glob = os.path.join(store, "predictions", "**", "*.parquet")
        con.execute(f"CREATE VIEW predictions AS SELECT * FROM read_parquet('{glob}', "
                    "hive_partitioning = true, union_by_name = true)")  # fmt: skip


def with_predictions(store: str) -> Callable[[], Iterator[duckdb.DuckDBPyConnection]]:
    """An override of serving.routes.pages.store_connection that has ``predictions``."""
    from feature_store import catalog

    def connection() -> Iterator[duckdb.DuckDBPyConnection]:
        con = catalog.connect(store)
        add_predictions_view(con, store)
        try:
            yield con
        finally:
            con.close()

    return connection


def pages_app(world: PagesWorld, **settings):
    """The serving app of ``world``'s store (no model served), its pages seeing predictions."""
    from serving.app import create_app
    from serving.routes import pages
    from serving.settings import Settings

    s = Settings(store=world.store, models_dir=world.models, cache_dir=world.cache, **settings)
    app = create_app(s)
    app.dependency_overrides[pages.store_connection] = with_predictions(world.store)
    return app
