"""Per-vehicle online history: a client appends one frame at a time, the server keeps the last
``history`` frames and predicts once there are enough.

Bounded four ways: at most ``max_sessions`` open, and at most ``max_per_client`` of them opened
from one client address (a new one beyond either is refused, never evicting a live vehicle's
history, so one client cannot take every session), a session whose last accepted frame is
``ttl_s`` old expires (then 404, as an unknown id; a refused frame does not keep it alive), and
each keeps at most ``keep`` frames. Frames must come in time order (409 otherwise); a time
gap (feature_store.kinematics' rule, as the ETL flags it) starts a new run, as the dataset
builder never lets a window or an average cross one.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from feature_store import kinematics as kin


class SessionNotFound(KeyError):
    """No open session has this id (never created, deleted or expired)."""


class SessionConflict(ValueError):
    """A frame the session cannot take (time goes backwards, or the model changed under it)."""


class TooManySessions(RuntimeError):
    """``max_sessions`` are open, or ``max_per_client`` of one client's."""


@dataclass
class Frame:
    """One appended frame: raw feature values by name and raw camera vectors by camera."""

    timestamp_micros: int
    values: dict[str, float]
    vectors: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class VehicleSession:
    session_id: str
    served_as: str
    keep: int
    embedding_model_id: str | None
    last_used: float  # the clock at its opening or its last accepted frame
    client: str = ""
    frames: deque[Frame] = field(default_factory=deque)
    last_timestamp: int | None = None
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def append(self, frame: Frame) -> bool:
        """Add ``frame``; True when a time gap restarted the run. ``SessionConflict`` when its
        timestamp is not after the last one."""
        last = self.last_timestamp
        if last is not None and frame.timestamp_micros <= last:
            raise SessionConflict(
                f"timestamp_micros {frame.timestamp_micros} is not after the session's last "
                f"frame ({last}): frames must come in time order, each once"
            )
        restarted = False
        if last is not None:
            pair = np.array([last, frame.timestamp_micros], np.int64)
            restarted = bool(kin.time_gap(pair)[1])
        if restarted:
            self.frames.clear()
        self.frames.append(frame)
        while len(self.frames) > self.keep:
            self.frames.popleft()
        self.last_timestamp = frame.timestamp_micros
        return restarted

    def series(self, names: tuple[str, ...]) -> np.ndarray:
        """(L, F) raw values of ``names`` over the kept frames; ``SessionConflict`` when a
        kept frame lacks one (the served model changed to one with other inputs)."""
        try:
            return np.array([[f.values[n] for n in names] for f in self.frames], np.float64)
        except KeyError as exc:
            raise SessionConflict(
                f"the served model now needs {exc.args[0]!r}, which this session's frames lack: "
                "open a new session"
            ) from None

    def vectors(self, cameras: tuple[str, ...], past: int) -> np.ndarray:
        """(past, C, D) raw camera vectors of the last ``past`` frames."""
        frames = list(self.frames)[-past:]
        return np.stack([np.stack([f.vectors[c] for c in cameras]) for f in frames])


class SessionStore:
    """Open sessions, bounded by count and idle time (see the module docstring)."""

    def __init__(
        self, max_sessions: int, ttl_s: float, clock: Callable[[], float] = time.monotonic,
        max_per_client: int | None = None,
    ) -> None:  # fmt: skip
        self.max_sessions, self.ttl_s, self.clock = max_sessions, ttl_s, clock
        # A quarter of the total by default: at least four clients always find room.
        self.max_per_client = max_per_client or max(1, max_sessions // 4)
        self._sessions: dict[str, VehicleSession] = {}
        self._per_client: Counter[str] = Counter()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            self._sweep()
            return len(self._sessions)

    def _sweep(self) -> None:
        now = self.clock()
        dead = [k for k, s in self._sessions.items() if now - s.last_used > self.ttl_s]
        for k in dead:
            self._drop(k)

    def _drop(self, session_id: str) -> None:
        s = self._sessions.pop(session_id, None)
        if s is not None:
            self._per_client[s.client] -= 1
            if self._per_client[s.client] <= 0:
                del self._per_client[s.client]

    def create(
        self, served_as: str, keep: int, embedding_model_id: str | None, client: str = ""
    ) -> VehicleSession:
        """A new session for ``client`` (its address); ``TooManySessions`` beyond a limit."""
        with self._lock:
            self._sweep()
            how = f"close some (DELETE /v1/sessions/ID) or let idle ones expire ({self.ttl_s:g} s)"
            if self._per_client[client] >= self.max_per_client:
                raise TooManySessions(
                    f"client {client or '?'} has {self.max_per_client} "
                    f"session{'' if self.max_per_client == 1 else 's'} open (the server's limit "
                    f"per client address): {how}"
                )
            if len(self._sessions) >= self.max_sessions:
                raise TooManySessions(
                    f"{self.max_sessions} sessions are open (the server's limit): {how}"
                )
            s = VehicleSession(uuid.uuid4().hex, served_as, keep, embedding_model_id,
                               self.clock(), client)  # fmt: skip
            self._sessions[s.session_id] = s
            self._per_client[client] += 1
            return s

    def get(self, session_id: str) -> VehicleSession:
        """The open session ``session_id``; ``SessionNotFound``. Its idle clock runs on: only
        ``touch`` (an accepted frame) restarts it."""
        with self._lock:
            s = self._sessions.get(session_id)
            if s is None or self.clock() - s.last_used > self.ttl_s:
                self._drop(session_id)
                raise SessionNotFound(
                    f"no open session {session_id!r} (unknown, closed, or idle for more than "
                    f"{self.ttl_s:g} s): open one with POST /v1/sessions"
                )
            return s

    def touch(self, session: VehicleSession) -> None:
        """Restart ``session``'s idle clock (it took a frame)."""
        with self._lock:
            session.last_used = self.clock()

    def delete(self, session_id: str) -> None:
        self.get(session_id)
        with self._lock:
            self._drop(session_id)
