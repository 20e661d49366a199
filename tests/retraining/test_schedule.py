"""``drivecast schedule`` (retraining/schedule.py) with the real APScheduler and job store: new
data triggers a cycle (triggers meanwhile coalesced), a cron run missed while the scheduler was
down runs once at start-up within the misfire grace and is skipped beyond it, SIGTERM stops it.
"""

from __future__ import annotations

import logging
import re
import signal
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from cycle_world import config_file, cycle_config, new_tar

from retraining.cycle import StopFlag
from retraining.runs import read_runs
from retraining.schedule import CRON_JOB, Runner, build_scheduler, jobstore_url, serve_schedule

pytestmark = pytest.mark.slow


def _schedule_until(cfg, done, timeout_s: float = 180.0) -> None:
    """Run the scheduler in a thread until ``done()`` is true, then stop it."""
    stop = StopFlag()
    t = threading.Thread(target=serve_schedule, args=(cfg, stop), daemon=True)
    t.start()
    end = time.monotonic() + timeout_s
    try:
        while not done() and time.monotonic() < end:
            time.sleep(0.1)
    finally:
        stop.set("test")
        t.join(120)
    assert not t.is_alive(), "the scheduler did not stop"
    assert done(), "timed out"


def _finished(store: str) -> list:
    return [r for r in read_runs(store) if r.status != "running"]


def _miss_cron(cfg, ago_s: float) -> None:
    """As if the scheduler had been down: the stored cron job was due ``ago_s`` ago (set in
    the job store itself, with no scheduler running)."""
    from apscheduler.jobstores.sqlalchemy import SQLAlchemyJobStore
    from apscheduler.schedulers.background import BackgroundScheduler

    build_scheduler(cfg, Runner(cfg, StopFlag())).shutdown()  # stores the cron job
    store = SQLAlchemyJobStore(url=jobstore_url(cfg))
    store.start(BackgroundScheduler(), "default")
    try:
        job = store.lookup_job(CRON_JOB)
        job._modify(next_run_time=datetime.now(UTC) - timedelta(seconds=ago_s))
        store.update_job(job)
    finally:
        store.shutdown()


def test_new_data_and_missed_cron_runs_trigger_cycles(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="drivecast")
    new_tar(tmp_path, 1)
    store = str(tmp_path / "store")
    # Polls every 0.1 s: a cycle in a warm process (its imports done by earlier tests) can
    # take under 0.5 s, and a poll must fall inside it to be coalesced.
    poll = {"cron": None, "on_new_data": True, "poll_s": 0.1}
    # Done once the cycle's row is written and the next runs are logged after it.
    logged = lambda: caplog.text.count("next runs:")  # noqa: E731
    _schedule_until(cycle_config(tmp_path, challengers=["lightgbm"], schedule=poll),
                    lambda: len(_finished(store)) == 1 and logged() >= 2)  # fmt: skip
    (run,) = _finished(store)
    assert (run.trigger, run.status, run.decision) == ("new_data", "ok", "promoted")
    assert "coalesced into it" in caplog.text  # polls during the cycle
    # The next runs are logged at start-up and after the new-data cycle, not after each poll.
    assert len(re.findall(r"next runs: retrain-poll at \d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ\n",
                          caplog.text)) == 2  # fmt: skip
    # The cron's run was missed 2 minutes ago: it runs once at start-up (nothing new now).
    cron = cycle_config(tmp_path, challengers=["lightgbm"], schedule={"cron": "0 3 * * *"})
    _miss_cron(cron, 120)
    _schedule_until(cron, lambda: len(_finished(store)) == 2)
    run = _finished(store)[1]
    assert (run.trigger, run.status) == ("schedule", "skipped")
    assert "next runs: retrain-cron at" in caplog.text
    # Missed by more than the grace: skipped, logged, no cycle.
    late = cycle_config(tmp_path, challengers=["lightgbm"],
                        schedule={"cron": "0 3 * * *", "misfire_grace_s": 30})  # fmt: skip
    _miss_cron(late, 3600)
    _schedule_until(late, lambda: "missed by more than 30 s" in caplog.text, 60)
    assert len(read_runs(store)) == 2


def test_sigterm_stops_the_scheduler(tmp_path):
    new_tar(tmp_path, 1)
    cfg = config_file(tmp_path, challengers=["persist"])
    cmd = [sys.executable, "-m", "drivecast", "schedule", "--config", str(cfg), "--no-cron",
           "--on-new-data", "--poll", "60"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if "(new_data): champion" in line:  # the cycle's row is written: it runs
                break
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = "".join(lines) + rest
    assert proc.returncode == 0, out[-2000:]
    assert "stopping (SIGTERM)" in out and "scheduler stopped" in out
    # The cycle it was running stopped at its next step, recorded as failed.
    (run,) = read_runs(str(tmp_path / "store"))
    assert run.status == "failed" and "stopped by SIGTERM" in run.error, run.error


def test_a_failed_cycle_is_recorded_and_the_scheduler_carries_on(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="drivecast")
    cfg = cycle_config(tmp_path, input=[str(tmp_path / "nothing" / "*.tar")])
    runner = Runner(cfg, StopFlag())
    runner.cycle("schedule")  # fails: no input matches
    runner.cycle("schedule")  # the next trigger still runs a cycle
    runs = read_runs(cfg.store)
    assert [(r.trigger, r.status) for r in runs] == [("schedule", "failed")] * 2
    assert "the scheduler carries on" in caplog.text


def test_a_cron_job_stored_before_the_cycle_moved_is_made_anew(tmp_path, caplog):
    """A job store written when the cycle's function was ``training.schedule``'s: the stored
    job cannot be loaded, so it is replaced, and the scheduler starts."""
    import pickle

    import sqlalchemy

    caplog.set_level(logging.INFO, logger="drivecast")
    cfg = cycle_config(tmp_path, challengers=["lightgbm"], schedule={"cron": "0 3 * * *"})
    build_scheduler(cfg, Runner(cfg, StopFlag())).shutdown()  # stores the cron job
    engine = sqlalchemy.create_engine(jobstore_url(cfg))
    with engine.begin() as con:
        (state,) = con.execute(sqlalchemy.text("SELECT job_state FROM apscheduler_jobs")).one()
        job = pickle.loads(state)
        assert job["func"] == "retraining.schedule:scheduled_cycle"
        job["func"] = "training.schedule:scheduled_cycle"  # the old home
        con.execute(sqlalchemy.text("UPDATE apscheduler_jobs SET job_state = :s"),
                    {"s": pickle.dumps(job)})  # fmt: skip
    engine.dispose()
    sched = build_scheduler(cfg, Runner(cfg, StopFlag()))
    try:
        assert sched.get_job(CRON_JOB, jobstore="default").func_ref == (
            "retraining.schedule:scheduled_cycle"
        )
    finally:
        sched.shutdown()
    assert "names a function that moved: made anew" in caplog.text


def test_times_are_logged_in_iso_8601_utc_to_the_second():
    from zoneinfo import ZoneInfo

    from retraining.schedule import when

    moment = datetime(2026, 12, 23, 17, 5, 1, 260421, tzinfo=ZoneInfo("Europe/Berlin"))
    assert when(moment) == "2026-12-23T16:05:01Z"
    assert when(None) == "none (paused)"
