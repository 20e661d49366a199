"""``/v1/sessions``: per-vehicle online history, one frame per call (serving/sessions.py)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response

from serving.deps import Served, StateDep, find_slot
from serving.describe import model_ref, predictions
from serving.inputs import (
    Arrays,
    InputError,
    camera_inputs,
    check_features,
    check_vector,
    decode_b64,
    problem,
)
from serving.predictor import Predictor, smooth
from serving.routes.models import offload_if_large, run_forward
from serving.schemas import (
    Problem,
    SessionCreate,
    SessionFrame,
    SessionInfo,
    SessionUpdate,
)
from serving.sessions import Frame, SessionConflict, VehicleSession

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])
_NOT_FOUND = {404: {"model": Problem, "description": "no open session with this id"}}
_UNREADABLE = {400: {"model": Problem, "description": "the body cannot be read (e.g. not UTF-8)"}}


def _served(state, served_as: str) -> Served:
    slot = find_slot(state.models, served_as)
    return Served(slot, slot.current)


@router.post(
    "",
    status_code=201,
    response_model=SessionInfo,
    responses=_UNREADABLE
    | {
        404: {"model": Problem, "description": "no such served model"},
        413: {"model": Problem, "description": "the body is over the limit"},
        429: {"model": Problem, "description": "the server's session limit is reached"},
        503: {"model": Problem, "description": "the served name has no model loaded yet"},
    },
)
async def create_session(body: SessionCreate, state: StateDep, request: Request) -> SessionInfo:
    """Open a session for one vehicle on a served model (default: the only one served)."""
    name = body.model
    if name is None:
        if len(state.models.slots) != 1:
            raise HTTPException(404, f"name a model; served: {', '.join(state.models.slots)}")
        name = next(iter(state.models.slots))
    served = _served(state, name)
    p = served.predictor
    client = request.client.host if request.client else ""
    s = state.sessions.create(served.slot.served_as, p.history, p.embedding_model_id, client)
    return SessionInfo(session_id=s.session_id, model=model_ref(served.slot, p),
                       history=p.history, min_history=p.past,
                       ttl_s=state.settings.session_ttl_s)  # fmt: skip


def _frame(body: SessionFrame, s: VehicleSession, p: Predictor) -> Frame:
    """The frame's values and camera vectors, checked against the model (422 naming fields)."""
    errors: list = []
    present = {k for k in body.features.model_fields_set if getattr(body.features, k) is not None}
    check_features(present, p, ("body", "features"), errors)
    if p.embedding_model_id != s.embedding_model_id:
        raise SessionConflict("the served model now reads other camera vectors: open a new session")
    vectors: dict[str, np.ndarray] = {}
    jpegs, names, cams = [], [], []
    if "img" in p.model_inputs:
        errors.append(problem(("body", "images"), f"{p.name} is an image model: use :predict"))
    else:
        for _, cam, field, given in camera_inputs(body.embeddings, body.images, p, ("body",),
                                                  errors):  # fmt: skip
            where = ("body", field, cam)
            if field == "images":
                jpegs.append(decode_b64(given, where, errors))
                names.append(".".join(where))
                cams.append(cam)
            elif check_vector(given, p, where, errors):
                vectors[cam] = np.asarray(given, np.float32)
    if errors:
        raise InputError(errors)
    if jpegs:
        from pipelines.embedding.decode import ImageDecodeError

        try:
            for cam, v in zip(cams, p.encode(jpegs, names), strict=True):
                vectors[cam] = v
        except ImageDecodeError as exc:
            raise InputError([problem(tuple(exc.name.split(".")), exc.reason)]) from exc
    values = {n: float(getattr(body.features, n)) for n in present}
    return Frame(body.timestamp_micros, values, vectors)


@router.post(
    "/{session_id}/frames",
    response_model=SessionUpdate,
    responses=_NOT_FOUND | _UNREADABLE | {
        409: {"model": Problem, "description": "time went backwards, or the model changed"},
        413: {"model": Problem, "description": "the body is over the limit"},
        503: {"model": Problem, "description": "the served name has no model loaded yet"},
    },
)  # fmt: skip
async def append_frame(session_id: str, body: SessionFrame, state: StateDep) -> SessionUpdate:
    """Append one frame; once the session holds ``min_history`` frames of its run, the
    prediction for the frames after this one."""
    s = state.sessions.get(session_id)
    served = _served(state, s.served_as)
    return await offload_if_large(lambda: _append(body, s, served, state), 1, bool(body.images))


def _append(body: SessionFrame, s: VehicleSession, served: Served, state) -> SessionUpdate:
    p = served.predictor
    with s.lock:
        frame = _frame(body, s, p)
        restarted = s.append(frame)
        state.sessions.touch(s)  # only an accepted frame keeps the session alive
        ready = len(s.frames) >= p.past
        arrays = None
        if ready:
            series = s.series(p.inputs)  # (L, F)
            x_raw = smooth(series[None], p.recipe)
            emb = s.vectors(p.cameras, p.past)[None] if "emb" in p.model_inputs else None
            arrays = Arrays(x_raw, emb)
        n = len(s.frames)
    pred = None
    if arrays is not None:
        pred = predictions(p, run_forward(state, served, arrays))[0]
    return SessionUpdate(session_id=s.session_id, frames=n, run_restarted=restarted,
                         ready=ready, prediction=pred, model=model_ref(served.slot, p))  # fmt: skip


@router.delete("/{session_id}", status_code=204, response_class=Response, responses=_NOT_FOUND)
async def close_session(session_id: str, state: StateDep) -> Response:
    """Close a session."""
    state.sessions.delete(session_id)
    return Response(status_code=204)
