"""The embedding stage of the ETL: one (segment, camera) unit in, its embeddings file out.

A unit carries a reference to the segment file, never image bytes, so nothing heavy passes
through a shuffle; the bytes are read here, where they are embedded. The cache is keyed by
``(model_id, image_sha256)``: an image whose vector exists under the model id (in this
segment's file or in any other) is never embedded again.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq

from feature_store import embeddings as emb
from feature_store import schema
from feature_store import store as fs
from pipelines.dead_letters import WHOLE_FILE, dead_letter, write_letters
from pipelines.embedding.decode import image_sha256
from pipelines.units import EmbedUnit
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import CAMERA_ENUM

EMBED_FIELDS = ("context", "timestamp_micros", "images")


@dataclass
class EmbedOutcome:
    """What embedding one unit did: images seen, embedded, found in the cache, failed.

    ``error``: why the unit could not be embedded at all (empty when it was); its vectors are
    then missing from the store, and the next run's plan finds the unit again.
    """

    segment: str
    camera: str
    n_images: int = 0
    n_embedded: int = 0
    n_cached: int = 0
    n_failed: int = 0
    seconds: float = 0.0
    error: str = ""


def letters_name(unit: EmbedUnit, model_id: str) -> str:
    """The dead-letter file name of one embedding unit."""
    return f"{unit.segment}.embed.{model_id}.{unit.camera}"


def previewed(store: str, unit: EmbedUnit) -> set[tuple[int, str]] | None:
    """``(timestamp_micros, image_sha256)`` of the unit's rows in the ``images`` table: the
    images of frames that entered the store (a rejected frame's image is not embedded). None
    when the store has no images file of the unit (then every image of the source is)."""
    mark = f"{os.sep}camera={unit.camera}{os.sep}"
    paths = [p for p in fs.segment_files(store, schema.IMAGES, unit.segment) if mark in p]
    if not paths:
        return None
    out: set[tuple[int, str]] = set()
    for path in paths:
        t = pq.read_table(path, columns=[schema.TIMESTAMP.name, schema.IMAGE_SHA256.name])
        out.update(zip(t.column(0).to_pylist(), t.column(1).to_pylist(), strict=True))
    return out


def camera_jpegs(
    unit: EmbedUnit, report, keep: set[tuple[int, str]] | None = None
) -> list[tuple[int, str, bytes]]:
    """``(timestamp_micros, sha256, jpeg)`` of the unit's camera images, in time order (only
    those in ``keep``, when given)."""
    want = CAMERA_ENUM.Value(unit.camera)
    out = []
    for _, frame in read_frames(unit.source, on_error="skip", report=report, fields=EMBED_FIELDS):
        if frame.context.name != unit.segment:
            continue
        for image in frame.images:
            if image.name == want:
                data = bytes(image.image)
                row = (int(frame.timestamp_micros), image_sha256(data), data)
                if keep is None or row[:2] in keep:
                    out.append(row)
    out.sort(key=lambda r: r[0])
    return out


def embed_unit(unit: EmbedUnit, embedder, store: str, known: set[str] | None = None):
    """Embed what the unit lacks and rewrite its file; returns (EmbedOutcome, dead letters).

    ``known``: hashes already embedded anywhere under the model id (checked before embedding).
    Rewrites nothing when every image of the unit is already in its file.
    """
    start = time.perf_counter()
    model_id = embedder.model_id
    path = emb.vector_file(store, model_id, unit.segment, unit.camera)
    have: dict[str, np.ndarray] = {}
    if os.path.exists(path):
        t = pq.read_table(path, columns=["image_sha256", "embedding"])
        have = {
            s: np.asarray(v, np.float32)
            for s, v in zip(t.column(0).to_pylist(), t.column(1).to_pylist(), strict=True)
        }
    from_file = len(have)
    letters: list[dict] = []
    read_errors: list = []  # the segment stage dead-letters these already; counted only

    images = camera_jpegs(unit, read_errors.append, previewed(store, unit))
    outcome = EmbedOutcome(unit.segment, unit.camera, n_images=len(images))
    missing = {sha for _, sha, _ in images if sha not in have}
    if not missing:
        outcome.n_cached = len(images)
        outcome.seconds = time.perf_counter() - start
        return outcome, letters
    if known:
        have.update(emb.known_vectors(store, model_id, missing & known))
    todo = [(ts, sha, jpeg) for ts, sha, jpeg in images if sha not in have]
    seen: set[str] = set()
    todo = [r for r in todo if not (r[1] in seen or seen.add(r[1]))]  # one embedding per content
    names = [f"{unit.source.display} {unit.camera} t={ts}" for ts, _, _ in todo]
    result = embedder.try_embed_jpegs([j for _, _, j in todo], names)
    for i, vec in zip(result.indices, result.vectors, strict=True):
        have[todo[i][1]] = vec
    for err in result.errors:
        letters.append(
            dead_letter(unit.source.display, WHOLE_FILE, "embed", str(err), unit.segment)
        )
    outcome.n_embedded = len(result.indices)
    outcome.n_failed = len(result.errors)
    outcome.n_cached = len(images) - len(todo)
    write_letters(store, letters_name(unit, model_id), letters)
    if len(have) == from_file and os.path.exists(path):
        outcome.seconds = time.perf_counter() - start
        return outcome, letters  # nothing new to add: leave the file as it is
    rows = [(ts, sha) for ts, sha, _ in images if sha in have]
    vectors = {
        "timestamp_micros": [ts for ts, _ in rows],
        "image_sha256": [sha for _, sha in rows],
        "embedding": [have[sha] for _, sha in rows],
    }
    emb.merge_vectors(store, model_id, unit.segment, unit.camera, vectors, embedder.describe(),
                      keep_existing=False)  # fmt: skip
    outcome.seconds = time.perf_counter() - start
    return outcome, letters
