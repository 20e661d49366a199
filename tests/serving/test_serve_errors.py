"""``drivecast serve``'s refusals are one line in the one form, exit 2 (issue 20, item 14)."""

import os
import socket
import subprocess
import sys
from pathlib import Path

REPO = str(Path(__file__).resolve().parents[2])


def _serve(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=REPO)
    return subprocess.run([sys.executable, "-m", "drivecast", "serve", *args], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_an_unknown_model_is_said_once(tmp_path):
    """It was said twice: the loader's WARNING line, then serve's own."""
    (tmp_path / "store").mkdir()
    (tmp_path / "models").mkdir()
    r = _serve("--store", str(tmp_path / "store"), "--models", str(tmp_path / "models"),
               "--model", "lstm12", "--port", "0")  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [r.stderr.strip()], r.stderr
    assert r.stderr.startswith("drivecast serve: ") and "lstm12" in r.stderr


def test_a_port_in_use_is_one_line_naming_it(tmp_path):
    """It was uvicorn's logged ``[Errno 98] ... address already in use`` and exit 3."""
    (tmp_path / "store").mkdir()
    (tmp_path / "models").mkdir()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = _serve("--store", str(tmp_path / "store"), "--models", str(tmp_path / "models"),
                   "--host", "127.0.0.1", "--port", str(port))  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [
        f"drivecast serve: cannot listen on 127.0.0.1 port {port}: Address already in use "
        "(another server? pick one with --port)"
    ], r.stderr
