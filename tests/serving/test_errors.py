"""Client mistakes get the 4xx the API documents, naming the field; never a 5xx."""

from __future__ import annotations

import base64
import json
import struct

import httpx
import pytest
from serving_server import pinned, running, settings_for
from serving_windows import store_instances, table_windows

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def limited(world):
    """A server with small limits: 256 KiB JSON bodies, 3 instances, 64 KiB of frames."""
    settings = settings_for(
        world,
        pinned(world, "lstm_12"),
        pinned(world, "lstm_front"),
        max_body_bytes=262144,
        max_instances=3,
        max_frames_bytes=65536,
    )
    with running(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def good(world):
    """A valid lstm_12 instance (raw store values of a test window) and a lstm_front one."""
    out = {}
    for label in ("lstm_12", "lstm_front"):
        e = world.entries[label]
        inst = store_instances(world.store, table_windows(world.store, e), e)
        out[label] = max(inst, key=lambda i: len(i["front_gap_m"]))
    return out


def _detail(r: httpx.Response, status: int):
    assert r.status_code == status, r.text
    return r.json()["detail"]


def _locs(detail) -> list[list]:
    return [d["loc"] for d in detail]


def test_the_good_instance_predicts(limited, good):
    r = limited.post("/v1/models/lstm_12:predict", json={"instances": [good["lstm_12"]]})
    assert r.status_code == 200, r.text
    assert set(r.json()["predictions"][0]) == {"accel_long_mps2", "accel_lat_mps2"}


def test_missing_and_unknown_features_are_named(limited, good):
    inst = dict(good["lstm_12"])
    del inst["front_gap_m"]
    inst["vx"] = inst["speed_long_mps"]  # a registered feature, not an input of this model
    detail = _detail(limited.post("/v1/models/lstm_12:predict", json={"instances": [inst]}), 422)
    assert ["body", "instances", 0, "front_gap_m"] in _locs(detail)
    assert ["body", "instances", 0, "vx"] in _locs(detail)
    assert {d["type"] for d in detail} == {"missing", "extra_forbidden"}
    inst = dict(good["lstm_12"], speed=[1.0])  # not a feature at all
    detail = _detail(limited.post("/v1/models/lstm_12:predict", json={"instances": [inst]}), 422)
    assert _locs(detail) == [["body", "instances", 0, "speed"]]


def test_wrong_lengths_are_named(limited, good):
    inst = dict(good["lstm_12"], front_gap_m=good["lstm_12"]["front_gap_m"][:-1])
    detail = _detail(limited.post("/v1/models/lstm_12:predict", json={"instances": [inst]}), 422)
    assert _locs(detail) == [["body", "instances", 0, "front_gap_m"]]
    short = {k: v[-3:] for k, v in good["lstm_12"].items()}
    detail = _detail(limited.post("/v1/models/lstm_12:predict", json={"instances": [short]}), 422)
    assert len(detail) == len(short) and {d["type"] for d in detail} == {"wrong_length"}
    assert "give 14 frames" in detail[0]["msg"]


@pytest.mark.parametrize("value", ["NaN", "Infinity", "-Infinity", '"1.5"', "true", "null"])
def test_non_finite_and_wrongly_typed_values_are_named(limited, good, value):
    inst = json.dumps({"instances": [good["lstm_12"]]})
    values = json.dumps(good["lstm_12"]["front_gap_m"])
    bad = values.replace(values[1:].split(",")[0], value, 1)
    body = inst.replace(f'"front_gap_m": {values}', f'"front_gap_m": {bad}')
    assert body != inst
    r = limited.post("/v1/models/lstm_12:predict", content=body,
                     headers={"content-type": "application/json"})  # fmt: skip
    detail = _detail(r, 422)
    assert all(d["loc"][:5] == ["body", "instances", 0, "front_gap_m", 0] for d in detail)


def test_malformed_bodies(limited):
    for body in (b"{", b"[]", b'{"instances": []}', b'{"instances": {}}', b'{"x": 1}'):
        r = limited.post("/v1/models/lstm_12:predict", content=body,
                         headers={"content-type": "application/json"})  # fmt: skip
        assert r.status_code == 422, (body, r.text)


def test_limits_are_413(limited, good):
    r = limited.post("/v1/models/lstm_12:predict", json={"instances": [good["lstm_12"]] * 4})
    assert "at most 3" in _detail(r, 413)
    big = {"instances": [good["lstm_12"]] * 3, "pad": "x" * 300000}
    r = limited.post("/v1/models/lstm_12:predict", json=big)
    assert "over the limit of 262144" in _detail(r, 413)

    def chunks():  # no Content-Length: the limit holds while the body streams in
        payload = json.dumps(big).encode()
        for i in range(0, len(payload), 4096):
            yield payload[i : i + 4096]

    r = limited.post("/v1/models/lstm_12:predict", content=chunks(),
                     headers={"content-type": "application/json"})  # fmt: skip
    assert "over the limit" in _detail(r, 413)


def test_camera_inputs_are_checked(limited, good):
    inst = json.loads(json.dumps(good["lstm_front"]))
    inst["embeddings"]["FRONT"][2] = inst["embeddings"]["FRONT"][2][:-1]
    detail = _detail(limited.post("/v1/models/lstm_front:predict", json={"instances": [inst]}),
                     422)  # fmt: skip
    assert _locs(detail) == [["body", "instances", 0, "embeddings", "FRONT", 2]]
    inst = dict(good["lstm_front"])
    del inst["embeddings"]
    n = len(good["lstm_front"]["embeddings"]["FRONT"])
    inst["images"] = {
        "FRONT": ["not base64!"] + [base64.b64encode(b"not a jpeg").decode()] * (n - 1)
    }
    detail = _detail(limited.post("/v1/models/lstm_front:predict", json={"instances": [inst]}),
                     422)  # fmt: skip
    assert _locs(detail) == [["body", "instances", 0, "images", "FRONT", 0]]
    inst["images"]["FRONT"][0] = inst["images"]["FRONT"][1]
    detail = _detail(limited.post("/v1/models/lstm_front:predict", json={"instances": [inst]}),
                     422)  # fmt: skip
    assert detail[0]["loc"][:5] == ["body", "instances", 0, "images", "FRONT"]
    assert "not a decodable image" in detail[0]["msg"]
    with_cam = dict(good["lstm_12"], embeddings=good["lstm_front"]["embeddings"])
    detail = _detail(limited.post("/v1/models/lstm_12:predict", json={"instances": [with_cam]}),
                     422)  # fmt: skip
    assert _locs(detail) == [["body", "instances", 0, "embeddings"]]


def test_unknown_model_is_404(limited, good):
    r = limited.post("/v1/models/nope:predict", json={"instances": [good["lstm_12"]]})
    assert "nope" in _detail(r, 404)
    assert limited.get("/v1/models/nope").status_code == 404


def _record(data: bytes) -> bytes:
    from pipelines.waymo.tfrecord import encode_record

    return encode_record(data)


def test_undecodable_frames_are_400_naming_the_record(limited, world):
    from pipelines.waymo.tfrecord import encode_record

    url = "/v1/models/lstm_12:predict_frames"
    tf = {"content-type": "application/x-tfrecord"}
    assert "record 0" in _detail(limited.post(url, content=b"garbage", headers=tf), 400)
    assert "record 0" in _detail(limited.post(url, content=b"", headers=tf), 400)
    segment = str(table_windows(world.store, world.entries["lstm_12"]).segment[0])
    whole = world.segment_file(segment)
    records, pos = [], 0
    while pos < len(whole):
        (n,) = struct.unpack("<Q", whole[pos : pos + 8])
        records.append(whole[pos : pos + 12 + n + 4])
        pos += 12 + n + 4
    body = b"".join(records[:3])
    corrupt = bytearray(records[3])
    corrupt[20] ^= 0xFF  # inside the data: its CRC no longer matches
    r = limited.post(url, content=body + bytes(corrupt), headers=tf)
    assert "record 3" in _detail(r, 400) and "crc" in r.json()["detail"].lower()
    r = limited.post(url, content=body + encode_record(b"\x08\x01"), headers=tf)
    assert "record 3" in _detail(r, 400)
    r = limited.post(url, content=b"".join(records[:3]), headers=tf)
    assert "needs at least 10" in _detail(r, 400)
    r = limited.post(url, content=whole, headers=tf)
    assert "over the limit of 65536" in _detail(r, 413)


def test_frames_of_two_segments_are_400(limited, world):
    body = b""
    for seg in world.segments()[:2]:
        data = world.segment_file(seg)
        (n,) = struct.unpack("<Q", data[:8])
        body += data[: 12 + n + 4]
    r = limited.post("/v1/models/lstm_12:predict_frames", content=body,
                     headers={"content-type": "application/x-tfrecord"})  # fmt: skip
    assert "record 1" in _detail(r, 400) and "one segment" in r.json()["detail"]
