"""Fast unit tests of serving's pure parts: settings, names, smoothing, sessions, metrics."""

from __future__ import annotations

import duckdb
import numpy as np
import pyarrow as pa
import pytest
from pydantic import ValidationError

from feature_store.datasets import smoothed_sql
from feature_store.recipes import CORRECTED_RECIPE, PAPER_RECIPE
from serving.metrics import Metrics
from serving.predictor import smooth
from serving.resolve import ModelSpec, parse_spec
from serving.sessions import Frame, SessionConflict, SessionNotFound, SessionStore, TooManySessions
from serving.settings import Settings


def test_settings_from_environment_and_overrides():
    env = {"DRIVECAST_SERVE_PORT": "9000", "DRIVECAST_SERVE_MODELS": "lstm_12,lightgbm:v0002",
           "HOME": "/x"}  # fmt: skip
    s = Settings.from_env(env, host="0.0.0.0", store=None)
    assert (s.port, s.host, s.models) == (9000, "0.0.0.0", ("lstm_12", "lightgbm:v0002"))
    with pytest.raises(ValueError, match="DRIVECAST_SERVE_PROT"):
        Settings.from_env({"DRIVECAST_SERVE_PROT": "1"})
    with pytest.raises(ValidationError):
        Settings(max_sessions=0)
    with pytest.raises(ValidationError):
        Settings(surprise=1)


def test_uvicorn_runs_on_uvloop_and_httptools_where_installed(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    installed = {"uvloop": True, "httptools": True}

    def find_spec(name, *args):
        if name in installed:
            return real("json") if installed[name] else None
        return real(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    assert Settings().uvicorn_options() == {"loop": "uvloop", "http": "httptools"}
    assert Settings(loop="asyncio", http="h11").uvicorn_options() == {"loop": "asyncio",
                                                                      "http": "h11"}  # fmt: skip
    installed.update(uvloop=False, httptools=False)  # a plain install: asyncio and h11
    assert Settings().uvicorn_options() == {"loop": "asyncio", "http": "h11"}
    with pytest.raises(ValidationError, match="uvloop is not installed"):
        Settings(loop="uvloop")
    assert Settings.from_env({"DRIVECAST_SERVE_HTTP": "h11"}).uvicorn_options()["http"] == "h11"


def test_served_names():
    assert parse_spec("lstm_12") == ModelSpec("lstm_12")
    assert parse_spec("lstm_12:v0003") == parse_spec("lstm_12:3") == ModelSpec("lstm_12", "v0003")
    assert parse_spec("champion").champion
    for bad in ("", ":v1", "lstm_12:", "champion:v0001"):
        with pytest.raises(ValueError):
            parse_spec(bad)


@pytest.mark.parametrize("recipe", [CORRECTED_RECIPE, PAPER_RECIPE])
@pytest.mark.parametrize("end", [10, 12, 14, 20])
def test_smooth_equals_the_dataset_builders_sql(recipe, end):
    """The server's smoothing of an instance (the frames of a run up to ``end``, at most
    ``history`` of them) is the builder's SQL window average over the whole run
    (feature_store/datasets.py), shrinking at the run's start included; for the paper's
    centred average it cannot be: the run's later frames reach the window's last inputs."""
    rng = np.random.default_rng(end)
    n = 30
    x = rng.normal(size=(n, 3)) * [1.0, 100.0, 1e-3]
    names = ["a", "b", "c"]
    t = pa.table({"segment": ["s"] * n, "run_index": [0] * n, "frame_index": np.arange(n),
                  **{c: x[:, j] for j, c in enumerate(names)}})  # fmt: skip
    with duckdb.connect() as con:
        con.register("frames", t)
        cols = ", ".join(smoothed_sql(c, recipe.smoothing) for c in names)
        sql = np.array(con.sql(f"SELECT {cols} FROM frames ORDER BY frame_index").fetchall())
    want = sql[end - recipe.past : end].astype(np.float32)  # the window's smoothed inputs
    history = recipe.past + recipe.smoothing.preceding
    got = smooth(x[max(0, end - history) : end][None], recipe)[0]  # (past, F)
    if recipe.causal:
        np.testing.assert_array_equal(got, want)
    else:
        assert not np.allclose(got[-1], want[-1], atol=1e-3)


def test_sessions_bounded_expiring_and_in_time_order():
    now = [0.0]
    store = SessionStore(max_sessions=2, ttl_s=10, clock=lambda: now[0], max_per_client=2)
    a = store.create("m", keep=3, embedding_model_id=None)
    store.create("m", keep=3, embedding_model_id=None)
    with pytest.raises(TooManySessions):
        store.create("m", keep=3, embedding_model_id=None)
    s = store.get(a.session_id)
    for k in range(5):
        assert not s.append(Frame(1_000_000 + k * 100_000, {"v": float(k)}))
    assert [f.values["v"] for f in s.frames] == [2.0, 3.0, 4.0]  # keeps `keep` frames
    with pytest.raises(SessionConflict):
        s.append(Frame(1_400_000, {"v": 9.0}))  # the same timestamp again
    assert s.append(Frame(3_000_000, {"v": 9.0})) and len(s.frames) == 1  # a gap: new run
    with pytest.raises(SessionConflict, match="needs 'w'"):
        s.series(("v", "w"))
    now[0] = 9.0
    store.touch(store.get(a.session_id))  # an accepted frame restarts the idle clock
    now[0] = 15.0
    assert len(store) == 1  # the other one expired
    store.create("m", keep=3, embedding_model_id=None)
    now[0] = 30.0
    with pytest.raises(SessionNotFound):
        store.get(a.session_id)


def test_only_a_touch_keeps_a_session_alive_and_one_client_holds_a_quarter():
    now = [0.0]
    store = SessionStore(max_sessions=8, ttl_s=10, clock=lambda: now[0])
    a = store.create("m", 3, None, client="10.0.0.1")
    store.create("m", 3, None, client="10.0.0.1")
    with pytest.raises(TooManySessions, match="client 10.0.0.1 has 2 sessions open"):
        store.create("m", 3, None, client="10.0.0.1")
    b = store.create("m", 3, None, client="10.0.0.2")
    now[0] = 8.0
    store.get(a.session_id)  # a look (a refused frame) does not restart the idle clock
    store.touch(store.get(b.session_id))
    now[0] = 12.0
    with pytest.raises(SessionNotFound):
        store.get(a.session_id)
    assert store.get(b.session_id) is b
    store.create("m", 3, None, client="10.0.0.1")  # its expired ones no longer count


def test_metrics_exposition():
    m = Metrics()
    m.requests.inc(method="GET", route="/v1/models", status="200")
    m.latency.observe(0.003, method="GET", route="/v1/models")
    m.latency.observe(7.0, method="GET", route="/v1/models")
    m.model.set(1, served_as="champion", name="lstm_12", version="v0001")
    text = m.render()
    assert 'drivecast_requests_total{method="GET",route="/v1/models",status="200"} 1\n' in text
    assert (
        'drivecast_request_duration_seconds_bucket{method="GET",route="/v1/models",le="0.005"} 1'
        in text
    )
    assert (
        'drivecast_request_duration_seconds_bucket{method="GET",route="/v1/models",le="+Inf"} 2'
        in text
    )
    assert 'drivecast_request_duration_seconds_count{method="GET",route="/v1/models"} 2' in text
    assert 'drivecast_model_info{served_as="champion",name="lstm_12",version="v0001"} 1' in text
    assert "# TYPE drivecast_predict_batch_size histogram" in text
    with pytest.raises(ValueError):
        m.requests.inc(method="GET")


def test_embedding_model_ids_rebuild_their_spec():
    from pipelines.embedding.ids import EmbeddingSpec, model_id
    from serving.images import ImagesUnavailable, spec_from_model_id

    for spec in (EmbeddingSpec("resnet18", "random", 3, 224), EmbeddingSpec("resnet152"),
                 EmbeddingSpec("resnet50", "imagenet", 0, 96)):  # fmt: skip
        assert spec_from_model_id(model_id(spec)) == spec
    with pytest.raises(ImagesUnavailable, match="from a file"):
        spec_from_model_id("resnet18-avgpool_file-sha256-0123456789abcdef_pp1-224x224-stretch")
    with pytest.raises(ImagesUnavailable, match="cannot be rebuilt"):
        spec_from_model_id("vit-b16_whatever")
    other_tv = model_id(EmbeddingSpec("resnet18", "random", 0)).replace("-tv0.", "-tv9.")
    with pytest.raises(ImagesUnavailable):  # another torchvision's random weights
        spec_from_model_id(other_tv)
