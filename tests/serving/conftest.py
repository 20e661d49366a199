"""A tiny store and registry for the serving tests, built once per session.

One training and one validation (test) segment of 40 frames with a FRONT camera (160 px),
embedded by the real ETL with a seeded random resnet18, so camera models use the ETL's vectors
and the server can embed camera JPEGs with the same code. Quick models, trained with training's
documented Python API (``TrainingSession(TrainingConfig(...)).train(name)``, what ``drivecast train
--quick`` runs), which also writes each one's test predictions into the store's
``predictions`` table: lstm_12 (twice, train seeds 0 and 1, for champion swaps), lightgbm, idm,
persist (a trivial baseline), lstm_front, cnn (the FRONT image), and an lstm_12 of the paper
recipe (which the server must refuse). Servers are uvicorn on a free loopback port, in a
thread of the test process (tests/helpers/serving_server.py).
"""

from __future__ import annotations

import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from serving_server import pinned, running, serving, settings_for

from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world

torch.set_num_threads(1)


@dataclass(frozen=True)
class World:
    root: Path
    store: str
    models: str
    entries: dict  # label -> training.registry.Entry

    def tars(self) -> list[Path]:
        return sorted((self.root / "world").glob("*.tar"))

    def segments(self) -> list[str]:
        """Every segment of the world (training and validation)."""
        out = []
        for tar in self.tars():
            with tarfile.open(tar) as tf:
                out += [m.name.split("segment-")[1].split("_with")[0] for m in tf.getmembers()
                        if m.name.endswith(".tfrecord")]  # fmt: skip
        return sorted(out)

    def segment_file(self, segment: str) -> bytes:
        """The bytes of one segment's tfrecord member, from its tar."""
        for tar in self.tars():
            with tarfile.open(tar) as tf:
                for m in tf.getmembers():
                    if segment in m.name and m.name.endswith(".tfrecord"):
                        return tf.extractfile(m).read()
        raise KeyError(segment)


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    from pipelines import etl
    from training.config import TrainingConfig
    from training.session import TrainingSession

    root = tmp_path_factory.mktemp("serve")
    write_world(root / "world", tars=1, segments_per_tar=1, frames=40, seed=3, image_width=160,
                cameras="FRONT")  # fmt: skip
    store, models = str(root / "store"), str(root / "models")
    tars = [str(p) for p in sorted((root / "world").glob("*.tar"))]
    etl.run(ETLConfig(input=tars, store=store, cameras="FRONT", embedding_model="resnet18",
                      weights="random", preview_width=160))  # fmt: skip

    def options(**kw):
        return TrainingConfig(store=store, models_dir=models, quick=True, threads=1, **kw)

    # The paper model first: "lstm_12" (its newest version) is then a corrected one.
    entries = {"paper": TrainingSession(options(recipe="paper")).train("lstm_12")}
    s = TrainingSession(options())
    entries |= {n: s.train(n) for n in ("lstm_12", "idm", "persist", "cnn")}
    # A tree and a torch camera model predict the change over persistence (training/forms.py):
    # the server must add persistence back exactly as the evaluation did.
    r = TrainingSession(options(target="residual", loss="l1"))
    entries |= {n: r.train(n) for n in ("lightgbm", "lstm_front")}
    entries["lstm_12_seed1"] = TrainingSession(options(train_seed=1)).train("lstm_12")
    return World(root, store, models, entries)


@pytest.fixture(scope="session")
def server(world) -> Iterator[str]:
    """One server of lstm_12, lightgbm, idm, persist, lstm_front and cnn (pinned versions)."""
    labels = ("lstm_12", "lightgbm", "idm", "persist", "lstm_front", "cnn")
    names = [pinned(world, n) for n in labels]
    with running(settings_for(world, *names)) as url:
        yield url


@pytest.fixture(scope="session")
def pages_world(tmp_path_factory):
    """The browser view's tiny store: two 20-frame segments, dead letters, predictions
    (tests/helpers/pages_store.py)."""
    import pages_store

    return pages_store.build(tmp_path_factory.mktemp("pages"))


@pytest.fixture(scope="session")
def womd_pages(tmp_path_factory):
    """A real uvicorn server of a WOMD store with follower segments (no images):
    ``(url, world, follower segment)`` (tests/helpers/pages_store.py's ``build_womd``)."""
    import pages_store

    world, follower = pages_store.build_womd(tmp_path_factory.mktemp("womd_pages"))
    with serving(pages_store.pages_app(world)) as url:
        yield url, world, follower


@pytest.fixture(scope="session")
def pages_server(pages_world) -> Iterator[str]:
    """A real uvicorn server of the pages of ``pages_world`` (no model served)."""
    from pages_store import pages_app

    with serving(pages_app(pages_world)) as url:
        yield url
