"""``/v1/models``: what is served, and predictions (KServe v1 / TF-Serving REST conventions)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Annotated, TypeVar

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from serving.deps import (
    Served,
    ServedDep,
    State,
    StateDep,
    documented_body,
    find_slot,
    parse_json,
    state_of,
)
from serving.describe import model_info, model_ref, predictions
from serving.inputs import Arrays, instances_to_arrays
from serving.schemas import (
    FramePrediction,
    FramesResponse,
    ModelInfo,
    ModelList,
    PredictRequest,
    PredictResponse,
    Problem,
)

router = APIRouter(prefix="/v1/models", tags=["models"])
# Requests of at most this many instances (and no images) run on the event loop.
INLINE_INSTANCES = 16
T = TypeVar("T")
TFRECORD = "application/x-tfrecord"
_ERRORS = {
    404: {"model": Problem, "description": "no such served model"},
    503: {"model": Problem, "description": "the served name has no model loaded yet"},
}
_POST_ERRORS = _ERRORS | {
    400: {"model": Problem, "description": "the body cannot be read (e.g. not UTF-8)"},
    413: {"model": Problem, "description": "the body is over the limit"},
}


@router.get("", response_model=ModelList)
async def list_models(state: StateDep) -> ModelList:
    """Every served model that is loaded."""
    return ModelList(models=[model_info(s, s.current) for s in state.models.slots.values()
                             if s.current is not None])  # fmt: skip


@router.get("/{name}", response_model=ModelInfo, responses=_ERRORS)
async def get_model(name: str, state: StateDep) -> ModelInfo:
    """One served model: its inputs (names, units, frames), history, targets and test MAE."""
    slot = find_slot(state.models, name)
    return model_info(slot, slot.current)


async def offload_if_large(work: Callable[[], T], instances: int, images: bool) -> T:
    """Run ``work`` on the event loop when it is small (a few ms: no thread hop), else on the
    thread pool (a large batch or images to embed must not hold up other requests)."""
    if instances <= INLINE_INSTANCES and not images:
        return work()
    return await run_in_threadpool(work)


def run_forward(state: State, served: Served, arrays: Arrays) -> np.ndarray:
    """One batched forward, counted in the batch-size histogram."""
    out = served.predictor.forward(arrays.x_raw, arrays.emb, arrays.img)
    state.metrics.batch.observe(len(arrays.x_raw), served_as=served.slot.served_as)
    return out


@router.post(
    "/{name}:predict",
    response_model=PredictResponse,
    responses=_POST_ERRORS,
    openapi_extra=documented_body(PredictRequest),
)
async def predict(name: str, request: Request) -> Response:
    """Predict the next frames' targets for each instance, all instances in one forward."""
    # The hot path of a simulator's requests, so no injected dependencies and no response_model
    # pass: FastAPI's resolution of four dependencies and its validation and serialisation of
    # the returned model were a third of the app's own time on a one-instance request
    # (benchmarks/HISTORY.md). The checks keep their order: the body (422), then the model (404).
    # The response is the same typed PredictResponse, dumped once.
    state = state_of(request)
    body = parse_json(await request.body(), PredictRequest)
    slot = find_slot(state.models, name)
    served = Served(slot, slot.current)
    limit = state.settings.max_instances
    if len(body.instances) > limit:
        raise HTTPException(413, f"{len(body.instances)} instances; at most {limit} a request")
    p = served.predictor

    def work() -> Response:
        t0 = time.perf_counter()
        arrays = instances_to_arrays(body.instances, p, state.preview_width)
        t1 = time.perf_counter()
        out = run_forward(state, served, arrays)
        t2 = time.perf_counter()
        typed = PredictResponse(predictions=predictions(p, out), model=model_ref(slot, p))
        # Beside the app's total time: the inputs' checks and smoothing, of which the
        # smoothing, and the forward. Smoothing and forward are the bare predictor's work
        # (serving.predictor), so the app's time less those two is this request's overhead,
        # measured on the same request (benchmarks/serve.py).
        timing = (f"inputs;dur={(t1 - t0) * 1e3:.3f}, smooth;dur={arrays.smooth_s * 1e3:.3f}, "
                  f"model;dur={(t2 - t1) * 1e3:.3f}")  # fmt: skip
        return Response(typed.model_dump_json(), media_type="application/json",
                        headers={"server-timing": timing})  # fmt: skip

    return await offload_if_large(work, len(body.instances), any(i.images for i in body.instances))


@router.post(
    "/{name}:predict_frames",
    response_model=FramesResponse,
    responses=_POST_ERRORS
    | {400: {"model": Problem, "description": "the body is not usable Frames"}},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                media: {"schema": {"type": "string", "format": "binary"}}
                for media in (TFRECORD, "application/octet-stream")
            },
        }
    },
)
async def predict_frames(
    request: Request,
    served: ServedDep,
    state: StateDep,
    every: Annotated[bool, Query(description="predict after every frame with history")] = False,
) -> FramesResponse:
    """TFRecord records of consecutive Frames of one segment → the features the ETL would
    store for them, and predictions after the last frame (``every``: after each frame)."""
    body = await request.body()
    p = served.predictor

    def work() -> FramesResponse:
        # Imported here: the reader pulls in Beam's filesystems, which only this route needs.
        from serving.frames import FramesError, frames_arrays, parse_frames

        try:
            parsed = parse_frames(body, state.tolerance_m, p.cameras)
            rows, arrays = frames_arrays(parsed, p, every, state.preview_width)
        except FramesError as exc:
            raise HTTPException(400, str(exc)) from exc
        out = run_forward(state, served, arrays)
        ts, fi = parsed.columns["timestamp_micros"], parsed.columns["frame_index"]
        preds = [
            FramePrediction(timestamp_micros=int(ts[r[-1]]), frame_index=int(fi[r[-1]]),
                            prediction=pr)
            for r, pr in zip(rows, predictions(p, out), strict=True)
        ]  # fmt: skip
        return FramesResponse(segment=parsed.segment, features=parsed.rows(), predictions=preds,
                              model=model_ref(served.slot, p))  # fmt: skip

    return await run_in_threadpool(work)
