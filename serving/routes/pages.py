"""The browser view's pages: the segments of the store, and one segment with its video.

- ``/``: every segment (split, time of day, weather, location, frames, share of frames with a
  front car, dead letters), sortable in the browser, with each model's MAE on it when the
  store has predictions;
- ``/segments/{segment}``: the paper's video (serving/video_cache.py), plotly charts of the
  same series with a cursor that follows the video, a model/version and camera picker, the
  current frame's objects, links to the segment's rows;
- ``/segments/{segment}/video.mp4``, ``/segments/{segment}/rows/{table}.csv|parquet``;
- ``/static/pages/...`` (serving/static/) and ``/static/plotly.min.js`` (plotly's own bundle).

Pages read the store through a catalog connection per request (``store_connection``, a
dependency tests may override); nothing here writes into the store.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from typing import Annotated, Any, Literal
from urllib.parse import quote, urlencode

import duckdb
import numpy as np
import pyarrow.parquet as pq
from fastapi import APIRouter, Depends, Query
from fastapi.responses import FileResponse, HTMLResponse, Response

from feature_store import catalog
from feature_store.sql_format import format_csv
from serving import segments as sg
from serving import visualize as vz
from serving.deps import State, StateDep
from serving.html import error_page, page, plotly_js
from serving.sql_results import result_of
from serving.video import VideoError
from serving.video_cache import cached_video

router = APIRouter(include_in_schema=False)


def store_connection(state: StateDep) -> Iterator[duckdb.DuckDBPyConnection]:
    """A catalog connection to the served store, for one request."""
    con = catalog.connect(state.settings.store)
    try:
        yield con
    finally:
        con.close()


StoreDep = Annotated[duckdb.DuckDBPyConnection, Depends(store_connection)]
ModelQuery = Annotated[str | None, Query(description="NAME:VERSION whose predictions to show")]
CameraQuery = Annotated[str, Query(description="camera of the video")]


@router.get("/static/plotly.min.js")
async def plotly_bundle() -> FileResponse:
    return FileResponse(plotly_js(), media_type="text/javascript")


@router.get("/", response_class=HTMLResponse)
def index(con: StoreDep, state: StateDep) -> HTMLResponse:
    rows, orphans = sg.segments(con)
    models, errors = sg.errors(con)
    return page("index.html", title="segments", segments=rows, orphans=orphans, models=models,
                errors=errors, store=state.settings.store)  # fmt: skip


def _cameras(con: duckdb.DuckDBPyConnection, segment: str) -> list[str]:
    rows = con.execute(
        "SELECT DISTINCT camera FROM images WHERE segment = ? ORDER BY camera = 'FRONT' DESC, 1",
        [segment],
    ).fetchall()
    return [str(r[0]) for r in rows]


def _unknown_segment(segment: str) -> HTMLResponse:
    return error_page(404, f"segment {segment!r} is not in the store (the list: /)")


def _choose(
    state: State, con: duckdb.DuckDBPyConnection, segment: str, model: str | None, camera: str
) -> tuple[list[str], str | None, list[str]] | HTMLResponse:
    """(the segment's model versions, the one to show, its cameras), or the error page of a
    ``model`` or ``camera`` the segment does not have (422, naming the field). A segment with
    no camera images at all (a WOMD scenario, an ETL without previews) has no camera to pick:
    its page shows the series without a video, and its video is a 404."""
    models = sg.model_versions(con, segment)
    if model is None and models:
        served = [f"{s.current.name}:{s.current.version}" for s in state.models.slots.values()
                  if s.current is not None]  # fmt: skip
        model = next((m for m in served if m in models), models[0])
    elif model is not None and model not in models:
        have = ", ".join(models) or "none"
        return error_page(422, f"model: no predictions of {model!r} here (have: {have})")
    cameras = _cameras(con, segment)
    if cameras and camera not in cameras:  # none at all: the page without a video
        have = ", ".join(cameras) or "none"
        return error_page(422, f"camera: segment has no {camera!r} images (cameras: {have})")
    return models, model, cameras


def _values(a: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, dtype=float)]


def page_data(s: vz.SegmentSeries, objects: dict[int, list[list[Any]]]) -> dict[str, Any]:
    """What the page's script draws: the video's series, one entry per frame (NaN as null)."""
    return {
        "fps": vz.FPS,
        "frame_index": s.frame_index.tolist(),
        "timestamp_micros": s.timestamp_micros.tolist(),
        "true": {axis: _values(v) for axis, v in s.true.items()},
        "predicted": {axis: _values(v) for axis, v in (s.predicted or {}).items()} or None,
        "targets": s.target,
        "model": s.model,
        "speed_mps": _values(s.speed_mps),
        "gap_m": _values(s.gap_m),
        "front_id": s.front_id,
        "paper_front_id": s.paper_front_id,
        "object_columns": len(sg.OBJECT_COLUMNS),
        "has_boxes": s.has_boxes,
        "objects": {str(k): v for k, v in objects.items()},
    }


def _quote(segment: str) -> str:
    return quote(segment, safe="")


@router.get("/segments/{segment:path}/video.mp4")
def segment_video(
    segment: str, con: StoreDep, state: StateDep, model: ModelQuery = None,
    camera: CameraQuery = "FRONT",
) -> Response:  # fmt: skip
    """The segment's video (H.264 MP4), made on the first request of its key and cached."""
    if sg.segment(con, segment) is None:
        return _unknown_segment(segment)
    chosen = _choose(state, con, segment, model, camera)
    if isinstance(chosen, HTMLResponse):
        return chosen
    _, model, _ = chosen
    s = state.settings
    try:
        path = cached_video(con, s.store, s.cache_root, segment, camera, model)
    except vz.VisualizeError as exc:
        return error_page(404, str(exc))
    except VideoError as exc:
        return error_page(503, f"cannot make the video here: {exc}")
    return FileResponse(path, media_type="video/mp4")


@router.get("/segments/{segment:path}/rows/{table}.{fmt}")
def segment_rows(
    segment: str, table: str, fmt: Literal["csv", "parquet"], con: StoreDep
) -> Response:
    """The segment's rows of view ``table`` (any view with a ``segment`` column)."""
    if sg.segment(con, segment) is None:
        return _unknown_segment(segment)
    try:
        rows = sg.segment_rows(con, table, segment)
    except KeyError:
        have = ", ".join(sg.segment_tables(con))
        return error_page(404, f"table: no view {table!r} with segments (views: {have})")
    name = f"{segment}-{table}.{fmt}"
    headers = {"content-disposition": f'attachment; filename="{_quote(name)}"'}
    if fmt == "csv":
        return Response(format_csv(result_of(rows)), media_type="text/csv", headers=headers)
    buf = io.BytesIO()
    pq.write_table(rows, buf)
    return Response(buf.getvalue(), media_type="application/vnd.apache.parquet", headers=headers)


# A segment name may hold "/" (a WOMD follower's, <scenario id>/<track id>, sent as %2F and
# decoded before routing), so every segment route takes a path; the page's, which would also
# match the video's and the rows' URLs, is declared after them, and routes match in order.
@router.get("/segments/{segment:path}", response_class=HTMLResponse)
def segment_page(
    segment: str, con: StoreDep, state: StateDep, model: ModelQuery = None,
    camera: CameraQuery = "FRONT",
) -> HTMLResponse:  # fmt: skip
    seg = sg.segment(con, segment)
    if seg is None:
        return _unknown_segment(segment)
    chosen = _choose(state, con, segment, model, camera)
    if isinstance(chosen, HTMLResponse):
        return chosen
    models, model, cameras = chosen
    series = vz.load_series(con, segment, camera, model, images=bool(cameras))
    data = page_data(series, sg.objects_by_frame(con, segment, camera))
    data["rollouts"] = sg.rollouts(con, segment)
    query = {"camera": camera, **({"model": model} if model else {})}
    video_url = f"/segments/{_quote(segment)}/video.mp4?{urlencode(query)}" if cameras else None
    return page("segment.html", title=segment, seg=seg, models=models, model=model,
                cameras=cameras, camera=camera, notes=series.notes, video_url=video_url,
                data=data, object_columns=sg.OBJECT_COLUMNS,
                tables=sg.segment_tables(con))  # fmt: skip
