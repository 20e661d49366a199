"""Real uvicorn servers for the serving tests: a free loopback port, a thread, a clean stop."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator


def free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextlib.contextmanager
def running(settings, state=None) -> Iterator[str]:
    """A real uvicorn server of ``create_app(settings)`` on a free loopback port; yields its
    base URL and stops it afterwards."""
    from serving.app import create_app

    with serving(create_app(settings, state)) as url:
        yield url


@contextlib.contextmanager
def serving(app) -> Iterator[str]:
    """A real uvicorn server of ``app`` on a free loopback port; yields its base URL and stops
    it afterwards."""
    import uvicorn

    from serving import protocols

    sock = free_socket()
    port = sock.getsockname()[1]
    # The protocols drivecast serve runs on (serving/protocols.py), for the app's own choice.
    settings = getattr(getattr(app.state, "drivecast", None), "settings", None)
    http = settings.uvicorn_options()["http"] if settings is not None else "httptools"
    config = uvicorn.Config(app, log_level="warning", lifespan="on",
                            **protocols.uvicorn_options(http))  # fmt: skip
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


def settings_for(world, *models: str, **kw):
    """Settings serving ``models`` of the test world (``kw`` may name another store)."""
    from serving.settings import Settings

    return Settings(**({"store": world.store, "models_dir": world.models} | kw), models=models)


def pinned(world, label: str) -> str:
    e = world.entries[label]
    return f"{e.name}:{e.version}"


def promote(models_dir: str, entry) -> None:
    """Point the registry's champion alias at ``entry`` (``Registry.promote``: atomic)."""
    from training.registry import Registry

    Registry(models_dir).promote(entry.ref, reason="serving test")


def unpromote(models_dir: str) -> None:
    """Remove the champion alias (a registry without a champion; the registry has no verb
    for it, so the test removes the alias's file)."""
    import contextlib
    import os

    from training.registry import Registry

    with contextlib.suppress(FileNotFoundError):
        os.remove(Registry(models_dir).alias_path())
