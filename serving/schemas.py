"""The API's typed request and response models, derived from feature_store/schema.py.

An instance's fields are the registered ``frames`` features (feature_store/recipes.py), each
typed, described and unit-labelled from its schema column, so no column name is retyped here
and an unknown field is a 422 naming it. Which of them a model needs, and how many frames, is
the model's (``GET /v1/models/{name}``); the server checks that per request.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, WithJsonSchema, create_model
from pydantic_core import PydanticCustomError

from feature_store.recipes import FEATURES
from feature_store.schema import CAMERAS, FRAMES, TIMESTAMP

# A finite number: NaN and inf are refused (422), as are strings and booleans (strict).
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Camera = Literal[CAMERAS]  # type: ignore[valid-type]
Vector = list[Number]


def _flag(value: Any) -> float:
    """A boolean column's value: true, false, 0 or 1 (as a number, what the model reads)."""
    if isinstance(value, bool) or (type(value) in (int, float) and value in (0, 1)):
        return float(value)
    raise PydanticCustomError("flag", "Input should be true, false, 0 or 1 (a boolean)")


Flag = Annotated[
    float,
    PlainValidator(_flag),
    WithJsonSchema({"anyOf": [{"type": "boolean"}, {"type": "number", "enum": [0, 1]}]}),
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def frames_features() -> list[str]:
    """Registered features over ``frames`` columns, in registration order (the API's fields)."""
    return [f.name for f in FEATURES.values() if f.table == FRAMES.name]


def _describe(name: str) -> str:
    col = FRAMES.column(name)
    unit = f" [{col.unit}]" if col.unit else ""
    frame = f", {col.frame} frame" if col.frame else ""
    return f"{col.description}{unit}{frame}"


def _is_flag(name: str) -> bool:
    return pa.types.is_boolean(FRAMES.column(name).type)


def _value(name: str) -> Any:
    """The type of one value of feature ``name``: a flag, or a finite number within the
    column's physical bounds (schema.py), a value outside being a 422 naming the bound."""
    if _is_flag(name):
        return Flag
    lo, hi = FRAMES.column(name).bounds
    return Annotated[float, Field(strict=True, allow_inf_nan=False, ge=lo, le=hi)]


def _feature_fields(series: bool) -> dict[str, Any]:
    fields: dict[str, Any] = {}
    for name in frames_features():
        value = _value(name)
        typ = list[value] if series else value  # type: ignore[valid-type]
        what = "values, oldest first" if series else "value"
        fields[name] = (typ, Field(None, description=f"{_describe(name)}: raw {what}"))
    return fields


Instance = create_model(
    "Instance",
    __config__=ConfigDict(extra="forbid"),
    __doc__=(
        "One vehicle's recent frames: each input feature of the model as raw per-frame values "
        "(as the store's frames table holds them), oldest first, all of one length between the "
        "model's min_history and history. Camera models also take, per camera, per-frame "
        "embeddings (raw vectors of the model's embedding model) or base64 camera JPEGs."
    ),
    **_feature_fields(series=True),
    embeddings=(
        dict[Camera, list[Vector]],
        Field(None, description="camera -> one raw embedding vector per observed frame"),
    ),
    images=(
        dict[Camera, list[str]],
        Field(None, description="camera -> one base64 camera JPEG per observed frame"),
    ),
)

FrameFeatures = create_model(
    "FrameFeatures",
    __config__=ConfigDict(extra="forbid"),
    __doc__="One frame's raw value of each input feature of the model.",
    **_feature_fields(series=False),
)


class ColumnInfo(BaseModel):
    """A model input or output: a frames column, its unit, frame of reference and meaning."""

    name: str
    unit: str
    frame: str
    description: str


class ModelInfo(BaseModel):
    """A served model: what it is, what a request must carry and how good it was on test."""

    served_as: str = Field(description="the name in the URL: the model's, or 'champion'")
    name: str
    version: str
    kind: str = Field(description="torch | tree | idm | trivial (persist, zero)")
    recipe: str
    recipe_id: str
    dataset_id: str
    features: list[ColumnInfo] = Field(description="the input features, in the model's order")
    history: int = Field(description="frames an instance carries: window plus smoothing")
    min_history: int = Field(description="fewest frames (a run that started more recently)")
    past: int = Field(description="observed frames the model reads")
    future: int = Field(description="predicted frames")
    targets: list[ColumnInfo]
    cameras: list[str] = Field(description="camera inputs, in order (empty: none)")
    embedding_model_id: str | None = None
    embedding_dim: int | None = Field(None, description="width of the raw vectors it takes")
    images: bool = Field(description="whether camera JPEGs are accepted for the cameras")
    images_unavailable: str = Field("", description="why not, when they are not")
    test_mae: dict[str, float] = Field(description="test-split MAE per axis (m/s^2)")
    quick: bool = Field(description="a --quick smoke model, not a result")


class ModelList(BaseModel):
    models: list[ModelInfo]


class ModelRef(BaseModel):
    served_as: str
    name: str
    version: str


class PredictRequest(_Strict):
    instances: list[Instance] = Field(min_length=1)  # type: ignore[valid-type]


Prediction = dict[str, list[float]]  # target name -> future values, frame 1 first


class PredictResponse(BaseModel):
    predictions: list[Prediction] = Field(description="per instance: target -> future values")
    model: ModelRef


class FramePrediction(BaseModel):
    timestamp_micros: int = Field(description="the last observed frame")
    frame_index: int = Field(description="its position in the request's frames")
    prediction: Prediction


FeatureValue = float | int | bool | str | list[float] | None


class FramesResponse(BaseModel):
    segment: str
    features: list[dict[str, FeatureValue]] = Field(
        description="per frame in time order: the frames-table columns the ETL would store "
        "(null where the ETL stores NaN)"
    )
    predictions: list[FramePrediction]
    model: ModelRef


class SessionCreate(_Strict):
    model: str | None = Field(None, description="a served name; default the only one served")


class SessionInfo(BaseModel):
    session_id: str
    model: ModelRef
    history: int
    min_history: int
    ttl_s: float


class SessionFrame(_Strict):
    timestamp_micros: int = Field(
        ge=TIMESTAMP.bounds[0], le=TIMESTAMP.bounds[1], strict=True,
        description="the frame's time [us]: the store's range, the epoch to 2**53",
    )  # fmt: skip
    features: FrameFeatures  # type: ignore[valid-type]
    embeddings: dict[Camera, Vector] = Field(None, description="camera -> raw vector")
    images: dict[Camera, str] = Field(None, description="camera -> base64 camera JPEG")


class SessionUpdate(BaseModel):
    session_id: str
    frames: int = Field(description="frames kept in the session's current run")
    run_restarted: bool = Field(description="a time gap started a new run (history reset)")
    ready: bool
    prediction: Prediction | None
    model: ModelRef


class Problem(BaseModel):
    """An error a client can act on."""

    detail: str


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready", "not ready"]
    models: dict[str, str | None] = Field(description="served name -> loaded NAME:VERSION")
