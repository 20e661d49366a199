"""The embedding cache: one home for which images lack vectors, reusing them, and merging new ones.

The ``embeddings`` table (schema.py) holds one vector per camera image per embedding model,
``DIR/embeddings/model_id=<id>/camera=<CAM>/<segment>.parquet``. Its users (the ETL's embedding
stage, the trainer, the server) all go through this module:

- **An image has its vector** under a ``model_id`` when an embeddings row of that id has the
  image's segment, camera and timestamp *and* its ``image_sha256``: a row made from other bytes
  (the segment was re-read from a changed file) is stale and the image counts as missing.
- **A vector is reused by content**: the same bytes give the same vector under one model id,
  so ``known_vectors`` looks vectors up by ``image_sha256`` alone, wherever they were stored,
  and an image seen before (in another segment, another camera, another run) is never
  embedded again.
- **Merging** new vectors into a (segment, camera) file rewrites it atomically (store.py's
  writer): the old rows and the new, one per timestamp, the new winning.
- **A region's crop** (the ``regions`` table) is an image like any other: its vector is stored
  under its model id (the run's model fed each crop at its own size: pipelines/embedding/ids.py's
  ``region_model_id_of``), in the camera partition ``<CAM>.<region>`` (``region_camera``,
  e.g. ``camera=FRONT.lead``), with the crop's own ``image_sha256`` (of its JPEG bytes; the
  ``regions`` row's ``image_sha256`` is its source image's). So a crop has its vector by the
  rule above, a crop seen before is reused by content, and the table's key and schema stay as
  they are: readers of a camera's vectors name the camera, so they never meet a region's.

Nothing here embeds anything or imports torch: callers bring vectors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pds

from feature_store import fsio, schema
from feature_store import store as fstore

_ROW_COLUMNS = ("timestamp_micros", "image_sha256", "embedding")
# Camera names and region names hold underscores (FRONT_LEFT, next_left), never a dot.
REGION_SEP = "."


def region_camera(camera: str, region: str) -> str:
    """The ``embeddings`` camera partition of ``camera``'s ``region`` crops, ``FRONT.lead``."""
    return f"{camera}{REGION_SEP}{region}"


def model_dir(store: str, model_id: str) -> str:
    """The folder of every vector of ``model_id`` (its hive partition, percent-encoded)."""
    # The parent of one camera's partition: store.py's one encoding rule for partition values.
    one_camera = fstore.partition_dir(
        store, schema.EMBEDDINGS, {"model_id": model_id, "camera": "_"}
    )
    return fsio.dirname(one_camera)


def vector_file(store: str, model_id: str, segment: str, camera: str) -> str:
    """The file of ``segment``'s ``camera`` vectors under ``model_id``."""
    return fstore.segment_file(
        store, schema.EMBEDDINGS, segment, {"model_id": model_id, "camera": camera}
    )


def _filters(segments: Sequence[str] | None, cameras: Sequence[str] | None) -> tuple[str, list]:
    sql, params = "", []
    if segments is not None:
        sql += " AND list_contains(?, i.segment)"
        params.append(list(segments))
    if cameras is not None:
        sql += " AND list_contains(?, i.camera)"
        params.append(list(cameras))
    return sql, params


def missing_images(
    store: str,
    model_id: str,
    segments: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    previews: bool = False,
) -> pa.Table:
    """The ``images`` rows (segment, timestamp_micros, camera, image_sha256, and
    ``preview_jpeg`` with ``previews``) that lack their vector under ``model_id`` (module
    docstring), of ``segments`` and ``cameras`` (None: all), ordered by segment, camera, time."""
    from feature_store import catalog  # DuckDB only when asked

    where, params = _filters(segments, cameras)
    cols = "i.segment, i.timestamp_micros, i.camera, i.image_sha256" + (
        ", i.preview_jpeg" if previews else ""
    )
    with catalog.connect(store) as con:
        return con.sql(
            f"""SELECT {cols} FROM images i
                LEFT JOIN (SELECT segment, timestamp_micros, camera, image_sha256
                           FROM embeddings WHERE model_id = ?) e
                  USING (segment, timestamp_micros, camera, image_sha256)
                WHERE e.segment IS NULL {where}
                ORDER BY i.segment, i.camera, i.timestamp_micros""",
            params=[model_id, *params],
        ).to_arrow_table()


def missing_units(
    store: str,
    model_id: str,
    cameras: Sequence[str] | None = None,
    segments: Sequence[str] | None = None,
) -> list[tuple[str, str]]:
    """``(segment, camera)`` pairs with at least one image lacking its vector, sorted."""
    t = missing_images(store, model_id, segments, cameras)
    pairs = zip(t.column("segment").to_pylist(), t.column("camera").to_pylist(), strict=True)
    return sorted(set(pairs))


def counts(
    store: str,
    model_id: str,
    segments: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
) -> tuple[int, int]:
    """``(images with their vector, images)`` of ``segments`` and ``cameras`` (None: all)."""
    from feature_store import catalog

    where, params = _filters(segments, cameras)
    with catalog.connect(store) as con:
        got, total = con.execute(
            f"""SELECT count(e.segment), count(*) FROM images i
                LEFT JOIN (SELECT segment, timestamp_micros, camera, image_sha256
                           FROM embeddings WHERE model_id = ?) e
                  USING (segment, timestamp_micros, camera, image_sha256)
                WHERE true {where}""",
            [model_id, *params],
        ).fetchall()[0]
    return int(got), int(total)


def region_crops(
    store: str,
    model_id: str,
    segments: Sequence[str] | None = None,
    regions: Sequence[str] | None = None,
    jpegs: bool = False,
) -> pa.Table:
    """Every ``regions`` row of ``segments`` and ``regions`` (None: all) as an image to embed:
    ``segment, timestamp_micros, frame_index, camera`` (``region_camera``), ``image_sha256``
    (of the crop's JPEG), ``embedded`` (whether it has its vector under ``model_id``, module
    docstring) and, with ``jpegs``, ``jpeg``; ordered by segment, camera, time."""
    from feature_store import catalog

    sql, params = "", []
    if segments is not None:
        sql += " AND list_contains(?, segment)"
        params.append(list(segments))
    if regions is not None:
        sql += " AND list_contains(?, region)"
        params.append(list(regions))
    with catalog.connect(store) as con:
        return con.sql(
            f"""WITH r AS (
                  SELECT segment, timestamp_micros, frame_index, camera || ? || region AS camera,
                         sha256(jpeg) AS image_sha256, jpeg
                  FROM regions WHERE true {sql})
                SELECT r.segment, r.timestamp_micros, r.frame_index, r.camera, r.image_sha256,
                       e.segment IS NOT NULL AS embedded{", r.jpeg" if jpegs else ""}
                FROM r LEFT JOIN (SELECT segment, timestamp_micros, camera, image_sha256
                                  FROM embeddings WHERE model_id = ?) e
                  USING (segment, timestamp_micros, camera, image_sha256)
                ORDER BY r.segment, r.camera, r.timestamp_micros""",
            params=[REGION_SEP, *params, model_id],
        ).to_arrow_table()


def missing_region_units(
    store: str,
    model_id: str,
    segments: Sequence[str] | None = None,
    regions: Sequence[str] | None = None,
) -> list[tuple[str, str, int]]:
    """``(segment, region camera, crops lacking their vector)`` of every pair with at least
    one such crop, sorted."""
    t = region_crops(store, model_id, segments, regions)
    lacking = pc.invert(t.column("embedded"))
    t = t.filter(lacking)
    pairs = zip(t.column("segment").to_pylist(), t.column("camera").to_pylist(), strict=True)
    n: dict[tuple[str, str], int] = {}
    for pair in pairs:
        n[pair] = n.get(pair, 0) + 1
    return [(seg, cam, k) for (seg, cam), k in sorted(n.items())]


def model_ids(store: str) -> list[str]:
    """Every embedding model id with vectors in the store, sorted."""
    from feature_store import catalog

    rows = catalog.query(store, "SELECT DISTINCT model_id FROM embeddings ORDER BY 1")
    return rows.column(0).to_pylist()


def known_hashes(store: str, model_id: str) -> set[str]:
    """Every ``image_sha256`` already embedded under ``model_id`` (reads only that column)."""
    files = fsio.glob(
        fsio.join(fsio.escape(model_dir(store, model_id)), "**", "*" + fstore.PARQUET)
    )
    if not files:
        return set()
    column = fsio.dataset(files).to_table(columns=["image_sha256"]).column(0)
    return set(pc.unique(column).to_pylist())


def known_vectors(
    store: str, model_id: str, hashes: set[str] | Sequence[str]
) -> dict[str, np.ndarray]:
    """Vectors already stored under ``model_id`` for any of the image ``hashes`` (by content,
    wherever they were stored): sha256 → (D,) float32."""
    root = model_dir(store, model_id)
    wanted = sorted(set(hashes))
    files = fsio.glob(fsio.join(fsio.escape(root), "**", "*" + fstore.PARQUET))
    if not wanted or not files:
        return {}
    table = fsio.dataset(files).to_table(
        columns=["image_sha256", "embedding"],
        filter=pds.field("image_sha256").isin(pa.array(wanted, pa.string())),
    )
    out: dict[str, np.ndarray] = {}
    for sha, vec in zip(
        table.column("image_sha256").to_pylist(), table.column("embedding").to_pylist(), strict=True
    ):
        out.setdefault(sha, np.asarray(vec, np.float32))
    return out


def merge_vectors(
    store: str,
    model_id: str,
    segment: str,
    camera: str,
    rows: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
    keep_existing: bool = True,
) -> str:
    """Merge ``rows`` (``timestamp_micros``, ``image_sha256``, ``embedding``: equal-length
    columns) into the (segment, camera) file of ``model_id``, atomically; returns its path.

    With ``keep_existing`` the file's rows of other timestamps stay and a new row replaces the
    old one of its timestamp; without, the file holds exactly ``rows`` (a unit that embedded
    all of its images). Rows are written in time order. The caller holds the store's lock.
    """
    new = pa.table({
        "timestamp_micros": pa.array(rows["timestamp_micros"], pa.int64()),
        "image_sha256": pa.array(rows["image_sha256"], pa.string()),
        "embedding": pa.array(list(rows["embedding"]), pa.list_(pa.float32())),
    })  # fmt: skip
    path = vector_file(store, model_id, segment, camera)
    if keep_existing and fsio.exists(path):
        old = fsio.read_table(path, columns=list(_ROW_COLUMNS)).cast(new.schema)
        fresh = set(new.column("timestamp_micros").to_pylist())
        keep = [i for i, ts in enumerate(old.column("timestamp_micros").to_pylist())
                if ts not in fresh]  # fmt: skip
        new = pa.concat_tables([old.take(pa.array(keep, pa.int64())), new])
    new = new.take(pc.sort_indices(new, [("timestamp_micros", "ascending")]))
    table = new.append_column("segment", pa.array([segment] * new.num_rows, pa.string()))
    parts = {"model_id": model_id, "camera": camera}
    return fstore.write_table(store, schema.EMBEDDINGS, segment, table, parts, metadata)
