"""The served models: one slot per served name, swapped atomically when the champion changes.

A slot holds one ``Predictor``. A request takes the slot's predictor once, at its start, and
uses that object to the end, so a swap (one reference assignment, after the new version has
been loaded completely) never changes a model under a request in flight, and no request sees a
half-loaded one. A pinned name (``NAME`` or ``NAME:VERSION``) is resolved once. For ``champion``
a watcher thread looks at the registry's alias file every ``reload_interval_s`` (one small
read: ``promote`` replaces the file, so its inode, mtime and bytes change; on object storage
one ``HEAD``: its ETag or generation changes) and resolves the alias again only when the file
changed; a new target that fails to load (or must not be served) is logged and counted while
the old one keeps serving.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

from serving.metrics import Metrics
from serving.predictor import Predictor, load_predictor
from serving.resolve import ModelSpec, parse_spec
from training.registry import CHAMPION, NotRegistered, Registry
from training.servable import NotServable

log = logging.getLogger("drivecast.serve")


@dataclass
class Slot:
    """One served name and the predictor it serves now (None until one is loaded)."""

    spec: ModelSpec
    current: Predictor | None = None
    error: str = ""  # why nothing (or not the newest target) is loaded

    @property
    def served_as(self) -> str:
        return self.spec.name


@dataclass
class ModelSet:
    """Every slot of a server, and the champion watcher."""

    registry: Registry
    store: str
    metrics: Metrics
    preview_width: int | None = None
    slots: dict[str, Slot] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)
    _watcher: threading.Thread | None = None
    _load_lock: threading.Lock = field(default_factory=threading.Lock)
    _alias_seen: str | None = None  # the alias's stamp (Registry.alias_stamp) last resolved

    @classmethod
    def from_names(
        cls, names: list[str] | tuple[str, ...], registry: Registry, store: str, metrics: Metrics,
        preview_width: int | None = None,
    ) -> ModelSet:  # fmt: skip
        """Slots for ``names`` (``ValueError`` for a malformed or repeated one)."""
        out = cls(registry, store, metrics, preview_width)
        for text in names:
            spec = parse_spec(text)
            if spec.name in out.slots:
                raise ValueError(f"{spec.name!r} is served twice; serve each name once")
            out.slots[spec.name] = Slot(spec)
        return out

    def get(self, served_as: str) -> Slot | None:
        return self.slots.get(served_as)

    def load_all(self, strict: bool) -> None:
        """Load every slot; ``strict``: a pinned model that cannot load raises (``NotServable``
        or ``NotRegistered``), else it stays empty with the reason."""
        for slot in self.slots.values():
            try:
                # strict: the caller says why once (drivecast serve's one line), not the log too
                self._load(slot, quiet=strict and not slot.spec.champion)
            except (NotServable, NotRegistered):
                if strict and not slot.spec.champion:
                    raise

    def _load(self, slot: Slot, quiet: bool = False) -> bool:
        """Resolve and (re)load ``slot``; True when it now serves another version. ``quiet``:
        a refusal is raised without being logged."""
        with self._load_lock:
            label = str(slot.spec)
            if slot.spec.champion:
                # Before resolving: a promotion in between then shows as a change next time.
                self._alias_seen = self._alias_stamp()
            try:
                entry = self.registry.resolve(slot.spec)
                label = entry.ref
                cur = slot.current
                if cur is not None and (cur.name, cur.version) == (entry.name, entry.version):
                    return False
                new = load_predictor(entry, self.store, self.registry, self.preview_width)
            except (NotServable, NotRegistered) as exc:
                if slot.error != str(exc):
                    if not quiet:
                        log.warning("%s: %s", slot.served_as, exc)
                    if slot.current is not None or not isinstance(exc, NotRegistered):
                        self.metrics.reloads.inc(served_as=slot.served_as, outcome="refused")
                slot.error = str(exc)
                raise
            except Exception as exc:  # noqa: BLE001 (a broken file must not stop the server)
                msg = f"loading {label} failed: {type(exc).__name__}: {exc}"
                if slot.error != msg:
                    if not quiet:
                        log.error("%s: %s", slot.served_as, msg)
                    self.metrics.reloads.inc(served_as=slot.served_as, outcome="failed")
                slot.error = msg
                raise NotServable(msg) from exc
            old, slot.current, slot.error = slot.current, new, ""  # the swap: one assignment
            if old is not None:
                self.metrics.model.remove(served_as=slot.served_as, name=old.name,
                                          version=old.version)  # fmt: skip
            self.metrics.model.set(1, served_as=slot.served_as, name=new.name, version=new.version)
            self.metrics.reloads.inc(served_as=slot.served_as, outcome="loaded")
            was = f" (was {old.name}:{old.version})" if old else ""
            log.info("%s serves %s:%s%s", slot.served_as, new.name, new.version, was)
            return True

    def _alias_stamp(self) -> str | None:
        """The champion alias's stamp, None while there is none; a registry on object storage
        that cannot be reached this once reads as unchanged (the old model keeps serving)."""
        try:
            return self.registry.alias_stamp(CHAMPION)
        except OSError as exc:
            log.warning("champion: cannot read the alias (%s); still serving the last", exc)
            return self._alias_seen

    def check_champion(self) -> None:
        """Reload the champion slot when its alias file changed (the watcher's one step)."""
        slot = self.slots.get(CHAMPION)
        if slot is None or self._alias_stamp() == self._alias_seen:
            return
        try:
            self._load(slot)
        except (NotServable, NotRegistered):
            pass  # logged and counted; the old model keeps serving

    def start(self, interval_s: float) -> None:
        """Start the champion watcher (a daemon thread) when a champion slot exists."""
        if CHAMPION not in self.slots or self._watcher is not None:
            return

        def watch() -> None:
            while not self._stop.wait(interval_s):
                self.check_champion()

        self._watcher = threading.Thread(target=watch, name="champion-watcher", daemon=True)
        self._watcher.start()

    def stop(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=10)
            self._watcher = None

    @property
    def ready(self) -> bool:
        return all(s.current is not None for s in self.slots.values())
