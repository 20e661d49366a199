"""A small store for the replay tests, built once per session by the real ETL, and `--quick`
models trained on it by the real trainer, in one registry.

Three training and three validation segments of 199 frames (20 s, the synthetic world's
default length), FRONT previews only, no embeddings; ``persist``, ``zero``, ``idm`` and
``lstm_12`` of the corrected recipe, the camera model ``cnn``, and an ``nn`` of the paper
recipe.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world

torch.set_num_threads(1)

MIN_EVENT_S = 5.0  # the tests' events: shorter than the default, so the small world has several


@pytest.fixture(scope="session")
def sim_store(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("sim_store")
    write_world(root / "world", tars=1, segments_per_tar=3, frames=199, seed=0, image_width=160,
                cameras="FRONT")  # fmt: skip
    tars = sorted(str(p) for p in Path(root / "world").glob("*.tar"))
    store = str(root / "store")
    etl.run(ETLConfig(input=tars, store=store, cameras="none", preview_width=160))
    return store


@pytest.fixture(scope="session")
def sim_models(sim_store, tmp_path_factory) -> str:
    """The registry of the quick models (module docstring)."""
    from training.config import TrainingConfig
    from training.session import TrainingSession

    models = str(tmp_path_factory.mktemp("sim_models"))
    for recipe, names in (("corrected", ("persist", "zero", "idm", "lstm_12", "cnn")),
                          ("paper", ("nn",))):  # fmt: skip
        # cnn reads the FRONT preview, here through a small random ResNet (no download).
        cfg = TrainingConfig(store=sim_store, models_dir=models, quick=True, threads=1,
                             recipe=recipe, embedding_model="resnet18", weights="random",
                             image_size=32)  # fmt: skip
        TrainingSession(cfg).train_all(names)
    return models
