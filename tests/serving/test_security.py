"""Browser safety (issue 21): no web page can post to the API without a CORS preflight (every
POST needs its JSON or TFRecord content type), no DNS-rebinding page can read it (the Host
header is checked), an optional bearer token guards everything but ``/healthz``, and the SQL
and pages may be turned off. Real uvicorn servers; the command-line flags through a real
``drivecast serve`` process."""

from __future__ import annotations

import base64
import os
import re
import shlex
import subprocess
import sys
import time

import httpx
import pytest
from pages_store import pages_app
from serving_server import free_socket, serving

from serving.client import Client, ServingError

pytestmark = pytest.mark.slow
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server, timeout=60) as c:
        yield c


def _instance(http) -> dict:
    info = http.get("/v1/models/lstm_12").json()
    return {f["name"]: [0.0] * info["history"] for f in info["features"]}


@pytest.mark.parametrize("content_type", [None, "text/plain", "application/x-www-form-urlencoded",
                                          "multipart/form-data; boundary=x"])  # fmt: skip
def test_json_posts_refuse_any_other_content_type(http, content_type):
    headers = {"content-type": content_type} if content_type else {}
    body = b'{"instances": [{}]}'
    for path in ("/v1/models/lstm_12:predict", "/v1/sessions", "/v1/sessions/x/frames", "/sql"):
        r = http.post(path, content=body, headers=headers)
        assert r.status_code == 415, (path, r.text)
        assert "application/json" in r.json()["detail"]


def test_the_openapi_documents_the_415_of_every_post(http):
    paths = http.get("/openapi.json").json()["paths"]
    posts = [op for path in paths.values() for method, op in path.items() if method == "post"]
    assert len(posts) == 4
    assert all("415" in op["responses"] for op in posts)


def test_json_posts_take_json_with_or_without_a_charset(http):
    body = {"instances": [_instance(http)]}
    for ct in ("application/json", "application/json; charset=utf-8", "Application/JSON"):
        r = http.post("/v1/models/lstm_12:predict", json=body, headers={"content-type": ct})
        assert r.status_code == 200, (ct, r.text)


def test_predict_frames_takes_only_its_own_types(http):
    url = "/v1/models/lstm_12:predict_frames"
    for ct in ("application/json", "text/plain", None):
        r = http.post(url, content=b"x", headers={"content-type": ct} if ct else {})
        assert r.status_code == 415 and "application/x-tfrecord" in r.json()["detail"], r.text
    for ct in ("application/x-tfrecord", "application/octet-stream"):
        r = http.post(url, content=b"garbage", headers={"content-type": ct})
        assert r.status_code == 400 and "record 0" in r.json()["detail"], r.text


def test_a_foreign_host_header_is_refused(http, server):
    port = server.rsplit(":", 1)[1]
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", ""):
        r = http.get("/v1/models", headers={"host": host})
        assert r.status_code == 400, (host, r.text)
        detail = r.json()["detail"]
        assert "--allowed-hosts" in detail and "localhost" in detail, detail
    for host in ("localhost", f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}",
                 "LOCALHOST"):  # fmt: skip
        assert http.get("/v1/models", headers={"host": host}).status_code == 200, host


def test_allowed_hosts_add_names(pages_world):
    with serving(pages_app(pages_world, allowed_hosts=("drivecast.lan",))) as url:
        ok = httpx.get(url + "/healthz", headers={"host": "drivecast.lan:8000"})
        bad = httpx.get(url + "/healthz", headers={"host": "other.lan"})
    assert ok.status_code == 200 and bad.status_code == 400
    assert "drivecast.lan" in bad.json()["detail"]


def _basic(user: str, password: str) -> str:
    return "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode()


def test_a_token_guards_everything_but_healthz(pages_world):
    with serving(pages_app(pages_world, token="s3cret-token")) as url:
        with httpx.Client(base_url=url, timeout=60) as c:
            assert c.get("/healthz").status_code == 200
            for path in ("/", "/sql?q=SELECT+1&format=json", "/v1/models", "/readyz", "/metrics",
                         "/docs", "/openapi.json", "/static/pages/pages.css"):  # fmt: skip
                r = c.get(path)
                assert r.status_code == 401, (path, r.text)
                assert r.headers["www-authenticate"].startswith("Bearer")
                for wrong in ("Bearer nope", "Bearer s3cret-token-", _basic("u", "nope"), "s3cret"):
                    assert c.get(path, headers={"authorization": wrong}).status_code == 401
                for right in ("Bearer s3cret-token", _basic("", "s3cret-token"),
                              _basic("me", "s3cret-token")):  # fmt: skip
                    r = c.get(path, headers={"authorization": right})
                    assert r.status_code in (200, 503), (path, right, r.text)  # 503: /readyz
            r = c.post("/v1/sessions", json={})
            assert r.status_code == 401  # before any other check
        with Client(url, token="s3cret-token") as client:
            assert client.models() == []
        with Client(url) as client, pytest.raises(ServingError) as err:
            client.models()
        assert err.value.status == 401


def test_no_sql_turns_off_sql_and_the_pages_but_not_the_api(pages_world):
    with serving(pages_app(pages_world, sql=False)) as url, httpx.Client(base_url=url) as c:
        for path in ("/sql", "/sql?q=SELECT+1&format=json", "/", "/segments/x"):
            r = c.get(path)
            assert r.status_code == 404 and "--no-sql" in r.text, (path, r.text)
        assert c.post("/sql", json={"q": "SELECT 1"}).status_code == 404
        assert c.get("/v1/models").status_code == 200 and c.get("/healthz").status_code == 200


def _wait_healthy(server: subprocess.Popen, url: str) -> None:
    end = time.monotonic() + 120
    while True:
        assert server.poll() is None, server.stderr.read()
        assert time.monotonic() < end, "the server did not start"
        try:
            if httpx.get(url + "/healthz").status_code == 200:
                return
        except httpx.TransportError:
            time.sleep(0.2)


def test_the_command_line_takes_token_hosts_and_no_sql(pages_world, tmp_path):
    sock = free_socket()
    port = sock.getsockname()[1]
    sock.close()
    env = dict(os.environ, PYTHONPATH=REPO, DRIVECAST_TOKEN="from-env")
    cmd = [sys.executable, "-m", "drivecast", "serve", "--store", pages_world.store,
           "--models-dir", pages_world.models, "--port", str(port), "--allowed-hosts",
           "drivecast.lan,other.lan", "--no-sql"]  # fmt: skip
    server = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(server, url)
        auth = {"authorization": "Bearer from-env"}
        with httpx.Client(base_url=url, timeout=60) as c:
            assert c.get("/v1/models").status_code == 401
            assert c.get("/v1/models", headers=auth).status_code == 200
            for host in ("drivecast.lan", "other.lan:80"):
                assert c.get("/v1/models", headers=auth | {"host": host}).status_code == 200
            assert c.get("/v1/models", headers=auth | {"host": "evil.lan"}).status_code == 400
            assert c.get("/sql", headers=auth).status_code == 404
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_the_serving_pages_token_example_works_as_written(pages_world, tmp_path):
    """docs/serving.md's "Who may call it" block: its serve line started as a real process
    (the store, registry and port the test world's), its curl lines run by bash."""
    text = open(os.path.join(REPO, "docs", "serving.md")).read()
    section = text.split("\n## Who may call it\n")[1].split("\n## ")[0]
    (block,) = re.findall(r"```bash\n(.*?)```", section, re.S)
    export, serve, *curls = block.strip().splitlines()
    assert export.startswith("export DRIVECAST_TOKEN=")
    serve_args = shlex.split(serve.rstrip(" &"))
    assert serve_args[:2] == [".venv/bin/drivecast", "serve"]
    sock = free_socket()
    port = sock.getsockname()[1]
    sock.close()
    env = dict(os.environ, PYTHONPATH=REPO, DRIVECAST_TOKEN="doc-example-token")
    cmd = [sys.executable, "-m", "drivecast", *serve_args[1:], "--store", pages_world.store,
           "--models", pages_world.models, "--port", str(port)]  # fmt: skip
    server = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        _wait_healthy(server, f"http://127.0.0.1:{port}")
        script = "\n".join(curls).replace("localhost:8000", f"127.0.0.1:{port}")
        r = subprocess.run(["bash", "-euo", "pipefail", "-c", script], env=env,
                           capture_output=True, text=True, timeout=120)  # fmt: skip
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["[]", "401", "400", "200"], r.stdout
