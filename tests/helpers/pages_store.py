"""A tiny store for the browser view's tests (tests/serving/test_pages*.py), built once per
session: one training and one validation segment of ``N_FRAMES`` frames with a FRONT camera
(the real ETL, previews only), dead letters (one naming the training segment, one naming no
segment), and the evaluations of three model versions on the validation segment, written into
the store's ``predictions`` table as ``drivecast evaluate`` writes them
(training.evaluate.write_predictions), each off the true value by a known amount, so every MAE
the pages show is known.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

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
    from feature_store import catalog
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.dead_letters import write_letters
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
        write_letters(store, name, [dict(zip(cols, row, strict=True))])
    _write_predictions(store, segments["validation"])
    return PagesWorld(root, store, models, str(root / "cache"), segments)


def _write_predictions(store: str, segment: str) -> None:
    """One evaluation per model version: every window of the segment, horizons 1..5, both
    targets, ``predicted = actual + offset`` (the offset's sign alternating by horizon)."""
    import numpy as np

    from feature_store import catalog
    from training.evaluate import Evaluation, write_predictions

    with catalog.connect(store) as con:
        f = con.execute(
            "SELECT frame_index, timestamp_micros, accel_long_mps2, accel_lat_mps2 FROM frames "
            "WHERE segment = ? ORDER BY frame_index",
            [segment],
        ).fetchnumpy()
    last = np.arange(HISTORY - 1, N_FRAMES - FUTURE)  # (W,) each window's last observed frame
    horizon = np.arange(1, FUTURE + 1)  # (P,)
    true = np.stack([f[t][last[:, None] + horizon] for t in TARGETS], axis=2)  # (W, P, K)
    sign = ((-1.0) ** horizon)[None, :, None]
    for model, versions in OFFSETS.items():
        for version, offset in versions.items():
            ev = Evaluation(model=model, version=version, dataset_id="ds0",
                            target_names=list(TARGETS), pred=true + offset * sign, true=true,
                            segment=np.full(len(last), segment, object),
                            timestamp_micros=f["timestamp_micros"][last].astype(np.int64),
                            frame_index=f["frame_index"][last].astype(np.int32))  # fmt: skip
            write_predictions(store, ev)


def pages_app(world: PagesWorld, **settings):
    """The serving app of ``world``'s store (no model served)."""
    from serving.app import create_app
    from serving.settings import Settings

    s = Settings(store=world.store, models_dir=world.models, cache_dir=world.cache, **settings)
    return create_app(s)


def build_womd(root: Path) -> tuple[PagesWorld, str]:
    """A store of one synthetic WOMD scenario ETL'd with ``--followers all`` (no images:
    the Motion dataset has none) and one of its follower segments, ``<scenario>/<track>``."""
    from feature_store import catalog
    from pipelines import etl
    from pipelines.config import ETLConfig
    from pipelines.synthetic.writer import write_world

    write_world(root / "world", splits=("training",), layout="womd", tars=1,
                segments_per_tar=1, frames=30, seed=11, image_width=64,
                cameras="FRONT")  # fmt: skip
    store = str(root / "store")
    shards = [str(p) for p in (root / "world").glob("training.tfrecord-*")]
    etl.run(ETLConfig(input=shards, store=store, cameras="none", previews=False,
                      followers="all"))  # fmt: skip
    with catalog.connect(store) as con:
        segments = dict(con.execute("SELECT split, any_value(segment) FROM frames GROUP BY 1")
                        .fetchall())  # fmt: skip
        (follower,) = con.execute(
            "SELECT min(segment) FROM frames WHERE contains(segment, '/')"
        ).fetchone()
    world = PagesWorld(root, store, str(root / "models"), str(root / "cache"), segments)
    return world, follower
