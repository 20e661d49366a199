"""Which registered model version a served name means: ``NAME``, ``NAME:VERSION`` or ``champion``.

``NAME`` is the newest version of the model, ``NAME:VERSION`` that version (``v0003`` or
``3``), ``champion`` the version the registry's champion alias points at. The server resolves a
pinned name once; ``champion`` is resolved again whenever the server checks the alias.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

from training.registry import ALIASES, CHAMPION, Entry, Registry

# The registry's champion alias (training/registry.py: ``Registry.promote`` writes it).
_ALIAS_FILE = os.path.join(ALIASES, f"{CHAMPION}.json")


class UnknownModel(LookupError):
    """A served name that the registry cannot resolve; the message says what exists."""


@dataclass(frozen=True)
class ModelSpec:
    """A parsed served name: ``name`` with an optional ``version``, or the champion alias."""

    name: str
    version: str | None = None

    @property
    def champion(self) -> bool:
        return self.name == CHAMPION

    def __str__(self) -> str:
        return f"{self.name}:{self.version}" if self.version else self.name


def parse_spec(text: str) -> ModelSpec:
    """``NAME``, ``NAME:VERSION`` (``v0003`` or ``3``) or ``champion`` → ``ModelSpec``."""
    name, sep, version = text.strip().partition(":")
    if not name or (sep and not version):
        raise ValueError(f"{text!r}: give NAME, NAME:VERSION or {CHAMPION}")
    if name == CHAMPION and sep:
        raise ValueError(f"{text!r}: the {CHAMPION} alias takes no version")
    if version.isdigit():
        version = f"v{int(version):04d}"
    return ModelSpec(name, version or None)


def champion(registry: Registry) -> tuple[str, str] | None:
    """``(name, version)`` the champion alias points at, or None when there is none."""
    path = os.path.join(registry.root, _ALIAS_FILE)
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        return None
    return str(data["model"]), str(data["version"])


def resolve(registry: Registry, spec: ModelSpec) -> Entry:
    """The registry entry ``spec`` names now; ``UnknownModel`` says what exists instead."""
    if spec.champion:
        target = champion(registry)
        if target is None:
            raise UnknownModel(
                f"no {CHAMPION} in {registry.root} yet: promote a model "
                "(drivecast models promote NAME[:VERSION]) or serve one by name"
            )
        spec = ModelSpec(*target)
    versions = registry.versions(spec.name)
    if not versions:
        known = ", ".join(registry.names()) or "none"
        raise UnknownModel(f"no model {spec.name!r} in {registry.root} (registered: {known})")
    if spec.version is None:
        return versions[-1]
    for entry in versions:
        if entry.version == spec.version:
            return entry
    have = ", ".join(e.version for e in versions)
    raise UnknownModel(f"no version {spec.version} of {spec.name!r} (versions: {have})")
