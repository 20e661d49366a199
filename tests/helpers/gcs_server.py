"""A local GCS emulator for the tests: ``gcp-storage-emulator`` as its own process on a free
loopback port, and ``STORAGE_EMULATOR_HOST`` pointing gcsfs at it (as a user sets it).

The emulator speaks GCS's JSON API but does not enforce preconditions: an upload with
``ifGenerationMatch`` succeeds whatever the object's generation (``IGNORES_PRECONDITIONS``).
It does log every request line, query included, so a test can see the precondition sent.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

from s3_server import free_port, restore_env, stop, wait_until_up

IGNORES_PRECONDITIONS = (
    "gcp-storage-emulator 2026.7.19 ignores ifGenerationMatch (an upload succeeds whatever the "
    "object's generation), so no refusal that needs it can happen here; real GCS enforces it"
)


@dataclass(frozen=True)
class GCSServer:
    endpoint: str
    env: dict[str, str]
    log: str
    scheme = "gs"

    def bucket(self) -> str:
        """A new empty bucket; its ``gs://`` URL."""
        import gcsfs

        name = f"drivecast-{uuid.uuid4().hex[:12]}"
        gcsfs.GCSFileSystem(token="anon").mkdir(name)
        return f"gs://{name}"

    def requests(self) -> list[str]:
        """Every request line the emulator has logged so far (``POST /upload/...?... HTTP/1.1``)."""
        with open(self.log, errors="replace") as f:
            return [line.split('"')[1] for line in f if line.startswith('"')]

    def preconditions(self, url: str) -> list[str | None]:
        """The ``ifGenerationMatch`` of each upload to the object ``gs://bucket/key`` that names
        it in its query (None: an upload without one), oldest first, from the log. gcsfs's own
        uploads name the object in their body, so they are not seen here."""
        from urllib.parse import parse_qs, urlsplit

        bucket, _, key = url.removeprefix("gs://").partition("/")
        found = []
        for line in self.requests():
            method, target = line.split(" ")[:2]
            at, query = urlsplit(target), parse_qs(urlsplit(target).query)
            if (method, at.path) == ("POST", f"/upload/storage/v1/b/{bucket}/o") and query.get(
                "name"
            ) == [key]:
                found.append(query.get("ifGenerationMatch", [None])[0])
        return found


def reset_gcsfs() -> None:
    """Drop gcsfs's cached instances (made for another endpoint, or before the variables were
    set), and let fsspec's gs:// be gcsfs's plain filesystem: its default subclass asks a gRPC
    control API for every bucket's layout, which an emulator has not, and logs a warning each
    time (gcsfs reads GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT once, on import)."""
    import fsspec
    import gcsfs
    import gcsfs.core

    for cls in {gcsfs.GCSFileSystem, gcsfs.core.GCSFileSystem}:
        cls.clear_instance_cache()
    for proto in ("gs", "gcs"):
        fsspec.register_implementation(proto, gcsfs.core.GCSFileSystem, clobber=True)


def gcs_emulator(log_path: str) -> Iterator[GCSServer]:
    """Start the emulator (in memory), set STORAGE_EMULATOR_HOST in os.environ (and restore it
    after), yield the server; a fixture's body."""
    port = free_port()
    endpoint = f"http://127.0.0.1:{port}"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "gcp_storage_emulator", "start", "--host", "127.0.0.1",
             "--port", str(port), "--in-memory"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    env = {
        "STORAGE_EMULATOR_HOST": endpoint,  # fsio asks it anonymously (token "anon")
        "GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT": "false",  # for child processes (reset_gcsfs)
    }
    saved = {k: os.environ.get(k) for k in env}
    try:
        wait_until_up(f"{endpoint}/storage/v1/b", proc, log_path, "the GCS emulator")
        os.environ.update(env)
        reset_gcsfs()
        yield GCSServer(endpoint, env, log_path)
    finally:
        restore_env(saved)
        reset_gcsfs()  # made with this server's endpoint
        stop(proc)
