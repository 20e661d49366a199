"""A retraining cycle killed with SIGKILL at each step, and two cycles at once.

One registry: a ``drivecast retrain`` subprocess is killed during the ETL, after a challenger
is registered (training), after the evaluation, and with its promotion pending; a second
cycle started while one runs is refused naming it; the next cycle completes, and the
registry, benchmark and decision equal an uninterrupted cycle's on the same world.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import paused_retrain
import pytest
from cycle_world import config_file, cycle_config, new_tar

from drivecast.cli import main
from feature_store.fsio import read_json
from retraining.cycle import COMMIT, run_cycle
from retraining.lock import CycleBusy, cycle_dir
from retraining.runs import read_runs
from training.registry import Registry

pytestmark = pytest.mark.slow
CHALLENGERS = ["lightgbm", "zero"]
PAUSED_RETRAIN = str(Path(paused_retrain.__file__))


class Cycle:
    """A ``drivecast retrain --config`` subprocess, its stderr in a file; with ``pause``, one
    that pauses at those step boundaries (tests/helpers/paused_retrain.py)."""

    def __init__(self, root: Path, pause: str | None = None) -> None:
        self.log = root / f"retrain-{time.monotonic_ns()}.log"
        verb = [PAUSED_RETRAIN, pause] if pause else ["-m", "drivecast", "retrain"]
        cmd = [sys.executable, *verb, "--config", str(config_file(root, challengers=CHALLENGERS))]
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, pattern: str, timeout_s: float = 180.0) -> re.Match:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = re.search(pattern, self.text())
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} (rc {self.proc.poll()}): {self.text()[-2000:]}")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()


def _holder_step(models: Path) -> str:
    try:
        return read_json(os.path.join(cycle_dir(str(models)), "holder.json")).get("step", "")
    except (FileNotFoundError, ValueError):
        return ""


def _challenger_maes(run) -> dict[str, float]:
    return {c["ref"].split(":")[0]: c["mae"]["value"] for c in run.metrics["challengers"]}


def test_kill_at_each_step_then_the_next_cycle_equals_an_uninterrupted_one(tmp_path):
    ref_root, root = tmp_path / "reference", tmp_path / "killed"
    new_tar(ref_root, 1)
    new_tar(root, 1)
    reference = run_cycle(cycle_config(ref_root, challengers=CHALLENGERS))
    assert reference.decision == "promoted"
    models, reg = root / "models", Registry(str(root / "models"))
    procs: list[Cycle] = []
    try:
        # 1. During the ETL.
        c = Cycle(root)
        procs.append(c)
        end = time.monotonic() + 120
        while _holder_step(models) != "etl" and c.proc.poll() is None and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.5)  # into Beam's run
        assert _holder_step(models) == "etl", c.text()[-2000:]
        c.kill()
        assert reg.alias() is None and [r.status for r in read_runs(str(root / "store"))] == [
            "running"
        ]
        # 2. During training (lightgbm registered, zero not yet); a second cycle is refused.
        c = Cycle(root, "trained:lightgbm")
        procs.append(c)
        m = c.wait_for(r"paused at trained:lightgbm \(run (\S+), pid (\d+)\)")
        with pytest.raises(CycleBusy, match=re.escape(f"run {m[1]} (pid {m[2]}")):
            run_cycle(cycle_config(root, challengers=CHALLENGERS))
        handler = signal.getsignal(signal.SIGTERM)
        try:
            assert main(["retrain", "--config", str(root / "cycle.yaml")]) == 75
        finally:
            signal.signal(signal.SIGTERM, handler)
        c.kill()
        assert [e.version for e in reg.versions("lightgbm")] == ["v0001"]
        assert reg.versions("zero") == [] and reg.alias() is None
        # 3. After the evaluation, before the gate; 4. with the promotion pending.
        for point in ("gate", "promote:pending"):
            c = Cycle(root, point)
            procs.append(c)
            c.wait_for(f"paused at {re.escape(point)} ")
            c.kill()
            assert reg.alias() is None, f"the champion changed by a cycle killed at {point}"
        assert os.path.exists(os.path.join(cycle_dir(str(models)), COMMIT))
    finally:
        for c in procs:
            if c.proc.poll() is None:
                c.kill()
    # The next cycle completes the pending commit, and then has nothing new.
    final = run_cycle(cycle_config(root, challengers=CHALLENGERS))
    assert final.decision == "skipped", final.reason
    runs = read_runs(str(root / "store"))
    assert [r.status for r in runs] == ["failed", "failed", "failed", "ok", "skipped"]
    steps = [re.search(r"interrupted in step (\w+)", r.error)[1] for r in runs[:3]]
    assert steps == ["etl", "train", "evaluate"]
    done = runs[3]
    assert (done.decision, done.champion_after) == ("promoted", reference.champion_after)
    assert reg.alias().ref == reference.champion_after
    # The same versions (nothing trained twice), benchmark and scores as uninterrupted.
    ref_reg = Registry(str(ref_root / "models"))
    assert {n: len(reg.versions(n)) for n in reg.names()} == {n: 1 for n in ref_reg.names()}
    assert reg.benchmark_record()["segments"] == ref_reg.benchmark_record()["segments"]
    assert _challenger_maes(done) == pytest.approx(_challenger_maes(reference), abs=1e-9)
    assert done.reason.replace(done.run_id, "") == reference.reason.replace(reference.run_id, "")
    assert not os.path.exists(os.path.join(cycle_dir(str(models)), COMMIT))


def test_a_failed_cycle_is_recorded_and_exits_1_with_one_line(tmp_path, capsys):
    """Inputs that exist but hold no segment (a glob matching nothing is the user's mistake,
    exit 2 before any cycle: tests/test_cli_errors.py)."""
    store, models = tmp_path / "store", tmp_path / "models"
    (tmp_path / "input").mkdir()
    (tmp_path / "input" / "broken.tar").write_bytes(b"not a tar")
    args = ["retrain", "--input", str(tmp_path / "input" / "*.tar"), "--store", str(store),
            "--models", str(models), "--quick"]  # fmt: skip
    handler = signal.getsignal(signal.SIGTERM)
    try:
        assert main(args) == 1
    finally:
        signal.signal(signal.SIGTERM, handler)
    err = capsys.readouterr().err.strip().splitlines()
    (run,) = read_runs(str(store))
    assert err[-1] == f"drivecast retrain: run {run.run_id} failed: {run.error}"
    assert "Traceback" not in "\n".join(err)
    assert run.status == "failed" and run.error.startswith("check: ") and run.ended_at
    assert "holds no frames" in run.error
    assert "nothing" in run.error and run.decision == ""
