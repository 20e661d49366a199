"""The ETL run: Waymo segment files in, the feature store out.

    scan the inputs → (lock the store) → plan (plan.py: no Beam, no torch) → check the weights
      → the Beam graph of stages.py → the summary, read back from the store

``run`` is the only place with pipeline I/O. Nothing is created for inputs that match nothing;
when the plan finds nothing to do, ``run`` returns before paying for Beam or torch (also on a
read-only store). A run whose segments the environment failed (a full disk, an I/O error)
reports them as pending: the next run processes them, and ``RunSummary.complete`` is False.
"""

from __future__ import annotations

import contextlib
import glob
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

from drivecast.version import feature_code_version
from feature_store import fsio, schema
from feature_store import store as fstore
from feature_store.store import StoreBusy, store_lock  # noqa: F401 (re-exported)
from pipelines.config import ETLConfig
from pipelines.dead_letters import (
    WHOLE_FILE,
    clear_letters,
    dead_letter,
    images_letters_name,
    read_letters,
    write_letters,
)
from pipelines.ledger import FAILED, is_done
from pipelines.plan import (  # noqa: F401 (re-exported)
    CAMERA_CHOICES,
    Plan,
    missing_embedding_units,
    missing_region_units,
    plan,
)
from pipelines.waymo.sources import InputProblem, scan_inputs
from pipelines.work_items import EmbedUnit, SegmentWork, StageConfig  # noqa: F401 (re-exported)

log = logging.getLogger("drivecast.etl")
BEAM_TEMP_PREFIX = "beam-"


class StoreError(ValueError):
    """The store path cannot be a store (it names a file): a mistake in the command line."""


class StoreNotWritable(OSError):
    """The store cannot be written (read-only, no permission) while there is work to do."""


class WeightsError(RuntimeError):
    """The embedding weights asked for cannot be loaded; the message says what to do."""


class BeamOptionsError(ValueError):
    """Options after ``--`` that no Beam runner recognises."""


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
        regions=tuple(cfg.regions),
    )


def embedding_spec(cfg: ETLConfig) -> dict:
    return {"model": cfg.embedding_model, "weights": cfg.weights, "seed": cfg.seed}


# ------------------------------------------------------------------------------ checks


def check_store_path(store: str) -> None:
    """StoreError when ``store`` names something that is not a directory."""
    problem = fsio.store_problem(store, create=True)
    if problem:
        raise StoreError(problem)


def pipeline_options(beam_args: Sequence[str]):
    """Beam's options from ``beam_args`` (the FnApiRunner unless a runner is named).

    Raises BeamOptionsError naming options that neither Beam nor the chosen runner defines
    (Beam itself would only log that it discards them), and for an unknown runner.
    """
    from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions

    args = list(beam_args)
    if not any(a.startswith("--runner") for a in args):
        # In-process by default; the plain DirectRunner would first try to fetch Prism.
        args.append("--runner=FnApiRunner")
    options = PipelineOptions(args)
    runner = options.view_as(StandardOptions).runner
    if runner:
        from apache_beam.runners.runner import create_runner

        try:
            create_runner(runner)  # imports the runner's module, so its options are known
        except (ValueError, ImportError) as exc:
            raise BeamOptionsError(f"-- --runner={runner}: not a Beam runner ({exc})") from exc
    known = set(PipelineOptions([]).get_all_options())
    given = set(options.get_all_options(retain_unknown_options=True))
    unknown = sorted(given - known)
    if unknown:
        flags = ", ".join(f"--{name}" for name in unknown)
        raise BeamOptionsError(
            f"Beam options after -- not recognised by Beam or the {runner} runner: {flags}"
        )
    return options


def check_runner(cfg: ETLConfig) -> None:
    """BeamOptionsError for ``--runner dask`` beside ``-- --runner=...`` or ``--dask-address``
    without ``--runner dask`` (which of the two was meant cannot be told); ClusterError when
    no dask scheduler answers at ``--dask-address``."""
    named = [a for a in cfg.beam_args if a.startswith("--runner")]
    if cfg.runner == "dask" and named:
        raise BeamOptionsError(f"--runner dask and -- {named[0]}: give one runner")
    if cfg.dask_address and cfg.runner != "dask":
        raise BeamOptionsError("--dask-address needs --runner dask")
    if cfg.dask_address:
        from pipelines.runners import check_reachable

        check_reachable(cfg.dask_address)  # ClusterError, before the store is touched


def check_weights(cfg: ETLConfig) -> None:
    """Load the embedding weights once, before any segment is processed (WeightsError if not).

    The in-process runner reuses the loaded model (models.cached_backbone).
    """
    from pipelines.embedding.ids import WeightsUnavailable
    from pipelines.embedding.models import EmbeddingSpec, cached_backbone

    spec = EmbeddingSpec(cfg.embedding_model, cfg.weights, cfg.seed)
    try:
        cached_backbone(spec)
    except WeightsUnavailable as exc:
        if spec.weights_kind == "imagenet":
            raise WeightsError(_imagenet_offline(spec)) from exc
        raise WeightsError(f"--weights {cfg.weights}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 (torch.load of a garbage file raises many kinds)
        first = (str(exc).strip().splitlines() or [""])[0][:160]
        raise WeightsError(
            f"--weights {cfg.weights}: not a state dict torch can read ({type(exc).__name__}: "
            f"{first}); save one with torch.save(model.state_dict(), PATH)"
        ) from exc


def _imagenet_offline(spec) -> str:
    import torch

    from pipelines.embedding.models import imagenet_cache_path, imagenet_weights

    w = imagenet_weights(spec.model)
    return (
        f"--weights imagenet: torchvision's {spec.model} ImageNet weights are not in the torch "
        f"cache and cannot be downloaded (offline?).\n"
        f"  the file it needs: {os.path.basename(w.url)} (from {w.url})\n"
        f"  put it here: {imagenet_cache_path(spec.model)}  (torch.hub.get_dir()/checkpoints, "
        f"torch.hub.get_dir() = {torch.hub.get_dir()}; TORCH_HOME moves it)\n"
        "  or use: --weights random --seed N (seeded, labelled random in the model id, not "
        "pretrained), or --weights PATH (a state dict file)"
    )


# ------------------------------------------------------------------------------ the run


@dataclass
class RunSummary:
    """What a run did, read back from the store after it (never from Beam's metrics).

    ``processed``: the ledger rows of this run's segments that are now done. ``pending``: work
    the environment failed (no matching ledger row): the next run does it. ``embed_missing``:
    units still lacking vectors. ``embedded``: embedding rows added under the model id.
    ``regions_missing``: ``(segment, region camera)`` units still lacking vectors;
    ``regions_embedded``: region crops embedded (``--regions``; pipelines/region_embed.py).
    ``read_only``: the store could not be written (only planned). ``input_problems``: files
    that could not be listed (dead letters, or environmental and retried).
    """

    plan: Plan
    seconds: float
    processed: list[dict] = field(default_factory=list)
    pending: list[SegmentWork] = field(default_factory=list)
    embed_missing: list[EmbedUnit] = field(default_factory=list)
    embedded: int = 0
    regions_missing: list[tuple[str, str]] = field(default_factory=list)
    regions_embedded: int = 0
    read_only: str = ""
    input_problems: list[InputProblem] = field(default_factory=list)

    @property
    def environmental_problems(self) -> list[InputProblem]:
        return [p for p in self.input_problems if p.environmental]

    @property
    def complete(self) -> bool:
        """Whether the store holds everything this run should have written."""
        return not (
            self.pending or self.embed_missing or self.regions_missing
            or self.environmental_problems
        )  # fmt: skip

    @property
    def frames(self) -> int:
        """Frames written this run."""
        return sum(r["n_frames"] for r in self.processed)


def remove_run_dirs(store: str) -> list[str]:
    """Remove the Beam temp folders of earlier runs that were killed (call under the lock)."""
    removed = []
    if fsio.is_remote(store):
        return removed  # Beam's temp folder of a remote store's run is local (_run_pipeline)
    for path in glob.glob(os.path.join(glob.escape(store), BEAM_TEMP_PREFIX + "*")):
        if os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def input_letters_name(path: str) -> str:
    """The dead-letter file name of the listing problems of one input file."""
    return f"input {path}"


def write_input_letters(store: str, listing) -> None:
    """One letters file per input file with a (non-environmental) listing problem; a file that
    lists cleanly now has its old letters removed."""
    by_file: dict[str, list[dict]] = {}
    for p in listing.problems:
        if not p.environmental:
            by_file.setdefault(p.source, []).append(
                dead_letter(p.source, WHOLE_FILE, "list", p.reason, None)
            )
    for path in listing.files:
        if path not in by_file:
            clear_letters(store, input_letters_name(path))
    for path, letters in by_file.items():
        name = input_letters_name(path)
        if read_letters(store, name) != letters:  # a rerun rewrites nothing
            write_letters(store, name, letters)


def _embedding_rows(store: str, model_id: str | None) -> int:
    if not model_id:
        return 0
    from feature_store.catalog import connect

    with connect(store) as con:
        sql = "SELECT count(*) FROM embeddings WHERE model_id = ?"
        return con.execute(sql, [model_id]).fetchall()[0][0]


def _after(
    cfg: ETLConfig, work: Plan, summary: RunSummary, before: int, started: str, rows_before
) -> None:
    """Fill ``summary`` from the store as the run left it: a segment was written by this run
    when its ledger row changed or was finished since ``started`` (ISO 8601 UTC, as the
    ledger's ``finished_at``; a worker's clock may lag, a changed row says it all the same)."""
    ledger = fstore.read_ledger(cfg.store)
    for w in work.work:
        segment = w.segment or w.source.fingerprint
        row = ledger.get(w.segment) if w.segment else _row_of(ledger, w.source.fingerprint)
        fresh = row is not None and (
            (row.get("finished_at") or "") >= started or row != rows_before.get(row["segment"])
        )
        if fresh and is_done(cfg, row, w.source, list(w.other_sources)):
            summary.processed.append(row)
            if row["status"] != FAILED:
                work.done[row["segment"]] = w.source
        else:
            log.debug("pending: %s", segment)
            summary.pending.append(w)
    if work.model_id:
        summary.embed_missing = missing_embedding_units(cfg, work.model_id, work.done)
        summary.embedded = _embedding_rows(cfg.store, work.model_id) - before


def _row_of(ledger: dict, fingerprint: str) -> dict | None:
    return next((r for r in ledger.values() if r.get("source_fingerprint") == fingerprint), None)


def run(cfg: ETLConfig, test_pipeline=None) -> RunSummary:
    """Scan, lock, plan, then (if anything is to do) run the pipeline; summarise from the store.

    Raises FileNotFoundError for inputs that match nothing (before anything is created),
    StoreError for a store path that is a file, StoreBusy when another writer holds the store,
    WeightsError and BeamOptionsError before any segment is processed.
    """
    start = time.perf_counter()
    check_store_path(cfg.store)
    check_runner(cfg)
    if cfg.beam_args:
        pipeline_options(cfg.beam_args)  # refuse unknown options before any work
    if any("://" in spec for spec in cfg.input):
        from apache_beam.io.filesystems import FileSystems

        FileSystems.set_options(pipeline_options(cfg.beam_args))  # e.g. --s3_endpoint_url
    listing = scan_inputs(cfg.input)
    cameras = CAMERA_CHOICES[cfg.cameras]
    # A store that does not exist yet has everything to do: its weights are checked before
    # the lock makes its folder, so a run that cannot start leaves nothing behind.
    fresh = not fsio.is_remote(cfg.store) and not os.path.exists(cfg.store)
    weights_checked = bool(cameras and listing.sources) and fresh
    if weights_checked:
        check_weights(cfg)
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(store_lock(cfg.store))
        except OSError as exc:  # a read-only store, or a folder that cannot be made
            work = plan(cfg, listing)
            summary = RunSummary(work, time.perf_counter() - start, read_only=str(exc))
            summary.input_problems = list(listing.problems)
            if not work.nothing_to_do:
                raise StoreNotWritable(
                    f"cannot write the store {cfg.store} ({exc.strerror or exc}): "
                    f"{len(work.work)} segments and {len(work.to_embed)} embedding units are "
                    "left to do"
                ) from exc
            return summary
        fstore.cleanup_temp(cfg.store)
        remove_run_dirs(cfg.store)
        work = plan(cfg, listing)
        summary = RunSummary(work, 0.0, input_problems=list(listing.problems))
        write_input_letters(cfg.store, listing)
        if work.nothing_to_do:
            summary.seconds = time.perf_counter() - start
            return summary
        if cameras and not weights_checked:
            check_weights(cfg)
        log.info(
            "%d segment files: %d to process, %d done before, %d embedding units of earlier "
            "segments%s",
            len(work.sources), len(work.work), work.skipped, len(work.to_embed),
            f", {len(work.same_sources) + len(work.conflicts) + len(work.decided_before)} "
            "other sources of a segment not read"
            if work.same_sources or work.conflicts or work.decided_before else "",
        )  # fmt: skip
        before = _embedding_rows(cfg.store, work.model_id)
        started = datetime.now(UTC).replace(microsecond=0).isoformat()
        rows_before = fstore.read_ledger(cfg.store)
        if work.work or work.to_embed:
            _run_pipeline(cfg, work, test_pipeline)
        _after(cfg, work, summary, before, started, rows_before)
        if work.region_model_id:
            _embed_regions(cfg, work, summary)
    summary.seconds = time.perf_counter() - start
    return summary


def _embed_regions(cfg: ETLConfig, work: Plan, summary: RunSummary) -> None:
    """Embed the region crops the store's done segments lack, in this process after the
    pipeline (its segments' crops are in the store only now), and say what is still missing."""
    units = missing_region_units(cfg, work.region_model_id, work.done)
    if units:
        from pipelines.embedding.batch import Embedder
        from pipelines.embedding.ids import EmbeddingSpec, region_spec
        from pipelines.region_embed import embed_regions

        spec = region_spec(EmbeddingSpec(**embedding_spec(cfg)))
        embedder = Embedder(spec, batch_size=cfg.batch_size)
        outcomes = embed_regions(cfg.store, embedder, units)
        summary.regions_embedded = sum(o.n_embedded for o in outcomes)
        log.info("region crops: %d embedded, %d from the cache, %d failed",
                 summary.regions_embedded, sum(o.n_cached for o in outcomes),
                 sum(o.n_failed for o in outcomes))  # fmt: skip
    summary.regions_missing = missing_region_units(cfg, work.region_model_id, work.done)


def _run_pipeline(cfg: ETLConfig, work: Plan, test_pipeline=None) -> None:
    import apache_beam as beam

    from pipelines import runners
    from pipelines.stages import ETL

    cameras = CAMERA_CHOICES[cfg.cameras]
    # The run's own dask cluster (if any) first: its folders must not land in Beam's temp one.
    with runners.beam_args_for(
        cfg.runner, cfg.beam_args, cfg.dask_address, cfg.dask_workers
    ) as beam_args:
        # Beam leaves temp files: in the store (removed by the next run if this one is
        # killed), or the local temp folder for a store on object storage.
        local_dir = None if fsio.is_remote(cfg.store) else cfg.store
        tmp = tempfile.mkdtemp(prefix=BEAM_TEMP_PREFIX, dir=local_dir)
        old_tmp = tempfile.tempdir
        tempfile.tempdir = tmp
        try:
            pipeline = test_pipeline or beam.Pipeline(options=pipeline_options(beam_args))
            spec = embedding_spec(cfg) if cameras else None
            expected = work.embedding_units(cameras)
            etl = ETL(stage_config(cfg), cameras, spec, cfg.batch_size, work.to_embed, expected)
            _ = pipeline | "Segments to process" >> beam.Create(work.units) | "ETL" >> etl
            runners.finish(pipeline.run())
        finally:
            tempfile.tempdir = old_tmp
            shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------------------ summary


def dead_letter_count(store: str) -> int:
    """Dead letters in the store (all runs)."""
    from feature_store.catalog import connect

    with connect(store) as con:
        return con.execute("SELECT count(*) FROM dead_letters").fetchall()[0][0]


def run_dead_letters(summary: RunSummary, cfg: ETLConfig) -> int:
    """Dead letters of what this run processed: its segments' (ledger), the previews and
    embeddings of their embedding units, and its input files' (what ``--strict`` judges;
    older letters do not count)."""
    from feature_store.catalog import connect

    n = sum(r["n_dead_letters"] for r in summary.processed)
    n += sum(1 for p in summary.input_problems if not p.environmental)
    n += sum(
        len(read_letters(cfg.store, images_letters_name(r["segment"], camera)))
        for r in summary.processed
        for camera in CAMERA_CHOICES[cfg.cameras]
    )
    segments = sorted(
        {r["segment"] for r in summary.processed} | {u.segment for u in summary.plan.to_embed}
    )
    if segments and summary.plan.model_id and fsio.isdir(cfg.store):
        with connect(cfg.store) as con:
            n += con.execute(
                "SELECT count(*) FROM dead_letters WHERE stage = 'embed' AND "
                "list_contains(?, segment)",
                [segments],
            ).fetchall()[0][0]
    return n


def print_summary(summary: RunSummary, cfg: ETLConfig, out=None) -> None:
    """The final table: what the store holds (counted in its tables) and what this run did."""
    import sys

    from feature_store.catalog import connect

    out = out or sys.stdout
    work = summary.plan
    if not fsio.isdir(cfg.store):
        print(f"drivecast etl → {cfg.store}: nothing written", file=out)
        return
    with connect(cfg.store) as con:

        def one(sql: str, params=()) -> tuple:
            return con.execute(sql, list(params)).fetchall()[0]

        segments, frames = one("SELECT count(DISTINCT segment), count(*) FROM frames")
        status = dict(con.execute("SELECT status, count(*) FROM ledger GROUP BY 1").fetchall())
        dead = one("SELECT count(*) FROM dead_letters")[0]
        images = one("SELECT count(*) FROM images")[0]
        sql = "SELECT count(*) FROM embeddings WHERE model_id = ?"
        embedded = one(sql, [work.model_id or ""])[0]
    rows = [
        ("segment files in input", len(work.sources)),
        ("already done (skipped)", work.skipped),
        ("processed this run", len(summary.processed)),
        ("frames written this run", summary.frames),
        ("embeddings written this run", summary.embedded),
        *([("region crops embedded this run", summary.regions_embedded)]
          if work.region_model_id else []),
        ("pending (the next run retries)", len(summary.pending)),
        ("segments in store", segments),
        ("  ok / partial / failed", "{} / {} / {}".format(
            status.get("ok", 0), status.get("partial", 0), status.get("failed", 0))),
        ("frames in store", frames),
        ("camera images (previews)", images),
        ("embeddings under the model id", embedded),
        ("dead letters", dead),
        ("seconds", round(summary.seconds, 1)),
    ]  # fmt: skip
    width = max(len(k) for k, _ in rows)
    print(f"drivecast etl → {cfg.store}", file=out)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}", file=out)
    if work.model_id:
        print(f"  model id: {work.model_id}", file=out)
    if work.region_model_id:
        print(f"  region crops' model id: {work.region_model_id}", file=out)
    if dead:
        print(
            f"  dead letters: {fsio.join(cfg.store, schema.DEAD_LETTERS.name)}/ "
            "(drivecast sql 'SELECT * FROM dead_letters')",
            file=out,
        )
    for line in work.listing.skipped:
        print(f"  skipped, not a segment file by its name: {line}", file=out)
    for p in summary.input_problems:
        kind = "cannot read now (retried)" if p.environmental else "unreadable input"
        print(f"  {kind}: {p.source}: {p.reason}", file=out)
    for line in work.same_sources:
        print(f"  not read, the same bytes as a source read: {line}", file=out)
    for line in work.conflicts:
        print(f"  not read, a conflicting source of a segment: {line}", file=out)
    for line in work.decided_before:
        print(f"  not read, as an earlier run decided: {line}", file=out)
    for line in work.failed_before:
        print(f"  failed earlier (use --force to retry): {line}", file=out)
    for w in summary.pending:
        print(f"  pending (an environment failure; the next run retries): {w.source.display}",
              file=out)  # fmt: skip
    if summary.embed_missing:
        print(f"  embedding units still missing (the next run retries): "
              f"{len(summary.embed_missing)}", file=out)  # fmt: skip
    if summary.regions_missing:
        print(f"  region embedding units still missing (the next run retries): "
              f"{len(summary.regions_missing)}", file=out)  # fmt: skip
    if not summary.complete:
        print("  the store is INCOMPLETE: rerun the same command to finish it", file=out)
