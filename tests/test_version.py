"""drivecast/version.py: the one code-version hash, by modules or by package."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

import training
from drivecast import __version__, version


@pytest.fixture
def package(tmp_path, monkeypatch):
    """A package ``pkg_v`` of two modules on sys.path, never imported."""
    root = tmp_path / "pkg_v"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "a.py").write_text("A = 1\n")
    (root / "sub").mkdir()
    (root / "sub" / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield root
    version.source_hash.cache_clear()


def test_a_package_is_every_module_of_its_folder():
    folder = Path(training.__file__).parent
    names = {f"training.{p.stem}" for p in folder.glob("*.py")}
    want = {"training"} | names - {"training.__init__"}
    assert set(version.package_modules("training")) == want
    assert version.code_version("training") == version.code_version(
        version.package_modules("training")
    )


def test_the_hash_follows_the_source_and_reads_without_importing(package):
    assert version.package_modules("pkg_v") == ("pkg_v", "pkg_v.a")
    before = version.code_version("pkg_v")
    assert before.startswith(f"drivecast-{__version__}+") and "pkg_v.a" not in sys.modules
    (package / "a.py").write_text("A = 2\n")
    version.source_hash.cache_clear()
    assert version.code_version("pkg_v") != before
    assert version.code_version(("pkg_v.a",)) != version.code_version(("pkg_v",))


def test_the_feature_code_is_the_modules_the_etl_keys_on():
    assert version.feature_code_version() == version.code_version(version.FEATURE_MODULES)
