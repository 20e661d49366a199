"""Which registered model version a served name means: ``NAME``, ``NAME:VERSION`` or ``champion``.

The registry decides (``training.registry.Registry.resolve``): ``NAME`` is the newest version of
the model, ``NAME:VERSION`` that version (``v0003``, ``v3`` or ``3``), ``champion`` the version
the registry's champion alias points at (set with ``drivecast models promote``). The server
resolves a pinned name once; ``champion`` again whenever its alias file changes.

A served name is read by the registry's own parser (``training.registry.parse_ref``), the one
every verb that names a model uses: ``ModelSpec`` is its ``ModelRef``.
"""

from __future__ import annotations

from training.registry import ModelRef as ModelSpec
from training.registry import parse_ref


def parse_spec(text: str) -> ModelSpec:
    """``NAME``, ``NAME:VERSION`` or ``champion`` → ``ModelSpec``; ValueError (BadReference) for
    a malformed one (checked before any model is looked up)."""
    return parse_ref(text)


__all__ = ["ModelSpec", "parse_spec"]
