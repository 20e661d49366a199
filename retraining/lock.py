"""One retraining cycle per registry at a time, and who holds it.

``<models>/_retrain/cycle.lock`` is held with ``flock`` for the whole cycle (the kernel drops it
when the process ends, however it ends: a SIGKILL leaves no stale lock). Beside it,
``holder.json`` (replaced atomically) names the holder: its pid, host, run id, start time and
current step, so a second cycle is refused with a message that names the running one, and the
next cycle after a killed one knows where that one stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import socket
import time
from typing import Any

from feature_store.fsio import cache_root, canonical, is_remote, read_json, utc_now, write_json

CYCLE_DIR = "_retrain"
LOCK, HOLDER = "cycle.lock", "holder.json"


class CycleBusy(RuntimeError):
    """Another cycle holds the registry; the message names it."""

    def __init__(self, holder: dict[str, Any] | None, models_dir: str) -> None:
        self.holder = holder or {}
        h = self.holder
        who = (
            f"run {h.get('run_id', '?')} (pid {h.get('pid', '?')} on {h.get('host', '?')}, "
            f"started {h.get('started_at', '?')}, step {h.get('step', '?')})"
            if h else "a cycle whose holder file is not written yet"
        )  # fmt: skip
        super().__init__(
            f"another retraining cycle is running on {models_dir}: {who}; this one is refused "
            "(try again when it has ended)"
        )


def cycle_dir(models_dir: str) -> str:
    """The folder of the cycle's lock, holder and pending-commit files: inside a local registry;
    for one on object storage (which has no ``flock``) a local folder in the user's cache named
    by the registry's URL, so the lock is one per host there, and across hosts the champion's
    compare-and-swap (training/registry.py) keeps two cycles from both promoting."""
    if is_remote(models_dir):
        key = hashlib.sha256(canonical(models_dir).encode()).hexdigest()[:24]
        return cache_root("registries", key, CYCLE_DIR)
    return os.path.join(models_dir, CYCLE_DIR)


class CycleLock:
    """``with CycleLock(models_dir, run_id) as lock``: hold the registry's cycle lock (or raise
    CycleBusy at once); ``lock.previous`` is what the last holder wrote (its last step, when it
    did not end cleanly); ``lock.step(name)`` records the current step."""

    def __init__(self, models_dir: str, run_id: str) -> None:
        self.models_dir, self.run_id = models_dir, run_id
        self.dir = cycle_dir(models_dir)
        self.previous: dict[str, Any] | None = None
        self._file = None
        self._record: dict[str, Any] = {}

    @property
    def holder_path(self) -> str:
        return os.path.join(self.dir, HOLDER)

    def _read_holder(self) -> dict[str, Any] | None:
        with contextlib.suppress(FileNotFoundError, ValueError):
            return read_json(self.holder_path) or None
        return None

    def _busy_holder(self) -> dict[str, Any] | None:
        """The holder of a lock just found taken: its file is written a moment after the lock,
        so a record of a dead process (the cycle before) is read again for a short while."""
        for _ in range(20):
            h = self._read_holder()
            if h and _alive(h.get("pid")) and h.get("host") == socket.gethostname():
                return h
            time.sleep(0.05)
        return self._read_holder()

    def __enter__(self) -> CycleLock:
        os.makedirs(self.dir, exist_ok=True)
        f = open(os.path.join(self.dir, LOCK), "a+")  # noqa: SIM115 (held past this method)
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise CycleBusy(self._busy_holder(), self.models_dir) from None
        self._file = f
        self.previous = self._read_holder()
        self._record = {"run_id": self.run_id, "pid": os.getpid(), "host": socket.gethostname(),
                        "started_at": utc_now(), "step": "start"}  # fmt: skip
        write_json(self.holder_path, self._record)
        return self

    def step(self, name: str) -> None:
        """Record that the cycle is now in step ``name``."""
        self._record["step"] = name
        write_json(self.holder_path, self._record)

    def __exit__(self, *exc: object) -> None:
        try:
            write_json(self.holder_path, {})  # ended cleanly: nothing to recover
        finally:
            fcntl.flock(self._file, fcntl.LOCK_UN)
            self._file.close()
            self._file = None


def _alive(pid: Any) -> bool:
    try:
        os.kill(int(pid), 0)
    except (TypeError, ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True
