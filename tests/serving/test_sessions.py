"""Sessions: one frame per call, the evaluation's prediction once the history is there; time
order enforced (409), unknown and expired sessions 404, the number of sessions bounded."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from serving_server import pinned, running, settings_for
from serving_windows import store_instances, table_windows

from feature_store import catalog
from serving.client import Client, ServingError

pytestmark = pytest.mark.slow


def _segment_frames(store: str, segment: str, names: list[str], model_id=None) -> list[dict]:
    cols = ", ".join(f'"{n}"' for n in names)
    with catalog.connect(store) as con:
        rows = con.execute(
            f"SELECT timestamp_micros, {cols} FROM frames WHERE segment = ? ORDER BY frame_index",
            [segment],
        ).fetchall()
        vec = {}
        if model_id:
            vec = dict(con.execute(
                "SELECT timestamp_micros, embedding FROM embeddings WHERE segment = ? "
                "AND camera = 'FRONT' AND model_id = ?", [segment, model_id],
            ).fetchall())  # fmt: skip
    out = []
    for r in rows:
        f = {"timestamp_micros": r[0], "features": dict(zip(names, r[1:], strict=True))}
        if model_id:
            f["embeddings"] = {"FRONT": list(vec[r[0]])}
        out.append(f)
    return out


@pytest.mark.parametrize("label", ["lstm_12", "lstm_front"])
def test_a_session_predicts_what_evaluation_did(world, server, label):
    entry = world.entries[label]
    meta = entry.meta()
    w = table_windows(world.store, entry)
    segment = str(w.segment[0])
    frames = _segment_frames(
        world.store,
        segment,
        meta["feature_names"],
        meta["embedding_model_id"] if meta["cameras"] else None,
    )
    want = {int(t): w.pred[i] for i, t in enumerate(w.timestamp_micros) if w.segment[i] == segment}
    checked = 0
    with Client(server) as c:
        s = c.open_session(entry.name)
        assert (s.history, s.min_history) == (14, 10)
        for k, f in enumerate(frames):
            u = c.append_frame(s.session_id, f["timestamp_micros"], f["features"],
                               f.get("embeddings"))  # fmt: skip
            assert u.frames == min(k + 1, 14) and not u.run_restarted
            assert u.ready == (k + 1 >= 10) and (u.prediction is not None) == u.ready
            if f["timestamp_micros"] in want:
                got = np.array([u.prediction[t] for t in meta["target_names"]]).T
                np.testing.assert_allclose(got, want[f["timestamp_micros"]], rtol=0, atol=1e-5)
                checked += 1
        assert checked == len(want) > 0
        c.close_session(s.session_id)
        with pytest.raises(ServingError) as err:
            c.append_frame(s.session_id, frames[-1]["timestamp_micros"] + 100_000,
                           frames[-1]["features"], frames[-1].get("embeddings"))  # fmt: skip
        assert err.value.status == 404


def test_time_order_gaps_and_bad_frames(world, server):
    meta = world.entries["lstm_12"].meta()
    seg = str(table_windows(world.store, world.entries["lstm_12"]).segment[0])
    frames = _segment_frames(world.store, seg, meta["feature_names"])
    with Client(server) as c:
        s = c.open_session("lstm_12")
        for f in frames[:3]:
            c.append_frame(s.session_id, f["timestamp_micros"], f["features"])
        for ts in (frames[2]["timestamp_micros"], frames[1]["timestamp_micros"]):
            with pytest.raises(ServingError) as err:
                c.append_frame(s.session_id, ts, frames[3]["features"])
            assert err.value.status == 409 and "time order" in err.value.detail
        missing = dict(frames[3]["features"])
        del missing["front_gap_m"]
        with pytest.raises(ServingError) as err:
            c.append_frame(s.session_id, frames[3]["timestamp_micros"], missing)
        assert err.value.status == 422
        assert err.value.detail[0]["loc"] == ["body", "features", "front_gap_m"]
        u = c.append_frame(s.session_id, frames[3]["timestamp_micros"], frames[3]["features"])
        assert u.frames == 4  # the refused frames left no trace
        gap = frames[3]["timestamp_micros"] + 1_000_000  # 1 s: a time break
        u = c.append_frame(s.session_id, gap, frames[4]["features"])
        assert u.run_restarted and u.frames == 1 and not u.ready
        with pytest.raises(ServingError) as err:
            c.append_frame("no-such-session", gap + 100_000, frames[4]["features"])
        assert err.value.status == 404


def test_camera_mistakes_read_as_they_do_for_predict(world, server):
    """A session frame's camera inputs are checked as a :predict instance's (one check): the
    same mistake gets the same message, at the same field."""
    entry = world.entries["lstm_front"]
    meta = entry.meta()
    w = table_windows(world.store, entry).take([0])
    inst = store_instances(world.store, w, entry)[0]
    f = _segment_frames(world.store, str(w.segment[0]), meta["feature_names"],
                        meta["embedding_model_id"])[0]  # fmt: skip
    vec, vectors = f["embeddings"]["FRONT"], inst["embeddings"]["FRONT"]
    jpeg = "bm90IGEganBlZw=="
    mistakes = {  # (session frame's embeddings, images), (instance's embeddings, images)
        "short": (({"FRONT": vec[:-1]}, None), ({"FRONT": [*vectors[:-1], vec[:-1]]}, None)),
        "both": (({"FRONT": vec}, {"FRONT": jpeg}), ({"FRONT": vectors}, {"FRONT": [jpeg]})),
        "unread camera": (({"FRONT": vec, "SIDE_LEFT": vec}, None),
                          ({"FRONT": vectors, "SIDE_LEFT": vectors}, None)),
        "missing": ((None, None), (None, None)),
    }  # fmt: skip
    with Client(server) as c:
        s = c.open_session(entry.name)
        for what, ((emb, img), (inst_emb, inst_img)) in mistakes.items():
            with pytest.raises(ServingError) as err:
                c.append_frame(s.session_id, f["timestamp_micros"], f["features"], emb, img)
            assert err.value.status == 422, what
            session = [(d["loc"][1:], d["msg"]) for d in err.value.detail]
            body = {k: v for k, v in inst.items() if k not in ("embeddings", "images")}
            body |= {k: v for k, v in (("embeddings", inst_emb), ("images", inst_img)) if v}
            r = httpx.post(f"{server}/v1/models/{entry.name}:predict",
                           json={"instances": [body]}, timeout=60)  # fmt: skip
            assert r.status_code == 422, (what, r.text)
            predicted = [(d["loc"][3:6], d["msg"]) for d in r.json()["detail"]]
            assert session == [(loc[:2], msg) for loc, msg in predicted], what


def test_sessions_expire_and_are_bounded(world):
    settings = settings_for(
        world,
        pinned(world, "lstm_12"),
        session_ttl_s=0.5,
        max_sessions=2,
        max_sessions_per_client=2,
    )  # the total's limit, from one client
    meta = world.entries["lstm_12"].meta()
    seg = str(table_windows(world.store, world.entries["lstm_12"]).segment[0])
    f = _segment_frames(world.store, seg, meta["feature_names"])[0]
    with running(settings) as url, Client(url) as c:
        a = c.open_session()  # the only served model is the default
        c.open_session()
        with pytest.raises(ServingError) as err:
            c.open_session()
        assert err.value.status == 429 and "2 sessions" in err.value.detail
        time.sleep(0.7)
        with pytest.raises(ServingError) as err:
            c.append_frame(a.session_id, f["timestamp_micros"], f["features"])
        assert err.value.status == 404 and "idle" in err.value.detail
        b = c.open_session()  # the expired ones no longer count
        assert c.append_frame(b.session_id, f["timestamp_micros"], f["features"]).frames == 1
        metrics = c.metrics()
        assert "drivecast_sessions_open 1" in metrics
        r = httpx.post(f"{url}/v1/sessions", json={"model": "nope"})
        assert r.status_code == 404
