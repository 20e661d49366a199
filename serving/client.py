"""A small typed client of the drivecast serving API (httpx), sync and async.

    from serving.client import Client
    with Client("http://127.0.0.1:8000") as c:
        info = c.model("champion")                     # inputs, history, targets
        out = c.predict("champion", [instance, ...])   # one batched forward
        s = c.open_session()                           # per-vehicle history
        u = c.append_frame(s.session_id, ts, {"speed_long_mps": 9.1, ...})

Responses come back as the API's own models (serving/schemas.py); a non-2xx answer raises
``ServingError`` with the status and the server's detail. Importing this module needs no torch.

``python -m serving.client example --store DIR --model NAME [--url URL]`` prints a
``:predict`` request body built from the store's last frames of a test segment (what the curl
example of docs/serving.md sends).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import httpx

from serving.schemas import (
    FramesResponse,
    ModelInfo,
    ModelList,
    PredictResponse,
    SessionInfo,
    SessionUpdate,
)

TFRECORD = "application/x-tfrecord"
Instance = Mapping[str, Any]  # feature -> values, plus optional embeddings / images


class ServingError(RuntimeError):
    """A non-2xx response: ``status`` and the server's ``detail`` (a string or 422 items)."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail = status, detail


def _check(r: httpx.Response) -> httpx.Response:
    if r.is_success:
        return r
    try:
        detail = r.json().get("detail", r.text)
    except ValueError:
        detail = r.text
    raise ServingError(r.status_code, detail)


def server_timing(r: httpx.Response) -> dict[str, float]:
    """A response's ``Server-Timing`` entries (``name;dur=ms``, comma-separated, in one or more
    headers) as name -> ms: ``app`` (arrival to response), and on ``:predict`` ``inputs`` (the
    checks and smoothing), ``smooth`` and ``model`` (the forward)."""
    out = {}
    for h in r.headers.get_list("server-timing"):
        for part in h.split(","):
            name, _, dur = part.strip().partition(";dur=")
            out[name] = float(dur)
    return out


def _frame_body(
    timestamp_micros: int, features: Mapping[str, Any], embeddings=None, images=None
) -> dict[str, Any]:
    body: dict[str, Any] = {"timestamp_micros": timestamp_micros, "features": dict(features)}
    if embeddings is not None:
        body["embeddings"] = embeddings
    if images is not None:
        body["images"] = images
    return body


def _auth(token: str | None, kw: dict[str, Any]) -> dict[str, Any]:
    """httpx's arguments with the server's bearer token (``drivecast serve --token``) added."""
    if token is None:
        return kw
    return {**kw, "headers": {**dict(kw.get("headers") or {}), "authorization": f"Bearer {token}"}}


class Client:
    """Synchronous client; ``token``: the server's (``DRIVECAST_TOKEN``); ``transport`` for
    tests (e.g. an ASGI transport)."""

    def __init__(
        self, base_url: str, timeout: float = 60.0, token: str | None = None, **kw: Any
    ) -> None:
        self.http = httpx.Client(base_url=base_url, timeout=timeout, **_auth(token, kw))

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def healthy(self) -> bool:
        try:
            return self.http.get("/healthz").is_success
        except httpx.TransportError:
            return False

    def ready(self) -> bool:
        try:
            return self.http.get("/readyz").is_success
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Block until ``/readyz`` answers 200; TimeoutError after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > end:
                raise TimeoutError(f"{self.http.base_url} not ready after {timeout_s:g} s")
            time.sleep(0.1)

    def models(self) -> list[ModelInfo]:
        return ModelList.model_validate_json(_check(self.http.get("/v1/models")).content).models

    def model(self, name: str) -> ModelInfo:
        return ModelInfo.model_validate_json(_check(self.http.get(f"/v1/models/{name}")).content)

    def predict(self, name: str, instances: Sequence[Instance]) -> PredictResponse:
        r = self.http.post(f"/v1/models/{name}:predict", json={"instances": list(instances)})
        return PredictResponse.model_validate_json(_check(r).content)

    def predict_frames(self, name: str, tfrecord: bytes, every: bool = False) -> FramesResponse:
        r = self.http.post(
            f"/v1/models/{name}:predict_frames",
            params={"every": "true"} if every else None,
            content=tfrecord,
            headers={"content-type": TFRECORD},
        )
        return FramesResponse.model_validate_json(_check(r).content)

    def open_session(self, model: str | None = None) -> SessionInfo:
        r = self.http.post("/v1/sessions", json={"model": model})
        return SessionInfo.model_validate_json(_check(r).content)

    def append_frame(
        self, session_id: str, timestamp_micros: int, features: Mapping[str, Any],
        embeddings: Mapping[str, Any] | None = None, images: Mapping[str, str] | None = None,
    ) -> SessionUpdate:  # fmt: skip
        body = _frame_body(timestamp_micros, features, embeddings, images)
        r = self.http.post(f"/v1/sessions/{session_id}/frames", json=body)
        return SessionUpdate.model_validate_json(_check(r).content)

    def close_session(self, session_id: str) -> None:
        _check(self.http.delete(f"/v1/sessions/{session_id}"))

    def metrics(self) -> str:
        return _check(self.http.get("/metrics")).text


class AsyncClient:
    """The same calls, awaitable (the benchmark's load generator uses it)."""

    def __init__(
        self, base_url: str, timeout: float = 60.0, token: str | None = None, **kw: Any
    ) -> None:
        self.http = httpx.AsyncClient(base_url=base_url, timeout=timeout, **_auth(token, kw))

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.http.aclose()

    async def model(self, name: str) -> ModelInfo:
        r = await self.http.get(f"/v1/models/{name}")
        return ModelInfo.model_validate_json(_check(r).content)

    async def predict(self, name: str, instances: Sequence[Instance]) -> PredictResponse:
        r = await self.http.post(f"/v1/models/{name}:predict", json={"instances": list(instances)})
        return PredictResponse.model_validate_json(_check(r).content)

    async def predict_raw(self, name: str, body: bytes) -> httpx.Response:
        """POST an already serialised ``:predict`` body; the response unchecked."""
        return await self.http.post(
            f"/v1/models/{name}:predict", content=body,
            headers={"content-type": "application/json"},
        )  # fmt: skip

    async def append_frame(
        self, session_id: str, timestamp_micros: int, features: Mapping[str, Any],
        embeddings: Mapping[str, Any] | None = None, images: Mapping[str, str] | None = None,
    ) -> SessionUpdate:  # fmt: skip
        body = _frame_body(timestamp_micros, features, embeddings, images)
        r = await self.http.post(f"/v1/sessions/{session_id}/frames", json=body)
        return SessionUpdate.model_validate_json(_check(r).content)


def store_instance(store: str, info: ModelInfo, segment: str | None = None) -> dict[str, Any]:
    """One ``:predict`` instance from the store's raw ``frames``: the last ``history`` frames of
    ``segment`` (default: the first test-split segment with enough frames in its last run).
    Camera models get the store's embeddings of their embedding model."""
    from feature_store import catalog

    names = [f.name for f in info.features]
    cols = ", ".join(f'"{n}"' for n in names)
    where = "segment = $seg" if segment else "split IN ('validation', 'testing')"
    with catalog.connect(store) as con:
        seg_run = con.execute(
            f"""SELECT segment, run_index FROM frames WHERE {where}
                GROUP BY 1, 2 HAVING count(*) >= $n ORDER BY 1, 2 DESC LIMIT 1""",
            {"n": info.history} | ({"seg": segment} if segment else {}),
        ).fetchone()
        if seg_run is None:
            raise ValueError(f"no run of {info.history} frames in {store} ({where})")
        rows = con.execute(
            f"""SELECT timestamp_micros, {cols} FROM frames WHERE segment = $1 AND run_index = $2
                ORDER BY frame_index DESC LIMIT {info.history}""",
            list(seg_run),
        ).fetchall()[::-1]
        out: dict[str, Any] = {n: [r[j + 1] for r in rows] for j, n in enumerate(names)}
        if info.cameras and info.embedding_model_id:
            ts = [r[0] for r in rows][-info.past :]
            emb: dict[str, list] = {}
            for cam in info.cameras:
                got = dict(con.execute(
                    """SELECT timestamp_micros, embedding FROM embeddings WHERE segment = $1
                       AND camera = $2 AND model_id = $3""",
                    [seg_run[0], cam, info.embedding_model_id],
                ).fetchall())  # fmt: skip
                emb[cam] = [list(got[t]) for t in ts]
            out["embeddings"] = emb
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m serving.client")
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("example", help="print a :predict body from the store's frames")
    ex.add_argument("--store", default="data/store")
    ex.add_argument("--model", default="champion", help="a served name")
    ex.add_argument("--url", default="http://127.0.0.1:8000", help="the running server")
    ex.add_argument("--segment", default=None, help="default: a test-split segment")
    args = parser.parse_args(argv)
    try:
        with Client(args.url, token=os.environ.get("DRIVECAST_TOKEN")) as c:
            info = c.model(args.model)
        body = {"instances": [store_instance(args.store, info, args.segment)]}
    except (ServingError, httpx.TransportError, ValueError) as exc:
        print(f"serving.client: {exc}", file=sys.stderr)
        return 2
    json.dump(body, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
