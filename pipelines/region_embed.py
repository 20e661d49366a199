"""The regions' embeddings: the run's ResNet on each crop of the ``regions`` table, cached as
every image's vector is (feature_store/embeddings.py: under the id of the run's model fed each
crop at its own size, ``region_spec`` of embedding/ids.py, in the camera partition
``<CAM>.<region>``, keyed by the crop's own bytes).

The ETL calls ``embed_regions`` after its pipeline, in its own process, when a run cuts
regions (``--regions``) and embeds (``--cameras`` not none). The crops are then in the store,
small JPEGs (64x64 px, 256x64 px), so a segment's crops are read back from the ``regions``
table in one query instead of being carried through the pipeline next to the images.

A crop is decoded in full and fed at its own size (``decode_native``; the crops of one unit
share their region's size, so they batch): the preprocessing the model id names. So a crop's
vector under a model id is the model applied to those bytes, wherever they came from, and it
is never computed twice.

A unit is one (segment, region camera): its file holds exactly the unit's crops now in the
store (rows of a re-cut segment's old crops go). A crop that does not decode gets a dead letter
of stage ``embed`` in the unit's letters file (as a camera image's), which the plan takes as
final (plan.missing_region_units), so it is not retried by every run.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from feature_store import embeddings as emb
from feature_store import fsio, schema
from pipelines.dead_letters import dead_letter, embed_letters_name, write_letters

log = logging.getLogger("drivecast.etl")


@dataclass
class RegionOutcome:
    """What embedding one (segment, region camera) unit did: crops seen, embedded, found in
    the cache (this unit's file or any other under the model id), and failed to decode."""

    segment: str
    camera: str
    n_crops: int = 0
    n_embedded: int = 0
    n_cached: int = 0
    n_failed: int = 0


def crop_name(segment: str, frame_index: int, camera: str) -> str:
    """How an error names one crop: its segment, frame and region camera."""
    return f"{schema.REGIONS.name} {segment} #{frame_index} {camera}"


def _unit_vectors(store: str, model_id: str, segment: str, camera: str) -> dict[str, np.ndarray]:
    path = emb.vector_file(store, model_id, segment, camera)
    if not fsio.exists(path):
        return {}
    t = fsio.read_table(path, columns=["image_sha256", "embedding"])
    return {
        s: np.asarray(v, np.float32)
        for s, v in zip(t.column(0).to_pylist(), t.column(1).to_pylist(), strict=True)
    }


def embed_region_units(
    store: str,
    embedder,
    segment: str,
    cameras: Sequence[str],
    known: set[str] | None = None,
) -> list[RegionOutcome]:
    """Embed what ``segment``'s region ``cameras`` (``emb.region_camera`` names) lack and
    rewrite their files; ``known``: hashes embedded anywhere under the model id. A unit whose
    crops all have their vector rewrites nothing."""
    model_id = embedder.model_id
    t = emb.region_crops(store, model_id, [segment], jpegs=True)
    out = []
    for camera in cameras:
        rows = t.filter(np.asarray(t.column("camera").to_pylist(), dtype=object) == camera)
        outcome = RegionOutcome(segment, camera, n_crops=rows.num_rows)
        out.append(outcome)
        if all(rows.column("embedded").to_pylist()):
            outcome.n_cached = rows.num_rows
            continue
        ts = rows.column("timestamp_micros").to_pylist()
        frames = rows.column("frame_index").to_pylist()
        shas = rows.column("image_sha256").to_pylist()
        jpegs = rows.column("jpeg").to_pylist()
        have = _unit_vectors(store, model_id, segment, camera)
        if known:
            have.update(emb.known_vectors(store, model_id, (set(shas) - set(have)) & known))
        first: dict[str, int] = {}  # one embedding per content
        for i, sha in enumerate(shas):
            first.setdefault(sha, i)
        todo = [i for sha, i in first.items() if sha not in have]
        names = [crop_name(segment, frames[i], camera) for i in todo]
        result = embedder.try_embed_jpegs([jpegs[i] for i in todo], names)
        for j, vec in zip(result.indices, result.vectors, strict=True):
            have[shas[todo[j]]] = vec
        ok = set(result.indices)
        failed = [j for j in range(len(todo)) if j not in ok]  # the errors' order
        bad = {shas[todo[j]]: e for j, e in zip(failed, result.errors, strict=True)}
        letters = [
            dead_letter(schema.REGIONS.name, frames[i], "embed", str(bad[sha]), segment)
            for i, sha in enumerate(shas)
            if sha in bad
        ]
        write_letters(store, embed_letters_name(segment, model_id, camera), letters)
        keep = [i for i, sha in enumerate(shas) if sha in have]
        vectors = {
            "timestamp_micros": [ts[i] for i in keep],
            "image_sha256": [shas[i] for i in keep],
            "embedding": [have[shas[i]] for i in keep],
        }
        emb.merge_vectors(store, model_id, segment, camera, vectors, embedder.describe(),
                          keep_existing=False)  # fmt: skip
        outcome.n_embedded = len(result.indices)
        outcome.n_failed = len(result.errors)
        computed = {shas[i] for i in todo}
        outcome.n_cached = sum(sha not in computed for sha in shas)
    return out


def embed_regions(store: str, embedder, units: Sequence[tuple[str, str]]) -> list[RegionOutcome]:
    """Embed the crops that the ``(segment, region camera)`` ``units`` lack (the caller holds
    the store's lock); returns one outcome per unit, in segment order."""
    known = emb.known_hashes(store, embedder.model_id)
    by_segment: dict[str, list[str]] = {}
    for segment, camera in units:
        by_segment.setdefault(segment, []).append(camera)
    out = []
    for k, (segment, cameras) in enumerate(sorted(by_segment.items()), 1):
        start = time.perf_counter()
        done = embed_region_units(store, embedder, segment, cameras, known)
        new = sum(o.n_embedded for o in done)
        log.info("[%d/%d] region crops of %s: %d new, %d cached (%.1f crops/s)", k,
                 len(by_segment), segment, new, sum(o.n_cached for o in done),
                 new / max(time.perf_counter() - start, 1e-9))  # fmt: skip
        out += done
    return out
