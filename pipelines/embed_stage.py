"""The embedding stage of the ETL: one (segment, camera) unit in, its embeddings file out, and,
for a unit of a segment processed in the same run (``unit.images``), its ``images`` file too.

A unit carries a reference to the segment file, never image bytes, so nothing heavy passes
through a shuffle; the bytes are read here, where they are embedded. Each image is decoded once:
its preview and its embedding input come from the same pixels (pipelines/previews.py; two
decodes only for previews wider than the embedding input needs). The cache is keyed by
``(model_id, image_sha256)``: an image whose vector exists under the model id (in this
segment's file or in any other) is never embedded again, and is decoded (once) only when the
unit makes its preview.

An image that cannot be decoded for its preview is left out of ``images`` with a dead letter of
stage ``images``; one that has a preview but cannot be embedded, a letter of stage ``embed``,
which the plan takes as final (plan.missing_embedding_units), so a permanently bad image is not
retried by every run. Both name the file and the record index. A failure of the environment (a
read error, a full disk) raises: nothing of the unit is claimed, and the next run retries it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from feature_store import embeddings as emb
from feature_store import fsio, schema
from feature_store import store as fstore
from pipelines.dead_letters import dead_letter, embed_letters_name, write_letters
from pipelines.embedding.decode import (
    ImageDecodeError,
    decode_image,
    embedding_input,
    image_sha256,
)
from pipelines.failures import describe, is_environmental
from pipelines.ledger import write_embedded_images
from pipelines.previews import (
    Preview,
    decode_for_preview,
    images_columns,
    preview_from_pixels,
    shares_decode,
)
from pipelines.waymo import v2
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import CAMERA_ENUM
from pipelines.work_items import EmbedUnit

EMBED_FIELDS = ("context", "timestamp_micros", "images")


@dataclass
class EmbedOutcome:
    """What embedding one unit did: images seen, embedded, found in the cache, failed, and
    previews written (units with ``images`` only).

    ``error``: why the unit could not be embedded at all (empty when it was); its vectors (and
    its images file, if it writes one) are then missing from the store, and the next run's plan
    finds the unit (or its segment) again.
    """

    segment: str
    camera: str
    n_images: int = 0
    n_embedded: int = 0
    n_cached: int = 0
    n_failed: int = 0
    n_previews: int = 0
    seconds: float = 0.0
    error: str = ""


@dataclass(frozen=True)
class CameraImage:
    """One image of a unit's camera: where it is, its content hash and bytes.

    ``frame_index``: the frame's position in the store (-1 for a unit without ``images``)."""

    record_index: int
    frame_index: int
    timestamp_micros: int
    sha256: str
    jpeg: bytes


def letters_name(unit: EmbedUnit, model_id: str) -> str:
    """The dead-letter file name of one embedding unit."""
    return embed_letters_name(unit.segment, model_id, unit.camera)


def previewed(store: str, unit: EmbedUnit) -> set[tuple[int, str]] | None:
    """``(timestamp_micros, image_sha256)`` of the unit's rows in the ``images`` table: the
    images of frames that entered the store (a rejected frame's image is not embedded). None
    when the store has no images file of the unit (then every image of the source is)."""
    sep = "/" if fsio.is_remote(store) else os.sep
    mark = f"{sep}camera={unit.camera}{sep}"
    paths = [p for p in fstore.segment_files(store, schema.IMAGES, unit.segment) if mark in p]
    if not paths:
        return None
    out: set[tuple[int, str]] = set()
    for path in paths:
        t = fsio.read_table(path, columns=[schema.TIMESTAMP.name, schema.IMAGE_SHA256.name])
        out.update(zip(t.column(0).to_pylist(), t.column(1).to_pylist(), strict=True))
    return out


def unit_images(
    unit: EmbedUnit, report, keep: set[tuple[int, str]] | None = None
) -> list[CameraImage]:
    """The unit's camera images in time order: of the frames ``unit.images`` names when set,
    else of every frame of the segment (only those in ``keep``, when given)."""
    want = CAMERA_ENUM.Value(unit.camera)
    frame_of = {r: i for i, r in enumerate(unit.images.records)} if unit.images else None
    out = []
    if isinstance(unit.source, v2.ComponentSource):
        for index, ts, _, data in v2.camera_images(unit.source, (unit.camera,)):
            if frame_of is not None and index not in frame_of:
                continue
            fi = frame_of[index] if frame_of is not None else -1
            im = CameraImage(index, fi, ts, image_sha256(data), data)
            if keep is None or (im.timestamp_micros, im.sha256) in keep:
                out.append(im)
        out.sort(key=lambda im: (im.frame_index, im.timestamp_micros))
        return out
    for index, frame in read_frames(
        unit.source, on_error="skip", report=report, fields=EMBED_FIELDS
    ):
        if frame.context.name != unit.segment or (frame_of is not None and index not in frame_of):
            continue
        for image in frame.images:
            if image.name == want:
                data = bytes(image.image)
                fi = frame_of[index] if frame_of is not None else -1
                im = CameraImage(index, fi, int(frame.timestamp_micros), image_sha256(data), data)
                if keep is None or (im.timestamp_micros, im.sha256) in keep:
                    out.append(im)
    out.sort(key=lambda im: (im.frame_index, im.timestamp_micros))
    return out


def camera_jpegs(
    unit: EmbedUnit, report, keep: set[tuple[int, str]] | None = None
) -> list[tuple[int, str, bytes]]:
    """``(timestamp_micros, sha256, jpeg)`` of the unit's camera images, in time order (only
    those in ``keep``, when given)."""
    return [(im.timestamp_micros, im.sha256, im.jpeg) for im in unit_images(unit, report, keep)]


def _image_name(unit: EmbedUnit, im: CameraImage) -> str:
    return f"{unit.source.display} #{im.record_index} {unit.camera}"


class _Previews:
    """The previews of a unit's images by content hash, made from the decode that feeds the
    embedding (``decode`` is the Embedder's per-image decoder), and the images that failed."""

    def __init__(self, width: int, sha_of: Mapping[str, str]):
        self.width = width
        self.sha_of = sha_of  # image name -> sha256
        self.made: dict[str, Preview] = {}
        self.bad: dict[str, ImageDecodeError] = {}

    def _preview(self, jpeg: bytes, name: str, sha: str):
        """(bgr, dims) of the preview's decode, its preview recorded; raises ImageDecodeError
        (recorded) for an image that cannot be previewed."""
        try:
            bgr, dims = decode_for_preview(jpeg, self.width, name)
            self.made[sha] = preview_from_pixels(bgr, dims, self.width, name)
            return bgr, dims
        except ImageDecodeError as exc:
            self.bad[sha] = exc
            raise
        except Exception as exc:  # noqa: BLE001 (an odd image costs only itself)
            if is_environmental(exc):
                raise
            self.bad[sha] = ImageDecodeError(name, describe(exc))
            raise self.bad[sha] from exc

    def preview_only(self, jpeg: bytes, name: str, sha: str) -> None:
        """The preview of an image whose vector is cached (a failure is only recorded)."""
        try:
            self._preview(jpeg, name, sha)
        except ImageDecodeError:
            pass

    def decode(self, jpeg: bytes, size: int, name: str) -> np.ndarray:
        """``decode_image(jpeg, size)``'s pixels, with the preview made from the same decode."""
        bgr, dims = self._preview(jpeg, name, self.sha_of[name])
        if shares_decode(dims, self.width, size):
            return embedding_input(bgr, size)
        return decode_image(jpeg, size, name)  # a preview wider than the input needs


def embed_unit(
    unit: EmbedUnit,
    embedder,
    store: str,
    known: set[str] | None = None,
    metadata: Mapping[str, str] | None = None,
):
    """Embed what the unit lacks and rewrite its file; with ``unit.images``, write the unit's
    ``images`` file (``metadata`` in its key-value metadata) and its letters too. Returns
    (EmbedOutcome, dead letters).

    ``known``: hashes already embedded anywhere under the model id (checked before embedding).
    Rewrites no embeddings file when every image of the unit is already in it.
    """
    start = time.perf_counter()
    model_id = embedder.model_id
    path = emb.vector_file(store, model_id, unit.segment, unit.camera)
    have: dict[str, np.ndarray] = {}
    if fsio.exists(path):
        t = fsio.read_table(path, columns=["image_sha256", "embedding"])
        have = {
            s: np.asarray(v, np.float32)
            for s, v in zip(t.column(0).to_pylist(), t.column(1).to_pylist(), strict=True)
        }
    from_file = len(have)
    read_errors: list = []  # the segment stage dead-letters these already; counted only

    keep = None if unit.images else previewed(store, unit)
    images = unit_images(unit, read_errors.append, keep)
    outcome = EmbedOutcome(unit.segment, unit.camera, n_images=len(images))
    missing = {im.sha256 for im in images if im.sha256 not in have}
    if not missing and unit.images is None:
        outcome.n_cached = len(images)
        outcome.seconds = time.perf_counter() - start
        return outcome, []
    if known:
        have.update(emb.known_vectors(store, model_id, missing & known))
    first: dict[str, CameraImage] = {}  # one decode and one embedding per content
    for im in images:
        first.setdefault(im.sha256, im)
    todo = [im for sha, im in first.items() if sha not in have]
    names = [_image_name(unit, im) for im in todo]
    sha_of = {n: im.sha256 for n, im in zip(names, todo, strict=True)}
    previews = _Previews(unit.images.preview_width if unit.images else 0, sha_of)
    if unit.images:
        for sha, im in first.items():
            if sha in have:
                previews.preview_only(im.jpeg, _image_name(unit, im), sha)
    decode = previews.decode if unit.images else None
    result = embedder.try_embed_jpegs([im.jpeg for im in todo], names, decode=decode)
    for i, vec in zip(result.indices, result.vectors, strict=True):
        have[todo[i].sha256] = vec
    ok = set(result.indices)
    failed = [todo[i].sha256 for i in range(len(todo)) if i not in ok]  # errors' order
    unembedded = {
        sha: e for sha, e in zip(failed, result.errors, strict=True) if sha not in previews.bad
    }
    display = unit.source.display
    embed_letters = [
        dead_letter(display, im.record_index, "embed", str(unembedded[im.sha256]), unit.segment)
        for im in images
        if im.sha256 in unembedded
    ]
    outcome.n_embedded = len(result.indices)
    outcome.n_failed = len(result.errors)
    outcome.n_cached = len(images) - len(todo)
    write_letters(store, letters_name(unit, model_id), embed_letters)
    letters = list(embed_letters)
    if len(have) > from_file or not fsio.exists(path):
        rows = [im for im in images if im.sha256 in have and im.sha256 not in previews.bad]
        vectors = {
            "timestamp_micros": [im.timestamp_micros for im in rows],
            "image_sha256": [im.sha256 for im in rows],
            "embedding": [have[im.sha256] for im in rows],
        }
        emb.merge_vectors(store, model_id, unit.segment, unit.camera, vectors, embedder.describe(),
                          keep_existing=False)  # fmt: skip
    if unit.images:
        letters += _write_images(unit, store, images, previews, metadata)
        outcome.n_previews = sum(im.sha256 in previews.made for im in images)
    outcome.seconds = time.perf_counter() - start
    return outcome, letters


def _write_images(
    unit: EmbedUnit,
    store: str,
    images: list[CameraImage],
    previews: _Previews,
    metadata: Mapping[str, str] | None,
) -> list[dict]:
    """Write the unit's ``images`` letters and file (ledger.write_embedded_images: the file
    completes the segment's ledger row); returns the letters."""
    letters = [
        dead_letter(unit.source.display, im.record_index, "images", str(previews.bad[im.sha256]),
                    unit.segment)
        for im in images
        if im.sha256 in previews.bad
    ]  # fmt: skip
    rows = [im for im in images if im.sha256 in previews.made]
    columns = images_columns(
        unit.segment,
        [im.frame_index for im in rows],
        [im.timestamp_micros for im in rows],
        [im.sha256 for im in rows],
        [previews.made[im.sha256] for im in rows],
    )
    write_embedded_images(
        store, unit.segment, unit.images.split, unit.camera, columns, letters, metadata
    )
    return letters
