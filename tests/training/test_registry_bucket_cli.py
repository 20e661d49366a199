"""The registry on object storage from the command line, against a real local S3 server
(``moto_server``) and a local GCS emulator (``gcp-storage-emulator``), each its own process,
from the same code: ``train --models s3://...`` (``gs://...``) then ``models``, ``evaluate``
and ``serve --models s3://...``; a server following the champion there picks up a promotion
within its poll interval with no failed request; nothing is ever written to a local folder
named after the URL."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
from object_storage import BACKENDS, bucket_server
from serving_server import running
from serving_windows import store_instances, table_windows

from drivecast.cli import main
from feature_store import fsio
from training.registry import Registry

pytestmark = pytest.mark.slow
POLL_S = 0.5  # the server's reload_interval_s here (the default is serving/settings.py's)


@pytest.fixture(scope="module", params=BACKENDS)
def server(request, tmp_path_factory):
    log = str(tmp_path_factory.mktemp(request.param) / "server.log")
    yield from bucket_server(request.param, log)


def run(argv, capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def trained(server, tiny_store, tmp_path_factory):
    """Two quick lstm_12 versions (train seeds 0, 1) and a persist, into a bucket's registry,
    trained from a working directory that must stay empty."""
    import os

    models = server.bucket() + "/team/models"
    cwd = tmp_path_factory.mktemp("cwd")
    before = os.getcwd()
    os.chdir(cwd)
    try:
        for seed in (0, 1):
            argv = ["train", "--store", tiny_store, "--models", models, "--model",
                    "lstm_12" if seed else "lstm_12,persist", "--quick", "--threads", "1",
                    "--train-seed", str(seed)]  # fmt: skip
            assert main(argv) == 0
    finally:
        os.chdir(before)
    assert list(cwd.iterdir()) == []  # no ./s3:/... folder, no cache, nothing
    return models


def test_train_then_models_list_promote_show_there(trained, capsys):
    reg = Registry(trained)
    assert reg.names() == ["lstm_12", "persist"]
    assert [e.version for e in reg.versions("lstm_12")] == ["v0001", "v0002"]
    assert fsio.exists(fsio.join(trained, "lstm_12", "v0001", "predictions.npz"))
    code, out, _ = run(["models", "list", "--models", trained], capsys)
    assert code == 0 and out.splitlines()[0].startswith("MODEL") and "lstm_12" in out
    code, out, err = run(["models", "promote", "lstm_12:1", "--force", "--models", trained],
                         capsys)  # fmt: skip
    assert (code, out.strip()) == (0, "champion -> lstm_12:v0001"), err
    code, out, _ = run(["models", "show", "champion", "--json", "--models", trained], capsys)
    assert code == 0 and '"version": "v0001"' in out


def test_evaluate_a_version_there_saves_its_evaluation_there(trained, tiny_store, capsys):
    code, out, err = run(["evaluate", "--store", tiny_store, "--models", trained, "--model",
                          "persist"], capsys)  # fmt: skip
    assert code == 0 and out.startswith("persist:v0001 on "), err
    assert Registry(trained).resolve("persist").metrics()


def test_a_server_there_follows_a_promotion_without_a_failed_request(trained, tiny_store):
    from serving.settings import Settings

    reg = Registry(trained)
    first, second = reg.resolve("lstm_12:1"), reg.resolve("lstm_12:2")
    reg.promote(first.ref)
    instance = store_instances(tiny_store, table_windows(tiny_store, first), first)[-1]
    settings = Settings(store=tiny_store, models_dir=trained, models=("champion",),
                        reload_interval_s=POLL_S)  # fmt: skip
    results, stop = [], threading.Event()
    with running(settings) as url:

        def load() -> None:
            with httpx.Client(base_url=url, timeout=30) as h:
                while not stop.is_set():
                    try:
                        r = h.post("/v1/models/champion:predict", json={"instances": [instance]})
                        results.append((time.monotonic(), r.status_code, r.json()))
                    except httpx.HTTPError as exc:
                        results.append((time.monotonic(), 0, repr(exc)))

        workers = [threading.Thread(target=load) for _ in range(4)]
        for t in workers:
            t.start()
        try:
            time.sleep(1.0)
            promoted_at = time.monotonic()
            reg.promote(second.ref, reason="a newer version")
            deadline = promoted_at + POLL_S + 30  # the poll, then a download and a load
            seen_at = None
            while seen_at is None and time.monotonic() < deadline:
                for at, status, body in list(results):
                    if status == 200 and at > promoted_at and body["model"]["version"] == "v0002":
                        seen_at = at
                        break
                time.sleep(0.05)
            time.sleep(0.5)
        finally:
            stop.set()
            for t in workers:
                t.join()
    assert seen_at is not None, "the server never served the promoted version"
    failed = [r for r in results if r[1] != 200]
    assert not failed and len(results) > 10, failed[:3]
    versions = [body["model"]["version"] for _, _, body in results]
    assert versions[0] == "v0001" and versions[-1] == "v0002"


def test_train_into_a_missing_bucket_is_one_line_on_a_live_server(server, tiny_store, tmp_path,
                                                                  capsys, monkeypatch):  # fmt: skip
    """The server answers, and has no such bucket: one line, exit 2, no local folder."""
    monkeypatch.chdir(tmp_path)
    url = f"{server.scheme}://nobucket/reg"
    code, out, err = run(["train", "--store", tiny_store, "--models", url, "--model", "persist"],
                         capsys)  # fmt: skip
    assert code == 2 and err.count("\n") == 1, err
    assert f"no bucket {server.scheme}://nobucket for the model registry {url}" in err
    assert list(tmp_path.iterdir()) == []


def test_simulate_and_visualize_read_the_champion_there(trained, tiny_store, tmp_path, capsys,
                                                       monkeypatch):  # fmt: skip
    from feature_store.catalog import query

    monkeypatch.chdir(tmp_path)
    Registry(trained).promote("lstm_12:1")
    sim = ["simulate", "--store", tiny_store, "--models", trained, "--model", "champion",
           "--out", str(tmp_path / "sim"), "--min-event-s", "1", "--no-store"]  # fmt: skip
    code, out, err = run(sim, capsys)
    assert code == 0, err
    seg = query(tiny_store, "SELECT min(segment) AS s FROM frames").to_pylist()[0]["s"]
    vis = ["visualize", "--segment", seg, "--store", tiny_store, "--models", trained,
           "--model", "champion", "--out", str(tmp_path / "v.mp4")]  # fmt: skip
    code, out, err = run(vis, capsys)
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim", "v.mp4"]
