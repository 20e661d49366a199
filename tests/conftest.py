"""Suite-wide collection rule: under ``-m "not slow"`` (make test-fast), a test module marked
slow as a whole (``pytestmark = pytest.mark.slow``, alone or in a list) is not imported at all.

Every test of such a module carries the mark, so ``not slow`` would deselect all of them after
paying for the import (Beam, FastAPI, Dask, moto, schemathesis...); skipping the import selects
exactly the same tests. Modules with fast tests, and every other marker expression, are
collected as usual.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from slow_modules import path_is_slow_module


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    if " ".join(config.option.markexpr.split()) == "not slow" and path_is_slow_module(
        collection_path
    ):
        return True
    return None
