"""The champion alias: followed, swapped atomically under load, and never to a model that must
not be served; ``drivecast serve`` refuses such a model outright."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from serving_server import promote, running, settings_for, unpromote
from serving_windows import store_instances, table_windows

from serving.client import Client

pytestmark = pytest.mark.slow
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def instance(world) -> dict:
    e = world.entries["lstm_12"]
    return store_instances(world.store, table_windows(world.store, e), e)[-1]


def _expected(world, label: str, instance: dict) -> np.ndarray:
    """What ``label``'s model predicts for ``instance``, on a server pinned to it."""
    e = world.entries[label]
    with running(settings_for(world, f"{e.name}:{e.version}")) as url, Client(url) as c:
        p = c.predict(e.name, [instance]).predictions[0]
    return np.array([p[t] for t in sorted(p)])


def _wait_for(c: Client, version: tuple[str, str], timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = c.model("champion")
        if (m.name, m.version) == version:
            return
        time.sleep(0.02)
    raise AssertionError(f"the champion did not become {version}")


def _wait_for_answer(results: list, entry, timeout_s: float = 30.0) -> None:
    """Until ``results`` holds a 200 answer from ``entry``'s model."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for status, body in list(results):
            if status == 200 and (body["model"]["name"], body["model"]["version"]) == (
                entry.name, entry.version
            ):  # fmt: skip
                return
        time.sleep(0.02)
    raise AssertionError(f"no answer from {entry.name}:{entry.version} under load")


def test_champion_swaps_under_load_without_a_failed_request(world, instance):
    labels = ("lstm_12", "lstm_12_seed1", "lightgbm")
    expected = {k: _expected(world, k, instance) for k in labels}
    key = {(world.entries[k].name, world.entries[k].version): k for k in labels}
    promote(world.models, world.entries["lstm_12"])
    settings = settings_for(world, "champion", reload_interval_s=0.05)
    results: list = []
    stop = threading.Event()
    try:
        with running(settings) as url, Client(url) as c:

            def load() -> None:
                with httpx.Client(base_url=url, timeout=30) as h:
                    while not stop.is_set():
                        try:
                            r = h.post(
                                "/v1/models/champion:predict", json={"instances": [instance]}
                            )
                            results.append((r.status_code, r.json()))
                        except httpx.HTTPError as exc:  # a lost request: counted, then failed
                            results.append((0, repr(exc)))

            workers = [threading.Thread(target=load) for _ in range(8)]
            for t in workers:
                t.start()
            order = ("lstm_12_seed1", "lightgbm", "lstm_12", "lstm_12_seed1", "lstm_12")
            served_by = "lstm_12"
            for label in order:
                # Each champion serves the load a while: 0.3 s, and at least until one of
                # the load's answers came from it (on a busy machine 0.3 s may hold none).
                time.sleep(0.3)
                _wait_for_answer(results, world.entries[served_by])
                e = world.entries[label]
                promote(world.models, e)
                _wait_for(c, (e.name, e.version))
                served_by = label
            time.sleep(0.3)
            _wait_for_answer(results, world.entries[served_by])
            stop.set()
            for t in workers:
                t.join()
            metrics = c.metrics()
    finally:
        stop.set()
        unpromote(world.models)
    failed = [r for r in results if r[0] != 200]
    assert not failed, failed[:3]
    seen = set()
    for _, body in results:
        label = key[(body["model"]["name"], body["model"]["version"])]
        seen.add(label)
        p = body["predictions"][0]
        got = np.array([p[t] for t in sorted(p)])
        np.testing.assert_allclose(got, expected[label], rtol=0, atol=1e-6)
    assert seen == set(labels) and len(results) > 50
    loaded = 'drivecast_model_reloads_total{served_as="champion",outcome="loaded"} 6'
    assert loaded in metrics


def test_champion_never_becomes_a_model_that_reads_the_future(world, instance):
    promote(world.models, world.entries["lstm_12"])
    try:
        with (
            running(settings_for(world, "champion", reload_interval_s=0.05)) as url,
            Client(url) as c,
        ):
            promote(world.models, world.entries["paper"])
            end = time.monotonic() + 20
            while 'outcome="refused"' not in c.metrics():
                assert time.monotonic() < end, "the paper model was never refused"
                time.sleep(0.05)
            m = c.model("champion")
            assert (m.name, m.version) == ("lstm_12", world.entries["lstm_12"].version)
            assert c.ready() and c.predict("champion", [instance]).predictions
            promote(world.models, world.entries["lstm_12_seed1"])
            _wait_for(c, ("lstm_12", world.entries["lstm_12_seed1"].version))
    finally:
        unpromote(world.models)


def test_no_champion_yet_is_not_ready_until_one_is_promoted(world, instance):
    unpromote(world.models)
    with running(settings_for(world, "champion", reload_interval_s=0.05)) as url, Client(url) as c:
        assert not c.ready()
        r = httpx.post(f"{url}/v1/models/champion:predict", json={"instances": [instance]})
        assert r.status_code == 503 and "no champion" in r.json()["detail"]
        try:
            promote(world.models, world.entries["lightgbm"])
            c.wait_ready(timeout_s=20)
            assert c.predict("champion", [instance]).model.name == "lightgbm"
        finally:
            unpromote(world.models)


def _serve(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=REPO)
    return subprocess.run([sys.executable, "-m", "drivecast", "serve", *args], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_serve_refuses_a_paper_model_and_bad_names_with_one_line(world, tmp_path):
    paper = world.entries["paper"]
    common = ["--store", world.store, "--models", world.models, "--port", "0"]
    r = _serve(*common, "--model", f"{paper.name}:{paper.version}")
    assert r.returncode == 2, r.stderr
    assert "cannot be served online" in r.stderr and "centred" in r.stderr
    assert "Traceback" not in r.stderr
    r = _serve(*common, "--model", "nope")
    assert r.returncode == 2 and "no model 'nope'" in r.stderr and "Traceback" not in r.stderr
    r = _serve("--store", str(tmp_path / "missing"), "--models", world.models)
    assert r.returncode == 2 and "no feature store" in r.stderr
