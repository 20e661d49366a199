"""``drivecast inspect`` start-up: what a fresh interpreter imports to inspect a file.

Start-up time itself is a benchmark's figure (benchmarks/reader.py); these tests check the
behaviour behind it: reading a local file imports none of the heavy libraries the other verbs
need, nor the machinery (logging, importlib.metadata) that inspect does not use.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = str(Path(__file__).resolve().parents[3])
# Third-party libraries other verbs need (ETL, training, SQL, typed configs).
HEAVY = ("apache_beam", "torch", "pandas", "duckdb", "pyarrow", "numpy", "pydantic")
# Standard-library machinery inspect never uses: logging setup, and the package-metadata
# lookup that crc32c's own __init__ makes for its version (~0.1 s with its email imports).
UNUSED = ("logging", "importlib.metadata")


def _imported_by_inspect(path: Path, *flags: str) -> tuple[str, list[str]]:
    """(stdout, the modules of HEAVY and UNUSED imported) of ``python -m drivecast inspect``
    run as a user runs it: a fresh interpreter, ``runpy`` as ``-m`` does."""
    code = (
        "import runpy, sys\n"
        f"sys.argv = ['drivecast', 'inspect', {str(path)!r}, *{list(flags)!r}]\n"
        "try:\n"
        "    runpy.run_module('drivecast', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    rc = e.code\n"
        f"names = {HEAVY + UNUSED!r}\n"
        "tops = {m.split('.')[0] for m in sys.modules}\n"
        "found = [n for n in names if n in sys.modules or ('.' not in n and n in tops)]\n"
        "print('IMPORTED', rc, ' '.join(found))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": REPO},
        timeout=120,
    )
    last = proc.stdout.splitlines()[-1] if proc.stdout else ""
    assert last.startswith("IMPORTED 0"), proc.stdout + proc.stderr
    return proc.stdout, last.split()[2:]


@pytest.mark.parametrize("as_tar", [False, True], ids=["tfrecord", "tar"])
def test_inspect_imports_nothing_it_does_not_use(
    tmp_path, make_frames, make_records, make_tar, make_segment_bytes, as_tar
):
    frames = make_frames(2)
    if as_tar:
        member = "segment-x_with_camera_labels.tfrecord"
        path = make_tar(tmp_path / "t.tar", {member: make_segment_bytes(frames)})
    else:
        path = make_records(tmp_path / "s.tfrecord", [f.SerializeToString() for f in frames])
    out, imported = _imported_by_inspect(path, "--json")
    assert out.count('"segment"') == 2  # it did read the file
    assert imported == []


def test_inspect_without_logging_still_reports_bad_records(tmp_path, make_frames, make_records):
    """With logging never configured, a bad record is still one line on stderr, exit 1."""
    good = make_frames(1)[0].SerializeToString()
    path = make_records(tmp_path / "s.tfrecord", [good, b"\x08not a frame"])
    proc = subprocess.run(
        [sys.executable, "-m", "drivecast", "inspect", str(path)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": REPO},
        timeout=120,
    )
    assert proc.returncode == 1
    assert len(proc.stdout.splitlines()) == 1
    (line,) = proc.stderr.splitlines()
    assert line.startswith("error: ") and str(path) in line and "Traceback" not in proc.stderr
