"""Identities that look like Waymo's: label ids and context names."""

from __future__ import annotations

import base64

import numpy as np


def object_id(rng: np.random.Generator) -> str:
    """A label id that looks like Waymo's: 22 characters of URL-safe base64."""
    return base64.urlsafe_b64encode(rng.bytes(16)).decode("ascii").rstrip("=")


def context_name(rng: np.random.Generator) -> str:
    """A context name like Waymo's, ``<19 digits>_<start s>_<ms>_<end s>_<ms>`` (20 s long)."""
    digits = "".join(str(int(c)) for c in rng.integers(0, 10, size=19))
    digits = str(rng.integers(1, 10)) + digits[1:]
    start = int(rng.integers(0, 9000))
    ms = int(rng.integers(0, 1000))
    return f"{digits}_{start}_{ms:03d}_{start + 20}_{ms:03d}"
