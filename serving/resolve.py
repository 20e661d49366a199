"""Which registered model version a served name means: ``NAME``, ``NAME:VERSION`` or ``champion``.

The registry decides (``training.registry.Registry.resolve``): ``NAME`` is the newest version of
the model, ``NAME:VERSION`` that version (``v0003``, ``v3`` or ``3``), ``champion`` the version
the registry's champion alias points at (set with ``drivecast models promote``). The server
resolves a pinned name once; ``champion`` again whenever its alias file changes.
"""

from __future__ import annotations

from dataclasses import dataclass

from training.registry import CHAMPION, normalise_version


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
    """``NAME``, ``NAME:VERSION`` or ``champion`` → ``ModelSpec``; ValueError for a malformed
    one (checked before any model is looked up)."""
    name, sep, version = text.strip().partition(":")
    if not name or (sep and not version):
        raise ValueError(f"{text!r}: give NAME, NAME:VERSION or {CHAMPION}")
    if name == CHAMPION and sep:
        raise ValueError(f"{text!r}: the {CHAMPION} alias takes no version")
    return ModelSpec(name, normalise_version(version) if version else None)
