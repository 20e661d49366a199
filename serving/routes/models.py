"""``/v1/models``: what is served, and predictions (KServe v1 / TF-Serving REST conventions)."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from starlette.concurrency import run_in_threadpool

from serving.deps import Served, ServedDep, State, StateDep, find_slot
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
def list_models(state: StateDep) -> ModelList:
    """Every served model that is loaded."""
    return ModelList(models=[model_info(s, s.current) for s in state.models.slots.values()
                             if s.current is not None])  # fmt: skip


@router.get("/{name}", response_model=ModelInfo, responses=_ERRORS)
def get_model(name: str, state: StateDep) -> ModelInfo:
    """One served model: its inputs (names, units, frames), history, targets and test MAE."""
    slot = find_slot(state.models, name)
    return model_info(slot, slot.current)


def run_forward(state: State, served: Served, arrays: Arrays) -> np.ndarray:
    """One batched forward, counted in the batch-size histogram."""
    out = served.predictor.forward(arrays.x_raw, arrays.emb, arrays.img)
    state.metrics.batch.observe(len(arrays.x_raw), served_as=served.slot.served_as)
    return out


@router.post("/{name}:predict", response_model=PredictResponse, responses=_POST_ERRORS)
def predict(body: PredictRequest, served: ServedDep, state: StateDep) -> PredictResponse:
    """Predict the next frames' targets for each instance, all instances in one forward."""
    limit = state.settings.max_instances
    if len(body.instances) > limit:
        raise HTTPException(413, f"{len(body.instances)} instances; at most {limit} a request")
    p = served.predictor
    arrays = instances_to_arrays(body.instances, p, state.preview_width)
    out = run_forward(state, served, arrays)
    return PredictResponse(predictions=predictions(p, out), model=model_ref(served.slot, p))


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
