"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response

from serving.deps import StateDep
from serving.metrics import CONTENT_TYPE
from serving.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process answers."""
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, responses={503: {"model": Ready}})
async def readyz(state: StateDep, response: Response) -> Ready:
    """Every served name has a model loaded (503 until then)."""
    models = {
        k: f"{s.current.name}:{s.current.version}" if s.current else None
        for k, s in state.models.slots.items()
    }
    ready = state.models.ready
    if not ready:
        response.status_code = 503
    return Ready(status="ready" if ready else "not ready", models=models)


@router.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
async def metrics(state: StateDep) -> Response:
    """Prometheus text exposition: requests, latency, batch sizes, models, reloads, sessions."""
    state.metrics.sessions.set(len(state.sessions))
    return Response(state.metrics.render(), media_type=CONTENT_TYPE)
