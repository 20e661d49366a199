"""The ETL as an Apache Beam pipeline: Waymo segment files in, the feature store out.

    list work (one unit = one segment file; tars listed by seeking)
      → ExtractSegments: read records, time order, features, previews, write tables, ledger
      → EmbedImages: fan out (segment, camera) references → read, decode, batched CNN → write

``plan`` runs first, without Beam's pipeline or torch: when the ledger and the store show
nothing to do, ``run`` returns before paying for either. Every DoFn is a thin wrapper over a
plain function of segment_stage.py / embed_stage.py; nothing assumes a local disk beyond the
store path, a shared process, or one worker.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from drivecast.config import ETLConfig
from drivecast.version import feature_code_version
from feature_store import store as fs
from feature_store.store import StoreBusy, store_lock  # noqa: F401 (re-exported)
from pipelines.embed_stage import EmbedUnit
from pipelines.segment_stage import StageConfig, progress, source_split
from pipelines.waymo.records import segment_name_from_file
from pipelines.waymo.sources import SegmentSource, list_sources

CAMERA_CHOICES = {
    "none": (),
    "FRONT": ("FRONT",),
    "all": ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"),
}


def stage_config(cfg: ETLConfig) -> StageConfig:
    return StageConfig(
        store=cfg.store,
        tolerance_m=cfg.tolerance_m,
        preview_width=cfg.preview_width,
        previews=cfg.previews,
        embed_cameras=CAMERA_CHOICES[cfg.cameras],
        split=cfg.split,
        config_hash=cfg.features_hash(),
        code_version=feature_code_version(),
        config_json=json.dumps(cfg.output_dict(), sort_keys=True),
    )


@dataclass
class Plan:
    """What a run must do, decided from the ledger and the store before any pipeline starts."""

    sources: list[SegmentSource]
    to_process: list[SegmentSource]
    to_embed: list[EmbedUnit]  # units of segments already processed
    skipped: int
    failed_before: list[str] = field(default_factory=list)
    model_id: str | None = None
    duplicates: list[str] = field(default_factory=list)  # files of a segment seen twice

    @property
    def nothing_to_do(self) -> bool:
        return not self.to_process and not self.to_embed


def missing_embedding_units(
    cfg: ETLConfig, model_id: str, done: dict[str, SegmentSource]
) -> list[EmbedUnit]:
    """(segment, camera) units of processed segments whose images lack vectors under the id."""
    cameras = CAMERA_CHOICES[cfg.cameras]
    if not cameras or not done:
        return []
    from feature_store.embeddings import missing_units  # DuckDB: light, no Beam, no torch

    units = missing_units(cfg.store, model_id, cameras)
    return [EmbedUnit(done[seg], seg, cam) for seg, cam in units if seg in done]


def plan(cfg: ETLConfig) -> Plan:
    """Decide what to do: segments not in the ledger with this config, embeddings missing.

    A source is matched to its ledger row by the segment its file is named after (Waymo's
    ``segment-<name>_with_camera_labels.tfrecord``), else by its path: so a moved or re-mounted
    tar is not reprocessed, and a segment found in two files of the input is processed once
    (the other file is reported, not read).
    """
    sources = list_sources(cfg.input)
    fs.cleanup_temp(cfg.store)
    ledger = fs.read_ledger(cfg.store) if os.path.isdir(cfg.store) else {}
    by_source = {row["source"]: row for row in ledger.values()}
    features_hash = cfg.features_hash()
    to_process, failed_before, duplicates = [], [], []
    done: dict[str, SegmentSource] = {}
    first_file: dict[str, SegmentSource] = {}
    for src in sources:
        name = segment_name_from_file(src.member or src.path)
        if name in first_file:
            duplicates.append(f"{src.display} (segment {name}, also in {first_file[name].display})")
            continue
        first_file[name] = src
        row = ledger.get(name) or by_source.get(src.display)
        stale = row is None or row["config_hash"] != features_hash
        if cfg.force or stale or row["split"] != source_split(src, cfg.split):
            to_process.append(src)
        elif row["status"] != "ok":
            failed_before.append(f"{src.display}: {row['error']}")
        else:
            done[row["segment"]] = src
    model_id = None
    to_embed: list[EmbedUnit] = []
    if CAMERA_CHOICES[cfg.cameras]:
        from pipelines.embedding.ids import model_id_of

        model_id = model_id_of(cfg.embedding_model, cfg.weights, cfg.seed)
        to_embed = missing_embedding_units(cfg, model_id, done)
    skipped = len(sources) - len(to_process) - len(duplicates)
    return Plan(sources, to_process, to_embed, skipped, failed_before, model_id, duplicates)


# ------------------------------------------------------------------------------ Beam stages


def _beam():
    import apache_beam as beam

    return beam


def make_transforms():
    """The composite transforms (built lazily so importing this module needs no Beam)."""
    beam = _beam()
    from apache_beam.metrics import Metrics

    class SegmentDoFn(beam.DoFn):
        """Thin: runs process_segment, counts, and yields its outcome and embedding units."""

        def __init__(self, stage: StageConfig, cameras: Sequence[str]):
            self.stage = stage
            self.cameras = tuple(cameras)
            self.frames = Metrics.counter("etl", "frames")
            self.dead = Metrics.counter("etl", "dead_letters")
            self.failed = Metrics.counter("etl", "segments_failed")

        def process(self, source: SegmentSource):
            from pipelines.segment_stage import process_segment

            start = time.perf_counter()
            outcome = process_segment(source, self.stage)
            self.frames.inc(outcome.n_frames)
            self.dead.inc(outcome.n_dead_letters)
            if outcome.status != "ok":
                self.failed.inc()
            progress(
                f"segment {outcome.segment}: {outcome.status}, {outcome.n_frames} frames, "
                f"{outcome.n_objects} labels, {outcome.n_images} images, "
                f"{outcome.n_dead_letters} dead letters ({time.perf_counter() - start:.1f} s)"
            )
            yield outcome
            for camera in self.cameras:
                if outcome.status == "ok" and outcome.cameras.get(camera):
                    yield beam.pvalue.TaggedOutput(
                        "embed", EmbedUnit(source, outcome.segment, camera)
                    )

    class ExtractSegments(beam.PTransform):
        """SegmentSource → SegmentOutcome (main) and EmbedUnit (tag ``embed``)."""

        def __init__(self, stage: StageConfig, cameras: Sequence[str]):
            super().__init__()
            self.stage = stage
            self.cameras = cameras

        def expand(self, sources):
            return (
                sources
                | "Fan out segments" >> beam.Reshuffle()
                | "Process segment"
                >> beam.ParDo(SegmentDoFn(self.stage, self.cameras)).with_outputs(
                    "embed", main="outcomes"
                )
            )

    class EmbedDoFn(beam.DoFn):
        """Thin: loads the model once per worker, embeds one unit, counts."""

        def __init__(self, spec: dict, store: str, batch_size: int, expected: int = 0):
            self.spec = spec
            self.store = store
            self.batch_size = batch_size
            self.expected = expected  # units this run expects, for progress lines only
            self.done = 0
            self.embedded = Metrics.counter("etl", "images_embedded")
            self.failed = Metrics.counter("etl", "images_failed")
            self.cached = Metrics.counter("etl", "images_cached")

        def setup(self):
            from pipelines.embedding import Embedder, EmbeddingSpec

            self.embedder = Embedder(EmbeddingSpec(**self.spec), batch_size=self.batch_size)
            self.known = fs.embedded_hashes(self.store, self.embedder.model_id)

        def process(self, unit: EmbedUnit):
            from pipelines.embed_stage import embed_unit

            outcome, _ = embed_unit(unit, self.embedder, self.store, self.known)
            self.embedded.inc(outcome.n_embedded)
            self.cached.inc(outcome.n_cached)
            self.failed.inc(outcome.n_failed)
            rate = outcome.n_embedded / outcome.seconds if outcome.seconds else 0.0
            self.done += 1
            of = f"/{self.expected}" if self.expected else ""
            progress(
                f"[{self.done}{of} on this worker] embedded {unit.segment} {unit.camera}: "
                f"{outcome.n_embedded} new, "
                f"{outcome.n_cached} cached ({rate:.1f} img/s)"
            )
            yield outcome

    class EmbedImages(beam.PTransform):
        """EmbedUnit → EmbedOutcome: references fan out, bytes are read where embedded."""

        def __init__(self, spec: dict, store: str, batch_size: int, expected: int = 0):
            super().__init__()
            self.spec = spec
            self.store = store
            self.batch_size = batch_size
            self.expected = expected

        def expand(self, units):
            embed = EmbedDoFn(self.spec, self.store, self.batch_size, self.expected)
            return units | "Fan out images" >> beam.Reshuffle() | "Embed" >> beam.ParDo(embed)

    return ExtractSegments, EmbedImages


def build(pipeline, cfg: ETLConfig, work: Plan):
    """Attach the ETL to ``pipeline``; returns the segment and embedding outcome PCollections."""
    beam = _beam()
    ExtractSegments, EmbedImages = make_transforms()
    cameras = CAMERA_CHOICES[cfg.cameras]
    sources = pipeline | "Segments to process" >> beam.Create(work.to_process)
    extracted = sources | "Extract segments" >> ExtractSegments(stage_config(cfg), cameras)
    if not cameras:
        return extracted.outcomes, None
    earlier = pipeline | "Embeddings missing" >> beam.Create(work.to_embed)
    units = (extracted.embed, earlier) | "All embedding units" >> beam.Flatten()
    spec = {"model": cfg.embedding_model, "weights": cfg.weights, "seed": cfg.seed}
    expected = len(work.to_process) * len(cameras) + len(work.to_embed)
    embedded = units | "Embed images" >> EmbedImages(spec, cfg.store, cfg.batch_size, expected)
    return extracted.outcomes, embedded


def pipeline_options(beam_args: Sequence[str]):
    from apache_beam.options.pipeline_options import PipelineOptions

    args = list(beam_args)
    if not any(a.startswith("--runner") for a in args):
        # In-process by default; the plain DirectRunner would first try to fetch Prism.
        args.append("--runner=FnApiRunner")
    return PipelineOptions(args)


@dataclass
class RunSummary:
    """What a run did: its plan, the Beam counters of this run, and its wall time."""

    plan: Plan
    counters: dict[str, int]
    seconds: float


def _counters(result) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in result.metrics().query()["counters"]:
        out[c.key.metric.name] = out.get(c.key.metric.name, 0) + int(c.committed or c.attempted)
    return out


def run(cfg: ETLConfig, test_pipeline=None) -> RunSummary:
    """Plan, then (if anything is to do) run the pipeline; the only place with pipeline I/O."""
    start = time.perf_counter()
    with store_lock(cfg.store):
        work = plan(cfg)
        if work.nothing_to_do:
            return RunSummary(work, {}, time.perf_counter() - start)
        progress(
            f"{len(work.sources)} segment files: {len(work.to_process)} to process, "
            f"{work.skipped} done before, {len(work.to_embed)} embedding units of earlier "
            "segments"
            + (f", {len(work.duplicates)} duplicate files skipped" if work.duplicates else "")
        )
        beam = _beam()
        tmp = tempfile.mkdtemp(prefix="beam-", dir=cfg.store)  # Beam leaves temp folders behind
        old_tmp = tempfile.tempdir
        tempfile.tempdir = tmp
        try:
            pipeline = test_pipeline or beam.Pipeline(options=pipeline_options(cfg.beam_args))
            build(pipeline, cfg, work)
            result = pipeline.run()
            result.wait_until_finish()
            counters = _counters(result)
        finally:
            tempfile.tempdir = old_tmp
            shutil.rmtree(tmp, ignore_errors=True)
    return RunSummary(work, counters, time.perf_counter() - start)


def dead_letter_count(store: str) -> int:
    """Dead letters in the store (all runs)."""
    from feature_store.catalog import connect

    return connect(store).execute("SELECT count(*) FROM dead_letters").fetchall()[0][0]


def print_summary(summary: RunSummary, cfg: ETLConfig, out=sys.stdout) -> None:
    """The final table: what the store holds and what this run did."""
    from feature_store.catalog import connect

    con = connect(cfg.store)
    work = summary.plan

    def one(sql: str, params=()) -> tuple:
        return con.execute(sql, list(params)).fetchall()[0]

    segs_ok, frames = one(
        "SELECT count(*), coalesce(sum(n_frames), 0) FROM ledger WHERE status = 'ok'"
    )
    failed = one("SELECT count(*) FROM ledger WHERE status <> 'ok'")[0]
    dead = one("SELECT count(*) FROM dead_letters")[0]
    images = one("SELECT count(*) FROM images")[0]
    embedded = one("SELECT count(*) FROM embeddings WHERE model_id = ?", [work.model_id or ""])[0]
    rows = [
        ("segment files in input", len(work.sources)),
        ("already done (skipped)", work.skipped),
        ("processed this run", len(work.to_process)),
        ("frames processed this run", summary.counters.get("frames", 0)),
        ("images embedded this run", summary.counters.get("images_embedded", 0)),
        ("images found in the cache", summary.counters.get("images_cached", 0)),
        ("segments in store (ok)", segs_ok),
        ("segments failed", failed),
        ("frames in store", frames),
        ("camera images (previews)", images),
        ("embeddings under the model id", embedded),
        ("dead letters", dead),
        ("seconds", round(summary.seconds, 1)),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"drivecast etl → {cfg.store}", file=out)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=out)
    if work.model_id:
        print(f"  model id: {work.model_id}", file=out)
    if dead:
        print(
            f"  dead letters: {os.path.join(cfg.store, 'dead_letters')}/ "
            "(drivecast sql 'SELECT * FROM dead_letters')",
            file=out,
        )
    for line in work.duplicates:
        print(f"  skipped, a segment already in the input: {line}", file=out)
    for line in work.failed_before:
        print(f"  failed earlier (use --force to retry): {line}", file=out)
