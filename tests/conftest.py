"""Suite-wide collection rule: under ``-m "not slow"`` (make test-fast), a test module marked
slow as a whole (``pytestmark = pytest.mark.slow``, alone or in a list) is not imported at all.

Every test of such a module carries the mark, so ``not slow`` would deselect all of them after
paying for the import (Beam, FastAPI, Dask, moto, schemathesis...); skipping the import selects
exactly the same tests. Modules with fast tests, and every other marker expression, are
collected as usual.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest


def _is_slow_mark(node: ast.expr) -> bool:
    """``pytest.mark.slow`` written as such."""
    return (
        isinstance(node, ast.Attribute)
        and node.attr == "slow"
        and isinstance(node.value, ast.Attribute)
        and node.value.attr == "mark"
        and isinstance(node.value.value, ast.Name)
        and node.value.value.id == "pytest"
    )


def module_is_slow(path: Path) -> bool:
    """Whether the module's own ``pytestmark`` marks every test in it slow."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    for stmt in tree.body:
        if not (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1):
            continue
        target = stmt.targets[0]
        if not (isinstance(target, ast.Name) and target.id == "pytestmark"):
            continue
        marks = stmt.value.elts if isinstance(stmt.value, ast.List | ast.Tuple) else [stmt.value]
        return any(_is_slow_mark(m) for m in marks)
    return False


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    if " ".join(config.option.markexpr.split()) != "not slow":
        return None
    name = collection_path.name
    if (
        collection_path.suffix == ".py"
        and name.startswith("test_")
        and module_is_slow(collection_path)
    ):
        return True
    return None
