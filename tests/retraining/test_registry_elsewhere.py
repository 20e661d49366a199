"""The cycle with a registry it cannot lock the way it locks a folder: on object storage its
lock lives in the user's cache (never a local folder named ``s3:``), and a promotion that loses
the champion's compare-and-swap to another host is recorded as not promoted, not a crash."""

from __future__ import annotations

import os

from feature_store import fsio
from retraining.cycle import apply_commit
from retraining.lock import cycle_dir
from retraining.runs import REJECTED, Run, read_runs
from training.registry import Registry


def test_the_cycle_lock_of_a_registry_on_object_storage_is_in_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    d = cycle_dir("s3://bucket/team/models")
    assert d.startswith(str(tmp_path / "cache")) and "s3:" not in d
    assert d == cycle_dir("s3://bucket/team/models/")  # one registry, however it is written
    assert d != cycle_dir("s3://bucket/other/models")
    assert cycle_dir("models") == os.path.join("models", "_retrain")


def _register(reg: Registry, name: str):
    with reg.draft(name) as d:
        open(d.checkpoint, "wb").close()
        return reg.commit(d, {"dataset_id": "d1"})


def test_a_promotion_lost_to_another_host_is_recorded_not_raised(tmp_path):
    reg = Registry(str(tmp_path / "models"))
    first, ours, theirs = (_register(reg, "nn") for _ in range(3))
    reg.promote(first.ref)
    real = Registry._read_alias

    def another_host_promotes_meanwhile(self, alias):
        seen = real(self, alias)
        Registry(self.root).promote(theirs.ref, reason="the other host's cycle")
        return seen

    reg._read_alias = another_host_promotes_meanwhile.__get__(reg)
    store = str(tmp_path / "store")
    run = Run("r1", "manual", fsio.utc_now(), "{}", "c")
    pending = {"store": store, "run": run.row(), "benchmark": None, "promote": ours.ref,
               "champion_before": first.ref}  # fmt: skip
    done = apply_commit(reg, pending)
    assert reg.alias() == theirs
    assert done.decision == REJECTED and f"changed to {theirs.ref}" in done.reason
    assert [r.decision for r in read_runs(store)] == [REJECTED]
