"""The API under a deliberate probe (issue 21): no 5xx for anything a client sends or does,
physical bounds on every value a request carries, sessions that only an accepted frame keeps
alive and that no one client can take all of, and SQL load that leaves predictions and pages
responsive. Real uvicorn servers of the test world's models (tests/serving/conftest.py)."""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import subprocess
import sys
import time

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from serving_server import pinned, running, settings_for
from serving_windows import store_instances, table_windows

from feature_store.recipes import FEATURES
from feature_store.schema import FRAMES
from serving.app import build_state
from serving.sessions import SessionStore

pytestmark = pytest.mark.slow
# The load generator of the abuse benchmark, run as its own process (its own interpreter lock).
LOAD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(__file__))), "benchmarks",
                    "abuse.py")  # fmt: skip
# The store's bound on timestamps: the epoch to 2**53 us (pipelines/waymo/records.py).
STORE_MAX_MICROS = 2**53


@pytest.fixture(scope="module")
def good(world) -> dict:
    """A valid lstm_12 instance: the raw store values of its longest test window."""
    e = world.entries["lstm_12"]
    inst = store_instances(world.store, table_windows(world.store, e), e)
    return max(inst, key=lambda i: len(i["front_gap_m"]))


@pytest.fixture(scope="module")
def one_frame(good) -> dict:
    return {k: v[-1] for k, v in good.items()}


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server, timeout=60) as c:
        yield c


def _session(http, model="lstm_12") -> str:
    r = http.post("/v1/sessions", json={"model": model})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def _frame(http, sid: str, ts, features: dict) -> httpx.Response:
    return http.post(f"/v1/sessions/{sid}/frames",
                     json={"timestamp_micros": ts, "features": features})  # fmt: skip


# ----------------------------------------------------------------------------------- 1: 5xx


@pytest.mark.parametrize("ts", [2**63, 2**64 + 1, 10**30, 2**53, -1])
def test_timestamps_beyond_the_stores_bound_are_422_naming_the_field(http, one_frame, ts):
    sid = _session(http)
    assert _frame(http, sid, 1_000_000, one_frame).status_code == 200
    r = _frame(http, sid, ts, one_frame)
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "timestamp_micros"], err
    bound = "0" if ts < 0 else str(STORE_MAX_MICROS - 1)
    assert bound in err["msg"], err


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))  # fmt: skip
@given(
    ts=st.one_of(st.integers(), st.sampled_from([2**53 - 1, 2**63 - 1, 2**63, -(2**63) - 1])),
    value=st.one_of(st.integers(), st.floats(allow_nan=False), st.booleans()),
    name=st.sampled_from(["front_found", "front_gap_m", "speed_long_mps", "num_v_labels"]),
)
def test_extreme_numbers_in_sessions_and_predictions_are_never_a_5xx(http, good, one_frame, ts,
                                                                      value, name):  # fmt: skip
    sid = _session(http)
    _frame(http, sid, 1_000_000, one_frame)
    r = _frame(http, sid, ts, one_frame)
    assert r.status_code < 500, r.text
    ok_ts = 1_000_000 < ts < STORE_MAX_MICROS
    assert r.status_code == (200 if ok_ts else 409 if 0 <= ts <= 1_000_000 else 422), (ts, r.text)
    r = _frame(http, sid, 2**52, dict(one_frame, **{name: value}))
    assert r.status_code in (200, 409, 422), r.text
    inst = dict(good, **{name: [value] * len(good[name])})
    r = http.post("/v1/models/lstm_12:predict", json={"instances": [inst]})
    assert r.status_code in (200, 422), r.text
    if r.status_code == 200:
        lo, hi = FRAMES.column(name).bounds
        assert lo <= float(value) <= hi
        preds = r.json()["predictions"][0]
        assert all(math.isfinite(v) for vs in preds.values() for v in vs)


# ------------------------------------------------------------------------------ 5: disconnect


def test_a_client_that_disconnects_is_499_and_an_info_line(server, http, caplog):
    host, port = server.removeprefix("http://").split(":")
    caplog.set_level(logging.INFO, logger="drivecast.serve")
    for path in (b"/v1/models/lstm_12:predict", b"/v1/sessions"):
        with socket.create_connection((host, int(port))) as s:
            s.sendall(b"POST " + path + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                      b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n"
                      b'{"instances"')  # fmt: skip
            time.sleep(0.2)
    metrics = ""
    for _ in range(50):  # the server notices the closed connection on its own time
        metrics = http.get("/metrics").text
        if 'route="/v1/sessions",status="499"' in metrics:
            break
        time.sleep(0.1)
    assert 'route="/v1/models/{name}:predict",status="499"' in metrics, metrics
    assert 'route="/v1/sessions",status="499"' in metrics
    assert 'status="500"' not in metrics
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]
    closed = [r for r in caplog.records if "closed the connection" in r.getMessage()]
    assert closed and all(r.levelno == logging.INFO for r in closed)


# --------------------------------------------------------------------------- 8: input bounds


def test_every_value_a_request_carries_has_a_physical_bound_the_store_keeps():
    """Each registered frames feature (the request's fields) declares its bounds in schema.py,
    and the test world's ETL output lies inside them (so no real frame is refused)."""
    names = [f.name for f in FEATURES.values() if f.table == FRAMES.name]
    assert names
    for name in names:
        lo, hi = FRAMES.column(name).bounds
        assert -math.inf < lo < hi < math.inf, name
    assert FRAMES.column("timestamp_micros").bounds == (0, STORE_MAX_MICROS - 1)


def test_the_stores_values_lie_inside_the_bounds(world):
    from feature_store import catalog

    names = [f.name for f in FEATURES.values() if f.table == FRAMES.name]
    with catalog.connect(world.store) as con:
        cols = ", ".join(f'min("{n}")::DOUBLE, max("{n}")::DOUBLE' for n in names)
        row = con.execute(f"SELECT {cols} FROM frames").fetchone()
    for i, name in enumerate(names):
        column = FRAMES.column(name)
        lo, hi = column.bounds
        if row[2 * i] is None:  # every row null: only a nullable column (a v1 store's signals)
            assert column.nullable, name
            continue
        assert lo <= row[2 * i] and row[2 * i + 1] <= hi, (name, row[2 * i : 2 * i + 2])


@pytest.mark.parametrize(
    "name, value",
    [("front_found", 2), ("front_found", -1e300), ("front_found", 1e308), ("front_found", 0.5),
     ("front_gap_m", 1e308), ("speed_long_mps", -1e308), ("front_accel_long_mps2", 1e308),
     ("num_v_labels", -1)],
)  # fmt: skip
def test_values_out_of_their_physical_bounds_are_422_naming_field_and_bound(http, good,
                                                                            one_frame, name,
                                                                            value):  # fmt: skip
    lo, hi = FRAMES.column(name).bounds
    values = list(good[name])
    values[3] = value
    r = http.post("/v1/models/lstm_12:predict", json={"instances": [dict(good, **{name: values})]})
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "instances", 0, name, 3], err
    bound = f"{lo:g}" if value < lo else f"{hi:g}" if value > hi else "0 or 1"
    assert bound in err["msg"], err
    sid = _session(http)
    r = _frame(http, sid, 1_000_000, dict(one_frame, **{name: value}))
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "features", name]


def test_booleans_take_true_false_0_and_1(http, good):
    n = len(good["front_found"])
    for flags in ([True] * n, [False] * n, [1] * n, [0] * n, [1.0] * n):
        r = http.post("/v1/models/lstm_12:predict",
                      json={"instances": [dict(good, front_found=flags)]})  # fmt: skip
        assert r.status_code == 200, (flags[0], r.text)


# ----------------------------------------------------------------------- 9: session policy


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_only_an_accepted_frame_extends_a_sessions_life(world, one_frame):
    settings = settings_for(world, pinned(world, "lstm_12"), session_ttl_s=10.0)
    state = build_state(settings)
    clock = Clock()
    state.sessions = SessionStore(settings.max_sessions, settings.session_ttl_s, clock=clock)
    missing = {k: v for k, v in one_frame.items() if k != "front_gap_m"}
    with running(settings, state) as url, httpx.Client(base_url=url, timeout=60) as c:
        sid = _session(c)
        assert _frame(c, sid, 1_000_000, one_frame).status_code == 200
        clock.now += 6
        assert _frame(c, sid, 1_100_000, missing).status_code == 422  # refused: no new life
        assert _frame(c, sid, 1_000_000, one_frame).status_code == 409  # refused: no new life
        clock.now += 6  # 12 s after the last accepted frame
        r = _frame(c, sid, 1_100_000, one_frame)
        assert r.status_code == 404 and "idle" in r.json()["detail"], r.text
        sid = _session(c)
        assert _frame(c, sid, 1_000_000, one_frame).status_code == 200
        clock.now += 6
        assert _frame(c, sid, 1_100_000, one_frame).status_code == 200  # accepted: new life
        clock.now += 6
        assert _frame(c, sid, 1_200_000, one_frame).status_code == 200


def test_one_client_address_cannot_take_every_session(world):
    settings = settings_for(world, pinned(world, "lstm_12"), max_sessions=8)
    with running(settings) as url:
        a = httpx.Client(base_url=url, timeout=60)
        b = httpx.Client(base_url=url, timeout=60,
                         transport=httpx.HTTPTransport(local_address="127.0.0.2"))  # fmt: skip
        with a, b:
            opened = 0
            while (r := a.post("/v1/sessions", json={})).status_code == 201:
                opened += 1
                assert opened <= 8
            assert r.status_code == 429 and opened == 2, (opened, r.text)
            detail = r.json()["detail"]
            assert "127.0.0.1" in detail and "2 sessions" in detail and "per client" in detail
            assert b.post("/v1/sessions", json={}).status_code == 201


# --------------------------------------------------------------------------- 10: the count


def test_too_short_a_last_run_counts_the_last_run(http, world):
    segment = str(table_windows(world.store, world.entries["lstm_12"]).segment[0])
    whole = world.segment_file(segment)
    r = http.post("/v1/models/lstm_12:predict_frames", content=whole + whole,
                  headers={"content-type": "application/x-tfrecord"})  # fmt: skip
    assert r.status_code == 400, r.text
    detail = r.json()["detail"]
    # Each timestamp twice: every repeat starts a run, the last run is the last frame's repeat.
    assert detail.startswith("the last run has 1 frame (of the request's 80 frames, in 41 runs)")
    assert detail.endswith("lstm_12 needs at least 10"), detail
    r = http.post("/v1/models/lstm_12:predict_frames?every=true", content=whole + whole,
                  headers={"content-type": "application/x-tfrecord"})  # fmt: skip
    assert r.json()["detail"].startswith("the longest run has 2 frames"), r.text


# ------------------------------------------------------------------------- 4: SQL beside


def test_heavy_sql_load_leaves_predictions_pages_and_health_responsive(world, good):
    """45 clients looping a heavy cross join (more than the server's thread pool of 40), from
    another process, beside a 17-instance :predict (which runs on that pool), the segment list
    and /healthz."""
    settings = settings_for(world, pinned(world, "lstm_12"), sql_timeout_s=4.0)
    heavy = "SELECT count(*) FROM range(100000) a, range(100000) b WHERE a.range + b.range = 7"
    times: dict[str, list[float]] = {"predict": [], "index": [], "healthz": []}
    body = {"instances": [good] * 17}
    with running(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        c.get("/sql", params={"q": "SELECT 1", "format": "json"})
        load = subprocess.Popen([sys.executable, LOAD, "--load", url, "45", "9", heavy],
                                stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            time.sleep(2.0)
            end = time.monotonic() + 6.0
            while time.monotonic() < end:
                for what, call in (("predict", lambda: c.post("/v1/models/lstm_12:predict",
                                                              json=body)),
                                   ("index", lambda: c.get("/")),
                                   ("healthz", lambda: c.get("/healthz"))):  # fmt: skip
                    t0 = time.monotonic()
                    assert call().status_code == 200
                    times[what].append(time.monotonic() - t0)
            codes = json.loads(load.communicate(timeout=60)[0])
        finally:
            load.kill()
    assert set(codes) <= {"200", "400", "503"} and codes.get("503"), codes
    worst = {k: round(max(v), 3) for k, v in times.items()}
    assert all(v < 1.5 for v in worst.values()), worst
