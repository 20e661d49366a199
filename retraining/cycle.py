"""One retraining cycle: incremental ETL → dataset → challengers → frozen benchmark → gate →
promotion, recorded as one row of the store's ``runs`` table.

``run_cycle(config, trigger)`` holds the registry's cycle lock (retraining/lock.py: a second
cycle is refused with ``CycleBusy`` naming the running one) and runs, in order:

1. ``etl``: the incremental ETL of the configured inputs (pipelines/etl.py: only segments the
   ledger lacks are read; a rerun reads nothing), with the store's own ETL settings unless the
   config says otherwise (retraining/config.py);
2. ``check``: when the store's frames would give a dataset that the champion was trained on, or
   that a finished cycle already judged, nothing is new: the cycle says "nothing new: champion
   NAME:VERSION stays" and ends (no torch import, no dataset built, nothing trained);
3. ``dataset``: the recipe's dataset of the store (a new id: feature_store/datasets.py);
4. ``train``: each challenger (default: the champion's model and ``lightgbm``), trained,
   evaluated on the dataset's test split and registered (training/session.py). A version already
   registered for the same dataset with the same training settings (an interrupted cycle's) is
   reused rather than trained again, so a rerun after a kill gives the same versions;
5. ``evaluate``: the champion on the new dataset; everyone's test windows split into the frozen
   benchmark's (retraining/frozen_set.py) and the newly arrived test segments', reported apart;
6. ``gate``: retraining/gate.py, every reason recorded;
7. ``promote``: the decision is first written as a pending commit (``_retrain/commit.json``:
   the final row, the benchmark to keep, the version to promote), then applied: the benchmark
   record, the ``champion`` alias (replaced atomically: a server following it sees the old
   champion or the new one), the run's row; then the pending commit is removed. A cycle killed
   after writing it has its commit completed by the next cycle, before that one starts, so
   the outcome equals an uninterrupted cycle's; killed before, nothing it did is visible as a
   decision (registered versions are complete, or hidden staging folders).

Every cycle writes its row as ``running`` first; the next cycle marks a row left running by a
killed one ``failed``, naming the step it was in. A stop request (``StopFlag``, set by SIGTERM
in the CLI and the scheduler) ends the cycle at the next step boundary, recorded as failed.

``run_cycle(..., on_boundary=f)`` calls ``f(point, run, stop)`` at every step boundary (a test
pauses the cycle there to kill it at a known point: tests/helpers/paused_retrain.py). Points:
the steps above, ``trained:<model>`` after each challenger is registered,
``evaluated:champion``, ``promote:pending`` (the commit written, not yet applied). A stop
request is honoured before and after it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from drivecast.version import code_version
from feature_store.fsio import canonical, read_json, utc_now, write_json
from retraining.config import DEFAULT_CHALLENGERS, CycleConfig
from retraining.lock import CycleLock, cycle_dir
from retraining.runs import (
    FAILED,
    OK,
    PROMOTED,
    REJECTED,
    RUNNING,
    SKIPPED,
    Run,
    considered_datasets,
    new_run_id,
    read_runs,
    write_run,
)  # fmt: skip
from training.registry import CHAMPION, TRAINING_CODE, AliasMoved, Entry, Registry

log = logging.getLogger("drivecast.retrain")
COMMIT = "commit.json"
# Training settings that do not change what is trained (reuse ignores them): the registry is
# this one and the dataset is pinned by its id, however their folders were named; whether
# MLflow tracked the run (training/tracking.py) is no property of the model. The store is
# compared by the canonical name the version recorded (``store`` in its meta.json), not as it
# was typed relative to the working directory of the run that trained it.
_RUN_ONLY_OPTIONS = frozenset(
    {"models", "report_dir", "models_dir", "datasets_dir", "store", "tracking"}
)


class CycleError(RuntimeError):
    """A cycle that cannot go on; the message is the run's ``error``."""


class CycleStopped(RuntimeError):
    """A stop request (SIGTERM) honoured at a step boundary."""


class StopFlag:
    """A thread-safe stop request with its reason (e.g. "SIGTERM")."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


# Called at each step boundary with the point, the run and the stop flag (module docstring).
OnBoundary = Callable[[str, Run, StopFlag], None]


class _Control:
    """Step boundaries: timing, the holder's current step, stop requests, ``on_boundary``."""

    def __init__(
        self, run: Run, lock: CycleLock, stop: StopFlag, on_boundary: OnBoundary | None = None
    ) -> None:
        self.run, self.lock, self.stop = run, lock, stop
        self.on_boundary = on_boundary
        self.current = "start"

    def boundary(self, point: str) -> None:
        """Between steps: honour a stop request; call ``on_boundary``."""
        self._check(point)
        if self.on_boundary is not None:
            self.on_boundary(point, self.run, self.stop)
            self._check(point)

    def _check(self, point: str) -> None:
        if self.stop.is_set():
            raise CycleStopped(f"stopped by {self.stop.reason or 'request'} at {point}")

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        self.boundary(name)
        self.current = name
        self.lock.step(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.run.steps[name] = round(time.perf_counter() - t0, 3)


# --------------------------------------------------------------------------------- the cycle


def run_cycle(
    cfg: CycleConfig, trigger: str = "manual", stop: StopFlag | None = None,
    on_boundary: OnBoundary | None = None,
) -> Run:  # fmt: skip
    """Run one cycle (module docstring) and return its row. Raises CycleBusy when another
    cycle holds the registry; any failure inside the cycle is recorded in the row instead."""
    registry = Registry(cfg.models_dir)
    run = Run(new_run_id(), trigger, utc_now(), cfg.to_json(), code_version(TRAINING_CODE))
    with CycleLock(cfg.models_dir, run.run_id) as lock:
        recover(cfg, registry, lock.previous, run.run_id)
        champion = registry.alias()
        run.champion_before = run.champion_after = champion.ref if champion else ""
        write_run(cfg.store, run)
        ctl = _Control(run, lock, stop or StopFlag(), on_boundary)
        log.info(f"run {run.run_id} ({trigger}): champion {run.champion_before or 'none'}")
        try:
            return _cycle(cfg, registry, run, ctl, champion)
        except CycleStopped as exc:
            _fail(cfg, run, str(exc))
        except CycleError as exc:
            _fail(cfg, run, f"{ctl.current}: {exc}")
        except KeyboardInterrupt:
            _fail(cfg, run, f"interrupted (Ctrl-C) in step {ctl.current}")
            raise
        except Exception as exc:  # noqa: BLE001 (recorded in the row, then the CLI's line)
            log.debug("cycle failed", exc_info=True)
            _fail(cfg, run, f"{ctl.current}: {type(exc).__name__}: {exc}")
    return run


def _fail(cfg: CycleConfig, run: Run, error: str) -> None:
    run.error = error
    run.finish(FAILED)
    log.debug(f"run {run.run_id} failed: {error}")  # the caller says it once
    write_run(cfg.store, run)


def _cycle(cfg: CycleConfig, registry: Registry, run: Run, ctl: _Control, champion) -> Run:
    with ctl.step("etl"):
        _etl(cfg, run)
    with ctl.step("check"):
        recipe = cfg.recipe or (champion.meta()["recipe"] if champion else None)
        current = current_dataset_id(cfg, recipe)
        known = considered_datasets(read_runs(cfg.store))
        if champion is not None:
            known.add(champion.meta()["dataset_id"])
        if champion is not None and current in known and not cfg.force:
            run.decision, run.reason = SKIPPED, f"nothing new: champion {champion.ref} stays"
            run.finish(SKIPPED)
            log.info(run.reason)
            write_run(cfg.store, run)
            return run
    with ctl.step("dataset"):
        from training.session import TrainingSession

        session = TrainingSession(cfg.training_config(recipe or _default_recipe()))
        ds = session.dataset
        run.dataset_id = ds.dataset_id
        if not ds.counts.get("test"):
            raise CycleError(
                f"dataset {ds.dataset_id} has no test windows: the store needs segments of a "
                "validation or testing tar to judge a model on"
            )
    names = challenger_names(cfg, champion)
    with ctl.step("train"):

        def trained(name: str, entries: list[tuple[Entry, bool]]) -> None:
            run.challengers = ",".join(e.ref for e, _ in entries)
            ctl.boundary(f"trained:{name}")

        entries = train_challengers(session, registry, names, champion, trained)
    with ctl.step("evaluate"):
        ev = _evaluate(cfg, registry, run, ctl, ds, champion, entries)
    with ctl.step("gate"):
        from retraining.gate import judge

        decision = judge(ev["challengers"], ev["champion"], ev["labels"], cfg.gate,
                         servable=_servable(cfg, registry))  # fmt: skip
        for v in decision.verdicts:
            log.info(f"{v.ref}: {'passed' if v.passed else 'not passed'}: {'; '.join(v.reasons)}")
        run.metrics["challengers"] = [
            v.to_json() | extra for v, extra in zip(decision.verdicts, ev["extra"], strict=True)
        ]
        run.champion_mae_mps2 = decision.champion_mae.value if decision.champion_mae else None
        best = min((v.mae.value for v in decision.verdicts if v.windows), default=None)
        run.best_mae_mps2 = best
        run.decision = PROMOTED if decision.promote else REJECTED
        run.reason = decision.reason
        run.champion_after = decision.promote or run.champion_before
    with ctl.step("promote"):
        run.finish(OK)
        # The store by its canonical name: a cycle started from another working directory
        # (or through a link) may be the one that completes this commit.
        pending = {"store": canonical(cfg.store), "run": run.row(),
                   "benchmark": ev["benchmark_to_keep"],
                   "promote": decision.promote, "champion_before": run.champion_before}  # fmt: skip
        write_json(_commit_path(cfg.models_dir), pending)
        ctl.boundary("promote:pending")
        done = apply_commit(registry, pending)
    log.info(f"run {run.run_id}: {outcome(done)} ({done.seconds:.1f} s)")
    return done


def outcome(run: Run) -> str:
    """What a judged cycle decided, naming the versions it was about: the one promoted, or the
    challengers rejected and the champion that stays."""
    if run.decision == PROMOTED:
        return f"promoted {run.champion_after} (champion was {run.champion_before or 'none'})"
    return (f"{run.decision} {run.challengers.replace(',', ', ') or 'no challenger'}: champion "
            f"{run.champion_after or 'none'} stays")  # fmt: skip


def track_cycle(tracking, run: Run) -> str:
    """Log a finished cycle to MLflow (training/tracking.py's ``log_verb``): the row's config
    as params (each section as JSON), its outcome as tags and metrics, each challenger version
    as a nested run and a registered model version, and the champion alias as it now stands.
    Returns the MLflow run id; TrackingFailed when MLflow fails."""
    from training.registry import NotRegistered

    entries = []
    for ref in filter(None, run.challengers.split(",")):
        try:
            entries.append(tracking.registry.resolve(ref))
        except NotRegistered:  # removed by hand since: nothing to log of it
            log.warning(f"run {run.run_id}: challenger {ref} is gone: not tracked")
    tags = {"dataset_id": run.dataset_id or None, "code_version": run.code_version,
            "drivecast.run_id": run.run_id, "drivecast.trigger": run.trigger,
            "drivecast.status": run.status, "drivecast.decision": run.decision or None,
            "drivecast.reason": run.reason[:5000] or None,
            "drivecast.champion_before": run.champion_before or None,
            "drivecast.champion_after": run.champion_after or None,
            "drivecast.error": run.error[:5000] or None}  # fmt: skip
    metrics = {"champion_mae_mps2": run.champion_mae_mps2, "best_mae_mps2": run.best_mae_mps2,
               "seconds": run.seconds, "segments_added": run.segments_added,
               "frames_added": run.frames_added}  # fmt: skip
    return tracking.log_verb("retrain", json.loads(run.config_json), tags, entries, metrics,
                             run_name=run.run_id, failed=run.status == FAILED)  # fmt: skip


def _servable(cfg: CycleConfig, registry: Registry):
    """``ref`` → why ``drivecast serve`` cannot load that version (None: it can), asked of
    the server's own loader."""

    def problem(ref: str) -> str | None:
        from serving.predictor import load_predictor

        try:
            load_predictor(registry.resolve(ref), cfg.store, registry)
        except Exception as exc:  # noqa: BLE001 (any refusal or failure is the reason)
            return f"{type(exc).__name__}: {exc}"
        return None

    return problem


def _default_recipe() -> str:
    from feature_store.recipes import DEFAULT_RECIPE

    return DEFAULT_RECIPE


def challenger_names(cfg: CycleConfig, champion: Entry | None) -> list[str]:
    """The configured challengers (``champion``: the champion's model, as this cycle finds
    it), else the champion's model and lightgbm (no champion: lstm_12 and lightgbm)."""
    if cfg.challengers:
        if CHAMPION in cfg.challengers and champion is None:
            raise CycleError(f"the challengers name the {CHAMPION}, but {cfg.models_dir} has none")
        named = [champion.name if n == CHAMPION else n for n in cfg.challengers]
        return list(dict.fromkeys(named))
    first = [champion.name] if champion is not None else list(DEFAULT_CHALLENGERS[:1])
    return list(dict.fromkeys([*first, *DEFAULT_CHALLENGERS[1:]]))


def current_dataset_id(cfg: CycleConfig, recipe: str | None) -> str:
    """The id the recipe's dataset of the store's frames has now (nothing is built)."""
    from feature_store.datasets import dataset_id, store_files
    from feature_store.recipes import get_recipe

    files = store_files(cfg.store)
    if not files:
        raise CycleError(f"the store {cfg.store} holds no frames: nothing to train on")
    return dataset_id(get_recipe(recipe or _default_recipe()).with_params(None, None, None), files)


# ------------------------------------------------------------------------------------ steps


def store_etl_settings(store: str) -> dict[str, Any]:
    """The ETL settings of the store's newest ledger row (empty for a fresh store)."""
    import json

    from feature_store import fsio
    from feature_store import store as fstore

    rows = [r for r in fstore.read_ledger(store).values() if r.get("config_json")] \
        if fsio.isdir(store) else []  # fmt: skip
    if not rows:
        return {}
    newest = max(rows, key=lambda r: (r.get("finished_at") or "", r["segment"]))
    return json.loads(newest["config_json"])


def _etl(cfg: CycleConfig, run: Run) -> None:
    from pipelines import etl

    summary = etl.run(cfg.etl_config(store_etl_settings(cfg.store)))
    run.segments_added = sum(1 for r in summary.processed if r["status"] != "failed")
    run.frames_added = summary.frames
    run.embeddings_added = summary.embedded
    log.info(f"etl: {run.segments_added} segments, {run.frames_added} frames, "
             f"{run.embeddings_added} embeddings added ({summary.plan.skipped} segment files "
             f"done before)")  # fmt: skip
    if summary.read_only or not summary.complete:
        raise CycleError(
            f"the store is incomplete ({len(summary.pending)} segments pending, "
            f"{len(summary.embed_missing)} embedding units missing"
            f"{', ' + summary.read_only if summary.read_only else ''}): the next cycle retries"
        )


def train_challengers(
    session, registry: Registry, names: list[str], champion: Entry | None,
    after_each: Callable[[str, list[tuple[Entry, bool]]], None],
) -> list[tuple[Entry, bool]]:  # fmt: skip
    """``(entry, reused)`` of each challenger in order, each logged as ``model k/n`` counted
    over all of them; ``after_each(name, entries so far)`` after each."""
    entries: list[tuple[Entry, bool]] = []
    for k, name in enumerate(names, 1):
        entries.append(_challenger(session, registry, name, champion, (k, len(names))))
        after_each(name, entries)
    return entries


def _same_options(meta: dict[str, Any], options: dict[str, Any]) -> bool:
    def trained_with(o: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in o.items() if k not in _RUN_ONLY_OPTIONS}

    mine = meta.get("options", {})
    # A version registered by older code recorded no canonical store: the store as typed.
    same_store = (meta["store"] == canonical(options["store"]) if "store" in meta
                  else mine.get("store") == options["store"])  # fmt: skip
    return same_store and trained_with(mine) == trained_with(options)


def _challenger(
    session, registry: Registry, name: str, champion: Entry | None,
    position: tuple[int, int] = (1, 1),
):  # fmt: skip
    """``(entry, reused)``: a version of ``name`` trained on the session's dataset with its
    settings (an interrupted cycle's, not the champion), else a newly trained one, logged as
    challenger ``position`` (k of n)."""
    options = session.config.model_dump(mode="json")
    did = session.dataset.dataset_id
    for e in reversed(registry.versions(name)):
        if champion is not None and e.ref == champion.ref:
            continue
        meta = e.meta()
        if meta.get("dataset_id") == did and _same_options(meta, options):
            log.info(f"{e.ref}: reused (trained on {did} with these settings before)")
            return e, True
    return session.train(name, position), False


def _evaluate(cfg, registry, run, ctl, ds, champion, entries) -> dict[str, Any]:
    """Everyone on the frozen benchmark (and on the new test segments, apart)."""
    from retraining import frozen_set as bm
    from retraining.gate import mae, mae_by_target
    from training.evaluate import load_evaluation
    from training.session import IncompatibleDataset, evaluate_entry

    bench, keep = _benchmark(cfg, registry, run, ds, champion)
    current = bm.dataset_test_segments(ds)
    new = sorted(set(current) - set(bench.segments))
    missing = sorted(set(bench.segments) - set(current))
    labels = slice_labels(cfg.store, sorted(bench.segments))

    def report(ev) -> dict[str, Any]:
        if not len(ev.pred):
            return {"windows": 0}
        return {"windows": int(len(ev.pred)), "mae": _ci(mae(ev)),
                "mae_by_target": {k: _ci(v) for k, v in mae_by_target(ev).items()}}  # fmt: skip

    champ = None
    if champion is not None:
        try:
            ev_c = evaluate_entry(champion, cfg.store, ds.dataset_id, cfg.datasets_dir)
        except IncompatibleDataset as exc:
            raise CycleError(f"the champion cannot be judged on this cycle's dataset: {exc}") \
                from None  # fmt: skip
        on, off = bm.split(ev_c, bench)
        champ = (champion.ref, on)
        run.metrics["champion"] = {"ref": champion.ref, "benchmark": report(on),
                                   "new_segments": report(off)}  # fmt: skip
        ctl.boundary("evaluated:champion")
    challengers, extra = [], []
    for entry, reused in entries:
        on, off = bm.split(load_evaluation(entry), bench)
        challengers.append((entry.ref, on))
        extra.append({"reused": reused, "new_segments": report(off)})
    run.metrics["benchmark"] = {
        "segments": list(bench.segments), "made_by": bench.made_by, "made_at": bench.made_at,
        "made_now": keep is not None, "rebased": cfg.rebase_benchmark and keep is not None,
        "missing_segments": missing, "windows": int(len(champ[1].pred)) if champ
        else max((int(len(e.pred)) for _, e in challengers), default=0),
    }  # fmt: skip
    run.metrics["new_test_segments"] = new
    log.info(f"benchmark: {len(bench.segments)} segments (made by run {bench.made_by}); "
             f"{len(new)} new test segments reported apart"
             f"{f'; missing from the dataset: {missing}' if missing else ''}")  # fmt: skip
    return {"champion": champ, "challengers": challengers, "extra": extra, "labels": labels,
            "benchmark_to_keep": keep}  # fmt: skip


def _ci(i) -> dict[str, float]:
    return {"value": i.value, "low": i.low, "high": i.high}


def _benchmark(cfg, registry: Registry, run: Run, ds, champion):
    """``(benchmark, record to keep or None)``: the registry's, or one made now (the first
    cycle's, or with ``rebase_benchmark``) which the commit step keeps."""
    from retraining import frozen_set as bm

    rec = registry.benchmark_record()
    old = bm.Benchmark.from_record(rec) if rec else None
    if old is not None and not cfg.rebase_benchmark:
        if old.recipe_id != ds.recipe.recipe_id:
            raise CycleError(
                f"the frozen benchmark was made for recipe {old.recipe} ({old.recipe_id}); this "
                f"cycle's dataset is recipe {ds.recipe.name} ({ds.recipe.recipe_id}): make a "
                "new benchmark with --rebase-benchmark"
            )
        return old, None
    if old is None and champion is not None:
        segments = champion.meta().get("test_segments") or bm.dataset_test_segments(ds)
    else:
        segments = bm.dataset_test_segments(ds)
    made = bm.make(segments, ds, run.run_id, previous=old)
    return made, made.record()


def slice_labels(store: str, segments: list[str]):
    """The gate's slice labels of each window, by its last observed frame's row in ``frames``
    (time of day, weather and location of the segment; a front car found or not)."""
    import numpy as np

    from feature_store import catalog

    sql = ("SELECT segment, timestamp_micros, time_of_day, weather, location, front_found "
           "FROM frames WHERE list_contains(?, segment)")  # fmt: skip
    with catalog.connect(store) as con:
        rows = con.execute(sql, [segments]).fetchall()
    by_key = {
        (seg, ts): {"time_of_day": tod, "weather": weather, "location": loc,
                    "front_car": "unknown" if front is None
                    else "with front car" if front else "without front car"}
        for seg, ts, tod, weather, loc, front in rows
    }  # fmt: skip
    unknown = dict.fromkeys(("time_of_day", "weather", "location", "front_car"), "unknown")

    def labels(ev) -> dict[str, np.ndarray]:
        found = [by_key.get((str(s), int(t)), unknown)
                 for s, t in zip(ev.segment, ev.timestamp_micros, strict=True)]  # fmt: skip
        return {dim: np.asarray([f[dim] for f in found], dtype=object) for dim in unknown}

    return labels


# ------------------------------------------------------------------------------ the commit


def _commit_path(models_dir: str) -> str:
    return os.path.join(cycle_dir(models_dir), COMMIT)


def apply_commit(registry: Registry, pending: dict[str, Any]) -> Run:
    """Apply a pending commit (idempotent): keep its benchmark, promote its version unless
    the alias already names it (or was changed by hand meanwhile), write its row, remove it."""
    run = Run.from_row(pending["run"])
    if pending.get("benchmark"):
        registry.set_benchmark(pending["benchmark"])
    target = pending.get("promote")
    if target:
        cur = registry.alias()
        cur_ref = cur.ref if cur else ""
        if cur_ref == pending["champion_before"]:
            try:
                registry.promote(target, reason=f"retraining run {run.run_id}: the gate passed")
                log.info(f"promoted {target} (champion was {cur_ref or 'none'})")
            except AliasMoved:  # another host promoted between the read and the write
                cur = registry.alias()
                cur_ref = cur.ref if cur else ""
        if cur_ref not in (pending["champion_before"], target):
            run.decision, run.champion_after = REJECTED, cur_ref
            run.reason += (f" Not promoted: the champion was changed to {cur_ref or 'none'} "
                           "while the commit was pending.")  # fmt: skip
    write_run(pending["store"], run)
    with contextlib.suppress(FileNotFoundError):
        os.remove(_commit_path(registry.root))
    return run


def recover(cfg: CycleConfig, registry: Registry, previous: dict | None, run_id: str) -> None:
    """Under the lock, before a cycle: complete a killed cycle's pending commit, and mark rows
    left running by killed cycles failed (naming the step the lock's holder file recorded)."""
    path = _commit_path(cfg.models_dir)
    if os.path.exists(path):
        pending = read_json(path)
        done = apply_commit(registry, pending)
        log.warning(f"run {done.run_id} was interrupted while committing: its commit is "
                    f"completed now ({done.decision} {done.champion_after})")  # fmt: skip
    previous = previous or {}
    for r in read_runs(cfg.store):
        if r.status != RUNNING or r.run_id == run_id:
            continue
        step = previous.get("step", "unknown") if previous.get("run_id") == r.run_id else "unknown"
        pid = previous.get("pid", "?") if previous.get("run_id") == r.run_id else "?"
        r.status = FAILED
        r.error = (f"interrupted in step {step}: its process (pid {pid}) ended without "
                   f"finishing (killed?); found by run {run_id}")  # fmt: skip
        log.warning(f"run {r.run_id}: {r.error}")
        write_run(cfg.store, r)
