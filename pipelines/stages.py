"""The ETL's Beam stages, defined at module level as in Beam's examples.

    SegmentWork | ShardWork ─ ExtractSegments ─┬─ SegmentOutcome ─────────────────────────┐
                                   └─ EmbedUnit ─┬─ EmbedImages ─ EmbedOutcome ┴─ Flatten ─ outcomes
         EmbedUnits of earlier segments ─────────┘

``ETL`` is the whole graph as one composite with one leaf (the flattened outcomes; with no
camera to embed, the segment ParDo itself, which then has one output), and each consumer of
the multi-output ParDo keeps only the elements of its own type: some runners
(Beam's DaskRunner) compute only the last leaf, or hand a consumer every output whatever its
tag. The embedding units of the segments processed in the run also write those segments'
``images`` files of the embedded cameras (each image decoded once, embed_stage.py); a segment
is done once they are written. No DoFn raises for one segment's or one unit's problem. The
summary of a run is read from the store afterwards, never from these outcomes or from Beam's
metrics (counted here for the runner's own monitoring only).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import apache_beam as beam
from apache_beam.metrics import Metrics

from feature_store import embeddings as emb
from pipelines.embed_stage import EmbedOutcome, embed_unit
from pipelines.failures import describe
from pipelines.ledger import OK, PARTIAL, SegmentOutcome, file_metadata
from pipelines.segment_stage import embed_units, process_segment, process_shard, retry_outcome
from pipelines.work_items import EmbedUnit, SegmentWork, ShardWork, StageConfig

log = logging.getLogger("drivecast.etl")
EMBED = "embed"


def is_segment_outcome(element) -> bool:
    return isinstance(element, SegmentOutcome)


def is_embed_unit(element) -> bool:
    return isinstance(element, EmbedUnit)


class SegmentDoFn(beam.DoFn):
    """Thin: runs process_segment, counts, and yields its outcome and embedding units."""

    def __init__(self, stage: StageConfig, cameras: Sequence[str]):
        self.stage = stage
        self.cameras = tuple(cameras)
        self.frames = Metrics.counter("etl", "frames")
        self.dead = Metrics.counter("etl", "dead_letters")
        self.failed = Metrics.counter("etl", "segments_failed")

    def process(self, work: SegmentWork | ShardWork):
        start = time.perf_counter()
        segments = work.segments if isinstance(work, ShardWork) else (work,)
        try:
            if isinstance(work, ShardWork):
                outcomes = process_shard(work, self.stage)
            else:
                outcomes = [process_segment(work, self.stage)]
        except Exception as exc:  # noqa: BLE001 (a defect must still cost only this unit)
            log.exception("unit %s: unexpected error", _display(work))
            outcomes = [retry_outcome(w, describe(exc)) for w in segments]
        for w, outcome in zip(segments, outcomes, strict=True):
            self.frames.inc(outcome.n_frames)
            self.dead.inc(outcome.n_dead_letters)
            if outcome.status not in (OK, PARTIAL):
                self.failed.inc()
            log.info(
                "segment %s: %s, %d frames, %d labels, %d images, %d dead letters",
                outcome.segment, outcome.status, outcome.n_frames, outcome.n_objects,
                outcome.n_images, outcome.n_dead_letters,
            )  # fmt: skip
            yield outcome
            if self.cameras:
                for unit in embed_units(w, outcome, self.stage):
                    yield beam.pvalue.TaggedOutput(EMBED, unit)
        log.info("%s: %d segments (%.1f s)", _display(work), len(outcomes),
                 time.perf_counter() - start)  # fmt: skip


def _display(work: SegmentWork | ShardWork) -> str:
    if isinstance(work, ShardWork):
        return f"shard {work.unit}"
    return f"segment {work.segment or work.source.display}"


class ExtractSegments(beam.PTransform):
    """SegmentWork → SegmentOutcome (main, ``outcomes``) and EmbedUnit (tag ``embed``); with
    no camera to embed, the SegmentOutcomes alone (one output, nothing to tell apart)."""

    def __init__(self, stage: StageConfig, cameras: Sequence[str]):
        super().__init__()
        self.stage = stage
        self.cameras = tuple(cameras)

    def expand(self, work):
        fanned = work | "Fan out segments" >> beam.Reshuffle()
        process = beam.ParDo(SegmentDoFn(self.stage, self.cameras))
        if not self.cameras:
            return fanned | "Process segment" >> process
        return fanned | "Process segment" >> process.with_outputs(EMBED, main="outcomes")


class EmbedDoFn(beam.DoFn):
    """Thin: loads the model once per worker, embeds one unit (and writes its previews),
    counts; never raises (a unit that fails is an outcome with its error, and the next run's
    plan finds it, or its segment, again). ``metadata``: of the images files it writes."""

    def __init__(
        self,
        spec: dict,
        store: str,
        batch_size: int,
        expected: int = 0,
        metadata: dict[str, str] | None = None,
    ):
        self.spec = spec
        self.store = store
        self.batch_size = batch_size
        self.expected = expected  # units this run expects, for progress lines only
        self.metadata = metadata
        self.done = 0
        self.embedded = Metrics.counter("etl", "images_embedded")
        self.failed = Metrics.counter("etl", "images_failed")
        self.cached = Metrics.counter("etl", "images_cached")

    def setup(self):
        from pipelines.embedding import Embedder, EmbeddingSpec

        self.error = ""
        try:
            self.embedder = Embedder(EmbeddingSpec(**self.spec), batch_size=self.batch_size)
            self.known = emb.known_hashes(self.store, self.embedder.model_id)
        except Exception as exc:  # noqa: BLE001 (reported per unit; the run goes on)
            self.error = f"the embedding model could not be loaded: {describe(exc)}"
            log.error("%s", self.error)

    def process(self, unit: EmbedUnit):
        if self.error:
            yield EmbedOutcome(unit.segment, unit.camera, error=self.error)
            return
        try:
            outcome, _ = embed_unit(unit, self.embedder, self.store, self.known, self.metadata)
        except Exception as exc:  # noqa: BLE001 (one unit's problem)
            log.warning("embedding %s %s failed: %s", unit.segment, unit.camera, describe(exc))
            yield EmbedOutcome(unit.segment, unit.camera, error=describe(exc))
            return
        self.embedded.inc(outcome.n_embedded)
        self.cached.inc(outcome.n_cached)
        self.failed.inc(outcome.n_failed)
        rate = outcome.n_embedded / outcome.seconds if outcome.seconds else 0.0
        self.done += 1
        of = f"/{self.expected}" if self.expected else ""
        log.info(
            "[%d%s on this worker] embedded %s %s: %d new, %d cached, %d previews (%.1f img/s)",
            self.done, of, unit.segment, unit.camera, outcome.n_embedded, outcome.n_cached,
            outcome.n_previews, rate,
        )  # fmt: skip
        yield outcome


class EmbedImages(beam.PTransform):
    """EmbedUnit → EmbedOutcome: references fan out, bytes are read where embedded (and
    previewed, for units with ``images``; ``metadata`` goes into those files). Takes
    ``EmbedDoFn``'s arguments."""

    def __init__(self, *args, **kwargs):
        super().__init__()
        self.embed = EmbedDoFn(*args, **kwargs)

    def expand(self, units):
        return units | "Fan out images" >> beam.Reshuffle() | "Embed" >> beam.ParDo(self.embed)


class ETL(beam.PTransform):
    """SegmentWork → every outcome of the run (SegmentOutcome and EmbedOutcome), one leaf.

    ``earlier``: embedding units of segments processed by earlier runs whose vectors are
    missing. ``spec``: the embedding model's settings (None with no camera to embed).
    """

    def __init__(
        self,
        stage: StageConfig,
        cameras: Sequence[str],
        spec: dict | None = None,
        batch_size: int = 16,
        earlier: Sequence[EmbedUnit] = (),
        expected_units: int = 0,
    ):
        super().__init__()
        self.stage = stage
        self.cameras = tuple(cameras)
        self.spec = spec
        self.batch_size = batch_size
        self.earlier = list(earlier)
        self.expected_units = expected_units  # for progress lines only

    def expand(self, work):
        if not self.cameras or self.spec is None:  # one output: the ParDo is the leaf
            return work | "Extract segments" >> ExtractSegments(self.stage, ())
        extracted = work | "Extract segments" >> ExtractSegments(self.stage, self.cameras)
        outcomes = extracted.outcomes | "Segment outcomes" >> beam.Filter(is_segment_outcome)
        new = extracted[EMBED] | "Embedding units" >> beam.Filter(is_embed_unit)
        earlier = work.pipeline | "Embeddings missing" >> beam.Create(self.earlier)
        units = (new, earlier) | "All embedding units" >> beam.Flatten()
        metadata = file_metadata(self.stage)
        embedded = units | "Embed images" >> EmbedImages(
            self.spec, self.stage.store, self.batch_size, self.expected_units, metadata
        )
        everything = (outcomes, embedded) | "All outcomes" >> beam.Flatten()
        return everything | "Outcomes" >> beam.Map(_outcome)


def _outcome(outcome):
    """The one leaf of the graph (runners that compute only the last leaf compute it all)."""
    return outcome
