"""The object-storage backends the tests run on, from the same test code: ``s3`` (moto_server,
tests/helpers/s3_server.py) and ``gs`` (gcp-storage-emulator, tests/helpers/gcs_server.py),
each a real server process on loopback."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from gcs_server import IGNORES_PRECONDITIONS, GCSServer, gcs_emulator, reset_gcsfs
from s3_server import S3Server, moto_server

BACKENDS = ("s3", "gs")


def bucket_server(backend: str, log_path: str) -> Iterator[S3Server | GCSServer]:
    """The server of ``backend``, started, the variables pointing at it; a fixture's body.
    Either has ``bucket()``: a new empty bucket's URL."""
    yield from (moto_server if backend == "s3" else gcs_emulator)(log_path)


def forget_clients() -> None:
    """Drop the filesystems' cached clients: a forked child must make its own (the parent's
    event loop and connections are not the child's to use), and one made for another endpoint
    must not be reused."""
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    reset_gcsfs()


def needs_the_refusal(url: str, request: pytest.FixtureRequest, race: bool = False) -> None:
    """For a test whose outcome needs the server to refuse a stale precondition (a second
    exclusive create, a replace whose object changed), which the GCS emulator never does: on
    gs:// a race (whose interleaving varies) is skipped, and a deterministic test is expected
    to fail, strictly, so it turns red once the emulator enforces ifGenerationMatch and can
    run there for real."""
    if not url.startswith("gs://"):
        return
    if race:
        pytest.skip(IGNORES_PRECONDITIONS)
    request.applymarker(
        pytest.mark.xfail(strict=True, raises=pytest.fail.Exception, reason=IGNORES_PRECONDITIONS)
    )
