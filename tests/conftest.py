"""Suite-wide collection rule: under ``-m "not slow"`` (make test-fast), a test module marked
slow as a whole (``pytestmark = pytest.mark.slow``, alone or in a list) is not imported at all.

Every test of such a module carries the mark, so ``not slow`` would deselect all of them after
paying for the import (Beam, FastAPI, Dask, moto, schemathesis...); skipping the import selects
exactly the same tests. Modules with fast tests, and every other marker expression, are
collected as usual.

And for every run: the garbage collector is off while collection imports, and the objects
made by then are frozen (below).
"""

from __future__ import annotations

import gc
from pathlib import Path

import pytest
from slow_modules import path_is_slow_module


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    if " ".join(config.option.markexpr.split()) == "not slow" and path_is_slow_module(
        collection_path
    ):
        return True
    return None


# Garbage collection (the suite's own cost, no test's concern). Importing torch, torchvision,
# pyarrow and the rest makes ~380,000 objects that Python's collector tracks, and it walks
# them again and again while they are made, and once more at exit. Collection (the imports)
# runs with the collector off, and what it made is frozen: later collections skip it.
# Objects the tests make are collected as usual. Measured on make test-fast:
# benchmarks/HISTORY.md, "Test suite times".
@pytest.hookimpl(wrapper=True)
def pytest_collection(session: pytest.Session):
    gc.disable()
    try:
        return (yield)
    finally:
        gc.freeze()
        gc.enable()


def pytest_unconfigure(config: pytest.Config) -> None:
    # The process ends next: without this, its last collections walk every object made
    # since collection (1.1-1.6 s after `import torch, torchvision` alone, ~0.3 s frozen).
    gc.freeze()
