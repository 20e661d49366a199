"""A tiny store and registry for the serving tests, built once per session, and real servers.

Two training and two validation segments of 40 frames with a FRONT camera (160 px), embedded
by the real ETL with a seeded random resnet18, so camera models use the ETL's vectors and the
server can embed camera JPEGs with the same code. Quick models: lstm_12 (twice, seeds 0 and 1,
for champion swaps), lightgbm, idm, lstm_front, and an lstm_12 of the paper recipe (which the
server must refuse). Servers are uvicorn on a free loopback port, in a thread of the test
process.
"""

from __future__ import annotations

import contextlib
import socket
import tarfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from drivecast.config import ETLConfig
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
    from training.jobs import Options, Session

    root = tmp_path_factory.mktemp("serve")
    write_world(root / "world", tars=1, segments_per_tar=2, frames=40, seed=3, image_width=160,
                cameras="FRONT")  # fmt: skip
    store, models = str(root / "store"), str(root / "models")
    tars = [str(p) for p in sorted((root / "world").glob("*.tar"))]
    etl.run(ETLConfig(input=tars, store=store, cameras="FRONT", embedding_model="resnet18",
                      weights="random", preview_width=160))  # fmt: skip

    def options(**kw):
        return Options(store=store, models_dir=models, quick=True, threads=1,
                       resnet_image_size=32, **kw)  # fmt: skip

    s = Session(options())
    entries = {n: s.train(n) for n in ("lstm_12", "lightgbm", "idm", "lstm_front")}
    entries["lstm_12_seed1"] = Session(options(seed=1)).train("lstm_12")
    entries["paper"] = Session(options(recipe="paper")).train("lstm_12")
    return World(root, store, models, entries)


def free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextlib.contextmanager
def running(settings, state=None) -> Iterator[str]:
    """A real uvicorn server of ``create_app(settings)`` on a free loopback port; yields its
    base URL and stops it afterwards."""
    import uvicorn

    from serving.app import create_app

    sock = free_socket()
    port = sock.getsockname()[1]
    config = uvicorn.Config(create_app(settings, state), log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    end = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > end:
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()


def settings_for(world: World, *models: str, **kw):
    from serving.settings import Settings

    return Settings(store=world.store, models_dir=world.models, models=models, **kw)


def pinned(world: World, label: str) -> str:
    e = world.entries[label]
    return f"{e.name}:{e.version}"


@pytest.fixture(scope="session")
def server(world) -> Iterator[str]:
    """One server of lstm_12, lightgbm, idm and lstm_front (pinned versions)."""
    names = [pinned(world, n) for n in ("lstm_12", "lightgbm", "idm", "lstm_front")]
    with running(settings_for(world, *names)) as url:
        yield url
