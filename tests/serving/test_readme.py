"""docs/serving.md's "Running it" section works as written: its ``drivecast models promote`` line
run and its ``drivecast serve`` line started as real subprocesses, then its curl lines run by
bash, with only the paths and the port replaced by the test world's."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time

import pytest
from serving_server import free_socket, unpromote

from serving.client import Client
from training.registry import Registry

pytestmark = pytest.mark.slow
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _blocks() -> list[str]:
    text = open(os.path.join(REPO, "docs", "serving.md")).read()
    section = text.split("\n## Running it\n")[1].split("\n## ")[0]
    return re.findall(r"```bash\n(.*?)```", section, re.S)


def test_serving_page_examples_work_as_written(world, tmp_path):
    serve_block, curl_block = _blocks()
    promote_line, serve_line = [shlex.split(ln.split("#")[0].rstrip(" &"))
                                for ln in serve_block.splitlines() if ln.strip()]  # fmt: skip
    assert promote_line[:3] == [".venv/bin/drivecast", "models", "promote"]
    assert serve_line[:2] == [".venv/bin/drivecast", "serve"]
    env = dict(os.environ, PYTHONPATH=REPO)
    sock = free_socket()
    port = sock.getsockname()[1]
    sock.close()
    drivecast = [sys.executable, "-m", "drivecast"]
    try:
        # The test world's models are --quick smoke models, which promote takes with --force.
        promote = [*drivecast, *promote_line[1:], "--models-dir", world.models, "--force"]
        r = subprocess.run(promote, env=env, cwd=tmp_path, capture_output=True, text=True,
                           timeout=120)  # fmt: skip
        assert r.returncode == 0, r.stderr
        champion = Registry(world.models).alias()
        assert champion == Registry(world.models).resolve(promote_line[3])
        cmd = [*drivecast, *serve_line[1:], "--store", world.store, "--models", world.models,
               "--port", str(port)]  # fmt: skip
        server = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)  # fmt: skip
        try:
            with Client(f"http://127.0.0.1:{port}") as c:
                while not c.ready():
                    assert server.poll() is None, server.stderr.read()
                    time.sleep(0.2)
            script = (
                curl_block.replace("localhost:8000", f"127.0.0.1:{port}")
                .replace("data/synthetic/", f"{world.root / 'world'}/")
                .replace("--store data/store", f"--store {world.store}")
                .replace(".venv/bin/python", sys.executable)
            )
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, env=env,
                               capture_output=True, text=True, timeout=300)  # fmt: skip
        finally:
            server.terminate()
            server.wait(timeout=30)
    finally:
        unpromote(world.models)
    assert r.returncode == 0, r.stderr + r.stdout
    out = r.stdout
    assert '"status":"ready"' in out and '"history":14' in out
    assert f'"name":"lstm_12","version":"{champion.version}"' in out  # the champion's model
    assert out.count("accel_long_mps2") >= 2  # :predict and :predict_frames
    assert '"frames":40' in out and '{"frames":1,"ready":false}' in out
    assert 'route="/v1/models/{name}:predict",status="200"' in out
