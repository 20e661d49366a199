"""Shared fixtures for pipeline tests: a small synthetic world written once per session."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipelines.synthetic.writer import write_world

SMALL_WORLD = dict(tars=1, segments_per_tar=2, frames=24, seed=7, image_width=160, cameras="all")


@pytest.fixture(scope="session")
def small_world(tmp_path_factory) -> Path:
    """Two training and two validation segments of 24 frames, five 160-px cameras."""
    out = tmp_path_factory.mktemp("world")
    write_world(out, **SMALL_WORLD)
    return out


@pytest.fixture
def world_copy(small_world, tmp_path) -> Path:
    """A private copy of the small world's tars, for tests that add or damage files."""
    out = tmp_path / "input"
    out.mkdir()
    for tar in small_world.glob("*.tar"):
        shutil.copy(tar, out / tar.name)
    return out
