"""``drivecast schedule``: retraining cycles on a cron and when new data arrives (APScheduler).

Two jobs on one APScheduler ``BackgroundScheduler``:

- ``retrain-cron``: the cron (``schedule.cron``, in ``schedule.timezone``), kept in a
  persistent SQLAlchemy job store, ``<models>/_retrain/schedule.sqlite``, so its next run time
  survives a restart. **Misfire policy**: runs missed while the scheduler was down are
  coalesced into one, which runs at start-up when the newest missed time is at most
  ``schedule.misfire_grace_s`` old (default 6 h); older, it is skipped and logged, and the next
  run is the cron's next time. A cron given differently from the stored one replaces it.
- ``retrain-poll`` (``--on-new-data``): every ``poll_s`` seconds, the ETL's own plan
  (pipelines/plan.py, which reads only the ledger and peeks at files it has not seen) says
  whether any input file holds a segment the store lacks; if so, a cycle runs with trigger
  ``new_data``. In memory only: a poll missed while down is no loss, the next one sees the
  same files.

**One cycle at a time**: a trigger while a cycle runs (the other job's, or a cycle of another
process holding the registry's cycle lock) is coalesced into the running cycle and logged;
new data seen then is seen again by the next poll. A failed cycle is recorded as ``failed``
in ``runs`` (retraining/cycle.py) and the scheduler carries on. After every run the next run
times are logged. **SIGTERM** (and Ctrl-C) stop the scheduler: no new cycle starts, a running
cycle stops at its next step boundary (recorded as failed: "stopped by SIGTERM at ..."), and
the process exits 0.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Any

from retraining.config import CycleConfig
from retraining.cycle import StopFlag, run_cycle
from retraining.lock import CycleBusy, cycle_dir

log = logging.getLogger("drivecast.schedule")
JOBSTORE = "schedule.sqlite"
CRON_JOB, POLL_JOB = "retrain-cron", "retrain-poll"
# The stored cron job names its function by this reference (the job store outlives a process).
CYCLE_FUNC = "retraining.schedule:scheduled_cycle"


class Runner:
    """Runs the cycles of one scheduler, one at a time (module docstring)."""

    def __init__(self, cfg: CycleConfig, stop: StopFlag, tracking=None) -> None:
        self.cfg, self.stop = cfg, stop
        self.tracking = tracking  # training/tracking.py's MlflowTracking, or None
        self._busy = threading.Lock()
        self.current = ""  # the trigger of the running cycle
        self.runs: list[Any] = []  # the rows of the cycles this scheduler ran

    def cycle(self, trigger: str) -> None:
        """One cycle with ``trigger``, unless one is running (then coalesced, logged)."""
        if self.stop.is_set():
            return
        if not self._busy.acquire(blocking=False):
            log.info(f"{trigger} trigger while a {self.current} cycle runs: coalesced into it")
            return
        try:
            self.current = trigger
            run = run_cycle(self.cfg, trigger, self.stop)
            self.runs.append(run)
            if self.tracking is not None:
                self._track(run)
            if run.status == "failed":
                log.error(f"run {run.run_id} failed ({run.error}); the scheduler carries on")
        except CycleBusy as exc:
            log.warning(f"{trigger} trigger coalesced: {exc}")
        except Exception:  # noqa: BLE001 (a cycle that cannot even record itself: go on)
            log.exception(f"{trigger} cycle could not run; the scheduler carries on")
        finally:
            self.current = ""
            self._busy.release()

    def _track(self, run) -> None:
        """Log the cycle to MLflow; a failure there is logged and the scheduler carries on
        (the cycle's own outcome stands, in ``runs`` and the registry)."""
        from retraining.cycle import track_cycle
        from training.tracking import TrackingFailed

        try:
            track_cycle(self.tracking, run)
        except TrackingFailed as exc:
            log.error(f"run {run.run_id}: {exc}; the scheduler carries on")

    def poll(self) -> None:
        """Run a ``new_data`` cycle when an input file holds a segment the store lacks."""
        if self._busy.locked() or self.stop.is_set():
            return
        new = new_segment_files(self.cfg)
        if new:
            log.info(f"new data: {len(new)} segment files not in the store ({new[0]}, ...)")
            self.cycle("new_data")


def new_segment_files(cfg: CycleConfig) -> list[str]:
    """The input files (tar members) holding a segment the store's ledger lacks."""
    from pipelines.plan import plan
    from retraining.cycle import store_etl_settings

    try:
        work = plan(cfg.etl_config(store_etl_settings(cfg.store)))
    except FileNotFoundError:  # nothing matches the inputs yet
        return []
    return [w.source.display for w in work.work]


_RUNNER: Runner | None = None


def scheduled_cycle(trigger: str) -> None:
    """The job function (a module-level name, so the persistent job store can keep it)."""
    if _RUNNER is not None:
        _RUNNER.cycle(trigger)


def _poll() -> None:
    if _RUNNER is not None:
        _RUNNER.poll()


def jobstore_url(cfg: CycleConfig) -> str:
    """The SQLAlchemy URL of the persistent job store (its folder is made)."""
    os.makedirs(cycle_dir(cfg.models_dir), exist_ok=True)
    return f"sqlite:///{os.path.abspath(os.path.join(cycle_dir(cfg.models_dir), JOBSTORE))}"


def build_scheduler(cfg: CycleConfig, runner: Runner):
    """A started, paused scheduler with the jobs of ``cfg.schedule`` (module docstring)."""
    from apscheduler.events import EVENT_JOB_MAX_INSTANCES, EVENT_JOB_MISSED
    from apscheduler.executors.pool import ThreadPoolExecutor
    from apscheduler.jobstores.memory import MemoryJobStore
    from apscheduler.jobstores.sqlalchemy import SQLAlchemyJobStore
    from apscheduler.schedulers.background import BackgroundScheduler
    from apscheduler.triggers.cron import CronTrigger
    from apscheduler.triggers.interval import IntervalTrigger

    global _RUNNER
    # Its own lines for skipped and missed runs repeat ours (below); errors still show.
    logging.getLogger("apscheduler.scheduler").setLevel(logging.ERROR)
    _RUNNER = runner
    s = cfg.schedule
    sched = BackgroundScheduler(
        jobstores={
            "default": SQLAlchemyJobStore(url=jobstore_url(cfg)),
            "memory": MemoryJobStore(),
        },  # fmt: skip
        executors={"default": ThreadPoolExecutor(2)},  # a poll beside a cycle: it coalesces
        job_defaults={
            "coalesce": True,
            "max_instances": 1,
            "misfire_grace_time": int(s.misfire_grace_s),
        },  # fmt: skip
        timezone=s.timezone,
    )

    def missed(event) -> None:
        log.warning(
            f"{event.job_id}: run of {when(event.scheduled_run_time)} missed by more than "
            f"{s.misfire_grace_s:.0f} s (the scheduler was down or busy): skipped"
        )

    def max_instances(event) -> None:
        log.info(f"{event.job_id}: trigger while its previous run goes on: coalesced into it")

    sched.add_listener(missed, EVENT_JOB_MISSED)
    sched.add_listener(max_instances, EVENT_JOB_MAX_INSTANCES)
    sched.start(paused=True)
    try:
        stored = sched.get_job(CRON_JOB, jobstore="default")
    except LookupError:  # stored by a drivecast whose cycle function had another home
        log.info(f"{CRON_JOB}: the stored job names a function that moved: made anew")
        sched.remove_job(CRON_JOB, jobstore="default")
        stored = None
    if s.cron is None:
        if stored is not None:
            sched.remove_job(CRON_JOB, jobstore="default")
    else:
        trigger = CronTrigger.from_crontab(s.cron, timezone=s.timezone)
        if stored is not None and str(stored.trigger) == str(trigger):
            # The stored job keeps its next run time (a missed one runs now); the grace is
            # this start's (a stored job carries the grace it was made with).
            sched.modify_job(CRON_JOB, jobstore="default",
                             misfire_grace_time=int(s.misfire_grace_s))  # fmt: skip
            log.info(f"{CRON_JOB}: kept from the job store (next run {when(stored.next_run_time)})")
        else:
            sched.add_job(CYCLE_FUNC, trigger, args=["schedule"],
                          id=CRON_JOB, name="retraining cycle (cron)", jobstore="default",
                          replace_existing=True)  # fmt: skip
    if s.on_new_data:
        sched.add_job(_poll, IntervalTrigger(seconds=s.poll_s, timezone=s.timezone),
                      id=POLL_JOB, name="new-data poll", jobstore="memory",
                      next_run_time=_now(s.timezone))  # fmt: skip
    return sched


def _now(tz: str):
    from datetime import datetime
    from zoneinfo import ZoneInfo

    return datetime.now(ZoneInfo(tz))


def when(moment) -> str:
    """A time as the log writes it: ISO 8601 in UTC, to the second (``2026-12-23T16:05:01Z``)."""
    from datetime import UTC

    return (
        "none (paused)" if moment is None else moment.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    )


def next_runs(sched) -> str:
    """The jobs' next run times, in words."""
    jobs = sched.get_jobs()
    return ", ".join(f"{j.id} at {when(j.next_run_time)}" for j in jobs) or "none"


def serve_schedule(cfg: CycleConfig, stop: StopFlag | None = None, tracking=None) -> int:
    """Run the scheduler until ``stop`` is set (SIGTERM, SIGINT in the main thread); 0. With
    ``tracking`` (training/tracking.py) each cycle is logged to MLflow as it ends."""
    stop = stop or StopFlag()
    runner = Runner(cfg, stop, tracking)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda n, _f: stop.set(signal.Signals(n).name))
    sched = build_scheduler(cfg, runner)
    s = cfg.schedule
    log.info(f"scheduler: cron {s.cron or 'off'} ({s.timezone}), new-data poll "
             f"{f'every {s.poll_s:g} s' if s.on_new_data else 'off'}, misfire grace "
             f"{s.misfire_grace_s:.0f} s; inputs {', '.join(cfg.input)}")  # fmt: skip

    cycles_logged = [0]  # the runner's cycles when the next runs were last logged

    def after_job(event) -> None:
        # After every cycle, the cron's or a poll's that found new data (not after every poll).
        ran = len(runner.runs) > cycles_logged[0]
        if (event.job_id == CRON_JOB or ran) and not stop.is_set():
            cycles_logged[0] = len(runner.runs)
            log.info(f"next runs: {next_runs(sched)}")

    from apscheduler.events import EVENT_JOB_ERROR, EVENT_JOB_EXECUTED

    sched.add_listener(after_job, EVENT_JOB_EXECUTED | EVENT_JOB_ERROR)
    sched.resume()
    log.info(f"next runs: {next_runs(sched)}")
    try:
        while not stop.wait(1.0):
            pass
    finally:
        log.info(f"stopping ({stop.reason or 'exit'}): no new cycle; a running one stops at its "
                 "next step")  # fmt: skip
        sched.shutdown(wait=True)
    log.info("scheduler stopped")
    return 0
