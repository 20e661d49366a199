"""tests/helpers/slow_modules.py: which modules make test-fast skip without importing them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from slow_modules import module_is_slow, path_is_slow_module

TESTS = Path(__file__).resolve().parent


@pytest.mark.parametrize(
    ("source", "slow"),
    [
        ("import pytest\npytestmark = pytest.mark.slow\n", True),
        ("pytestmark = [pytest.mark.slow, pytest.mark.skipif(True, reason='x')]\n", True),
        ("pytestmark = (pytest.mark.timeout(5), pytest.mark.slow)\n", True),
        ("pytestmark = pytest.mark.timeout(5)\n", False),
        ("pytestmark = [pytest.mark.skipif(True, reason='slow')]\n", False),
        # Only some tests slow: the module has fast tests and must be imported.
        ("@pytest.mark.slow\ndef test_a():\n    pass\n\ndef test_b():\n    pass\n", False),
        ("def test_a():\n    pytestmark = pytest.mark.slow\n", False),  # not the module's
        ("", False),
    ],
)
def test_only_a_module_wide_slow_mark_counts(source, slow):
    assert module_is_slow(source) is slow


def test_paths_other_than_test_modules_are_never_skipped(tmp_path):
    slow = "import pytest\npytestmark = pytest.mark.slow\n"
    for name in ("conftest.py", "helper.py", "test_notes.txt"):
        (tmp_path / name).write_text(slow)
        assert not path_is_slow_module(tmp_path / name)
    (tmp_path / "test_x.py").write_text(slow)
    assert path_is_slow_module(tmp_path / "test_x.py")
    assert not path_is_slow_module(tmp_path)


def test_a_skipped_module_has_no_test_that_not_slow_would_select(tmp_path):
    # A real pytest run over a copy of the rule: the slow module's tests are not collected
    # (its import would fail loudly), the fast module's are, and "not slow" still deselects
    # the slow test of the mixed module.
    (tmp_path / "conftest.py").write_text((TESTS / "conftest.py").read_text())
    (tmp_path / "slow_modules.py").write_text((TESTS / "helpers/slow_modules.py").read_text())
    (tmp_path / "test_all_slow.py").write_text(
        "import pytest\nimport no_such_module_anywhere\npytestmark = pytest.mark.slow\n"
        "def test_s():\n    pass\n"
    )
    (tmp_path / "test_mixed.py").write_text(
        "import pytest\n@pytest.mark.slow\ndef test_s():\n    pass\ndef test_f():\n    pass\n"
    )
    args = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--collect-only", "-q"]
    args += ["-o", "addopts=", "-o", "pythonpath=.", "--rootdir", str(tmp_path), str(tmp_path)]
    # Only pytest's own plugins: the installed ones take seconds to load and play no part.
    env = {**os.environ, "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    fast = subprocess.run([*args, "-m", "not slow"], capture_output=True, text=True, env=env)
    assert fast.returncode == 0, fast.stdout + fast.stderr
    assert "test_mixed.py::test_f" in fast.stdout and "test_s" not in fast.stdout
    everything = subprocess.run(args, capture_output=True, text=True, env=env)
    assert everything.returncode != 0 and "no_such_module_anywhere" in everything.stdout
