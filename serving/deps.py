"""Typed dependencies of the routers: the app's state, and the served model a URL names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from serving.loader import ModelSet, Slot
from serving.metrics import Metrics
from serving.predictor import Predictor
from serving.sessions import SessionStore
from serving.settings import Settings
from serving.sql_pool import QueryPool


@dataclass
class State:
    """What one app instance holds (``app.state.drivecast``), made by ``create_app``."""

    settings: Settings
    models: ModelSet
    sessions: SessionStore
    metrics: Metrics
    tolerance_m: float
    preview_width: int | None
    sql_pool: QueryPool | None = None  # /sql's query processes, made on the first query


# The dependencies are ``async`` (they never block): FastAPI runs a plain ``def`` dependency on
# its thread pool, and each hop costs a thread wake-up, several ms on a busy machine.
async def get_state(request: Request) -> State:
    return state_of(request)


def state_of(request: Request) -> State:
    return request.app.state.drivecast


StateDep = Annotated[State, Depends(get_state)]


@dataclass(frozen=True)
class Served:
    """The slot a URL names and the predictor it serves at the request's start (kept for the
    whole request, so a champion swap never changes the model under it)."""

    slot: Slot
    predictor: Predictor


def find_slot(models: ModelSet, name: str) -> Slot:
    """The slot served as ``name``, or serving a model named ``name``; 404 otherwise, 503 while
    it has nothing loaded."""
    slot = models.get(name)
    if slot is None:
        matches = [s for s in models.slots.values() if s.current and s.current.name == name]
        slot = matches[0] if len(matches) == 1 else None
    if slot is None:
        names = ", ".join(models.slots)
        raise HTTPException(404, f"no served model {name!r}; this server serves: {names}")
    if slot.current is None:
        raise HTTPException(503, f"{slot.served_as} has no model loaded yet: {slot.error}")
    return slot


async def get_served(name: str, state: StateDep) -> Served:
    slot = find_slot(state.models, name)
    # A slot's predictor is only ever replaced by another one, never by None (serving/loader.py).
    return Served(slot, slot.current)


ServedDep = Annotated[Served, Depends(get_served)]


M = TypeVar("M", bound=BaseModel)


def parse_json(body: bytes, model: type[M]) -> M:
    """``body`` validated as ``model`` straight from its bytes (pydantic's JSON parser): for a
    256-instance body 2-3x faster than FastAPI's ``json.loads`` followed by validation of the
    Python objects. Errors are FastAPI's 422 items (``RequestValidationError``), located under
    ``body``. The route documents the body itself (``documented_body``; serving/app.py fills in
    the schema)."""
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise RequestValidationError(
            [{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]
        ) from None


def documented_body(model: type[BaseModel]) -> dict[str, Any]:
    """``openapi_extra`` declaring the JSON body of a route that reads it with ``parse_json``."""
    ref = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": ref}}}}
