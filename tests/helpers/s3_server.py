"""A local S3-compatible server for the tests: ``moto_server`` as its own process on a free
loopback port, and the standard AWS variables pointing at it (as a user sets them)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

START_TIMEOUT_S = 90.0  # a loaded shared machine (load 5+) has taken over 30 s


@dataclass(frozen=True)
class S3Server:
    endpoint: str
    env: dict[str, str]
    scheme = "s3"

    def bucket(self) -> str:
        """A new empty bucket; its ``s3://`` URL."""
        import boto3

        name = f"drivecast-{uuid.uuid4().hex[:12]}"
        boto3.client("s3", endpoint_url=self.endpoint, region_name="us-east-1").create_bucket(
            Bucket=name
        )
        return f"s3://{name}"


def wait_until_up(url: str, proc: subprocess.Popen, log_path: str, what: str) -> None:
    """Poll ``url`` until the server ``proc`` answers it; RuntimeError naming ``what`` and its
    log when the process ends first or ``START_TIMEOUT_S`` passes."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        try:
            urllib.request.urlopen(url, timeout=1).close()
            return
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{what} did not start; see {log_path}") from None
            time.sleep(0.1)


def restore_env(saved: dict[str, str | None]) -> None:
    """Put back the variables a server fixture set, as ``saved`` had them (None: unset)."""
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def stop(proc: subprocess.Popen) -> None:
    """End a server process: terminate, then kill after 10 s."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def free_port() -> int:
    """A TCP port on loopback that nothing listens on (now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def moto_server(log_path: str) -> Iterator[S3Server]:
    """Start ``moto_server``, set AWS_ENDPOINT_URL and test credentials in os.environ (and
    restore them after), yield the server; a fixture's body."""
    port = free_port()
    endpoint = f"http://127.0.0.1:{port}"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    saved = {k: os.environ.get(k) for k in env}
    try:
        wait_until_up(f"{endpoint}/moto-api/", proc, log_path, "moto_server")
        os.environ.update(env)
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()  # made before the variables were set
        yield S3Server(endpoint, env)
    finally:
        restore_env(saved)
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()  # made with this server's endpoint
        stop(proc)
