"""The app factory: ``create_app(settings)`` → a FastAPI app serving the registry's models.

Nothing is loaded at import time: the factory builds the state, the lifespan loads the models
and starts the champion watcher, and the routers (serving/routes/) only read the state through
typed dependencies (serving/deps.py). Client mistakes never become a 5xx: validation errors are
422 with the field's location, over-limit bodies 413 (checked while the body streams in), an
undecodable Frame 400, an unknown model or session 404, a timestamp going backwards 409; a
foreign Host, a missing token or a wrong content type 400, 401, 415 (serving/security.py); a
client that closes its connection before the answer is a log line at info level, counted as
status 499 (nginx's "client closed request").
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.requests import ClientDisconnect

from drivecast import __version__
from feature_store.features import FeatureParams
from serving.deps import State
from serving.html import STATIC
from serving.inputs import InputError
from serving.loader import ModelSet
from serving.metrics import Metrics
from serving.routes import docs, health, models, pages, sessions, sql
from serving.schemas import PredictRequest
from serving.security import Guard
from serving.sessions import SessionConflict, SessionNotFound, SessionStore, TooManySessions
from serving.settings import Settings
from training.registry import Registry

FRAMES_SUFFIX = ":predict_frames"
CLIENT_CLOSED = 499  # nginx's status for a request whose client went away before the answer
log = logging.getLogger("drivecast.serve")


def etl_settings(store: str) -> tuple[float | None, int | None]:
    """``(tolerance_m, preview_width)`` the store's ETL used (the most common across its ledger
    rows), or None where the store has no ledger."""
    from feature_store.store import read_ledger

    try:
        rows = read_ledger(store).values()
    except (OSError, ValueError):
        return None, None
    configs = [json.loads(r["config_json"]) for r in rows if r.get("config_json")]
    tol = Counter(c.get("tolerance_m") for c in configs if "tolerance_m" in c).most_common(1)
    width = Counter(c.get("preview_width") for c in configs if "preview_width" in c)
    return (tol[0][0] if tol else None), (width.most_common(1)[0][0] if width else None)


def build_state(settings: Settings) -> State:
    """The app's state from ``settings`` (no model loaded yet)."""
    metrics = Metrics()
    tolerance, width = etl_settings(settings.store)
    tolerance = settings.tolerance_m if settings.tolerance_m is not None else tolerance
    width = settings.preview_width if settings.preview_width is not None else width
    registry = Registry(settings.models_dir)
    model_set = ModelSet.from_names(settings.models, registry, settings.store, metrics, width)
    return State(
        settings=settings,
        models=model_set,
        sessions=SessionStore(
            settings.max_sessions,
            settings.session_ttl_s,
            max_per_client=settings.max_sessions_per_client,
        ),
        metrics=metrics,
        tolerance_m=FeatureParams().tolerance_m if tolerance is None else float(tolerance),
        preview_width=width,
    )


class BodyLimit:
    """ASGI middleware: 413 for a body over the limit, by Content-Length or while streaming
    (``max_frames_bytes`` for ``:predict_frames``, ``max_body_bytes`` otherwise)."""

    def __init__(self, app: Any, settings: Settings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        s = self.settings
        limit = s.max_frames_bytes if scope["path"].endswith(FRAMES_SUFFIX) else s.max_body_bytes
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            response = _problem(413, _over(int(length), limit))
            return await response(scope, receive, send)
        seen = 0

        async def limited_receive() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # An HTTPException passes FastAPI's body reading unchanged (to a 413).
                    raise HTTPException(413, _over(seen, limit))
            return message

        await self.app(scope, limited_receive, send)


def _over(size: int, limit: int) -> str:
    return f"request body of {size} bytes or more, over the limit of {limit} bytes"


class RequestMetrics:
    """ASGI middleware: requests by method, route template and status; latency by route; and
    each response's own time in the app as a ``Server-Timing: app;dur=<ms>`` header (what
    the benchmark reads to tell the server's time from the network's and the client's).

    A client that disconnects before the answer starts (say, halfway through its body) is
    counted as status 499 and logged at info level, whatever the app made of it (Starlette's
    ``ClientDisconnect``, or FastAPI's 400 for a body it could not read), never as a 500.
    """

    def __init__(self, app: Any, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status, started, gone = 500, False, False

        async def watched_receive() -> dict:
            nonlocal gone
            message = await receive()
            if message["type"] == "http.disconnect" and not started:
                gone = True
            return message

        async def send_status(message: dict) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = message["status"], True
                ms = (time.perf_counter() - start) * 1e3
                timing = (b"server-timing", f"app;dur={ms:.3f}".encode())
                message = {**message, "headers": [*message.get("headers", []), timing]}
            await send(message)

        try:
            await self.app(scope, watched_receive, send_status)
        except ClientDisconnect:
            gone = True
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            method = scope["method"]
            if gone:
                status = CLIENT_CLOSED
                peer = scope.get("client")
                client = f"{peer[0]}:{peer[1]}" if peer else "a client"
                log.info("%s closed the connection before the answer to %s %s", client, method,
                         scope["path"])  # fmt: skip
            self.metrics.requests.inc(method=method, route=route, status=str(status))
            self.metrics.latency.observe(time.perf_counter() - start, method=method, route=route)


def _openapi(app: FastAPI, state: State) -> dict[str, Any]:
    """The schema, made once the models are loaded: the served names are the examples of every
    ``{name}``, and each served model gives a valid ``:predict`` body as an example (for /docs'
    "try it out", and so that a fuzzer starts from requests that reach the model)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    schema = get_openapi(title=app.title, version=app.version, description=app.description,
                         routes=app.routes)  # fmt: skip
    # The bodies parsed by serving.deps.parse_json: their schemas, as FastAPI writes its own.
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in (PredictRequest,):
        js = model.model_json_schema(ref_template="#/components/schemas/{model}")
        components.update(js.pop("$defs", {}))
        components[model.__name__] = js
    for path in schema["paths"].values():
        for op in path.values():
            for param in op.get("parameters", []):
                if param["name"] == "name" and param["in"] == "path":
                    param["schema"]["examples"] = list(state.models.slots)
    for path in schema["paths"].values():  # serving/security.py answers these before a route
        if "post" in path:
            path["post"]["responses"].setdefault("415", {
                "description": "the body's Content-Type is not the route's",
                "content": {"application/json": {"schema": {"$ref": _PROBLEM}}},
            })  # fmt: skip
    loaded = {k: s.current for k, s in state.models.slots.items() if s.current is not None}
    body = schema["paths"]["/v1/models/{name}:predict"]["post"]["requestBody"]
    body["content"]["application/json"]["examples"] = {
        k: {"summary": f"an instance for {k}", "value": example_request(p)}
        for k, p in loaded.items()
    }
    if len(loaded) == len(state.models.slots):  # complete: keep it
        app.openapi_schema = schema
    return schema


_PROBLEM = "#/components/schemas/Problem"


def example_request(p) -> dict[str, Any]:
    """A valid ``:predict`` body for predictor ``p``: zeros for every input and frame."""
    inst: dict[str, Any] = {}
    if "x" in p.model_inputs:
        inst = {name: [0.0] * p.history for name in p.inputs}
    if "emb" in p.model_inputs:
        inst["embeddings"] = {c: [[0.0] * p.emb_dim] * p.past for c in p.cameras}
    return {"instances": [inst]}


def _clean(err: dict[str, Any]) -> dict[str, Any]:
    """A validation error item without the offending input (it may hold NaN, which JSON
    cannot carry, or megabytes of body)."""
    return {"loc": list(err.get("loc", ())), "msg": str(err.get("msg", "")),
            "type": str(err.get("type", "value_error"))}  # fmt: skip


def _problem(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


def create_app(settings: Settings, state: State | None = None) -> FastAPI:
    """The drivecast serving app for ``settings`` (``state``: a prebuilt one, for tests)."""
    state = state or build_state(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        import torch

        torch.set_num_threads(settings.torch_threads)
        state.models.load_all(strict=False)
        state.models.start(settings.reload_interval_s)
        try:
            yield
        finally:
            state.models.stop()
            if state.sql_pool is not None:
                await state.sql_pool.close()

    app = FastAPI(
        title="drivecast serving",
        version=__version__,
        description="Car-following predictions of the registry's models, on the ETL's features.",
        lifespan=lifespan,
        docs_url=None,  # serving/routes/docs.py serves /docs and /redoc without a CDN
        redoc_url=None,
    )
    app.state.drivecast = state
    browser = (pages.router, sql.router) if settings.sql else (_turned_off(),)
    for r in (models.router, health.router, sessions.router, *browser, docs.router):
        app.include_router(r)
    if settings.sql:
        app.mount("/static/pages", StaticFiles(directory=STATIC), name="pages-static")
    if docs.assets() is not None:
        app.mount(docs.STATIC_URL, StaticFiles(directory=docs.assets()), name="docs-static")

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": [_clean(e) for e in exc.errors()]}, status_code=422)

    @app.exception_handler(InputError)
    async def _bad_input(request: Request, exc: InputError) -> JSONResponse:
        return JSONResponse({"detail": [_clean(e) for e in exc.errors]}, status_code=422)

    @app.exception_handler(SessionNotFound)
    async def _no_session(request: Request, exc: SessionNotFound) -> JSONResponse:
        return _problem(404, exc.args[0])

    @app.exception_handler(SessionConflict)
    async def _conflict(request: Request, exc: SessionConflict) -> JSONResponse:
        return _problem(409, str(exc))

    @app.exception_handler(TooManySessions)
    async def _full(request: Request, exc: TooManySessions) -> JSONResponse:
        return _problem(429, str(exc))

    app.openapi = lambda: _openapi(app, state)
    app.add_middleware(BodyLimit, settings=settings)
    app.add_middleware(Guard, settings=settings)
    app.add_middleware(RequestMetrics, metrics=state.metrics)
    return app


def _turned_off() -> APIRouter:
    """What answers the browser view's and /sql's paths on a server started with --no-sql."""
    router = APIRouter(include_in_schema=False)
    off = "the browser view and /sql are turned off on this server (drivecast serve --no-sql)"

    @router.api_route("/", methods=["GET"])
    @router.api_route("/sql", methods=["GET", "POST"])
    @router.api_route("/segments/{rest:path}", methods=["GET"])
    @router.api_route("/static/pages/{rest:path}", methods=["GET"])
    async def turned_off() -> JSONResponse:
        return _problem(404, off)

    return router
