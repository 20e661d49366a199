"""``drivecast dataset build`` and ``list`` through the real CLI over a tmp store."""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa
import pytest

from drivecast.cli import main
from feature_store import kinematics as kin
from feature_store import store
from feature_store.datasets import load_dataset
from feature_store.schema import FRAMES


def frames_rows(segment: str, split: str, n: int) -> dict[str, object]:
    """``n`` evenly sampled frames of ``segment``, every FRAMES column filled."""
    t = 100_000 * np.arange(n, dtype=np.int64)
    cols: dict[str, object] = {}
    for c in FRAMES.columns:
        if pa.types.is_floating(c.type):
            cols[c.name] = np.linspace(0.0, 1.0, n)
        elif pa.types.is_boolean(c.type):
            cols[c.name] = np.zeros(n, bool)
        elif pa.types.is_integer(c.type):
            cols[c.name] = np.zeros(n, np.int64)
        elif pa.types.is_string(c.type):
            cols[c.name] = [""] * n
        else:
            cols[c.name] = [list(np.eye(4).ravel())] * n
    cols.update(segment=[segment] * n, split=[split] * n, timestamp_micros=t,
                frame_index=np.arange(n), run_index=kin.run_index(t))  # fmt: skip
    return cols


@pytest.fixture
def store_dir(tmp_path) -> str:
    root = str(tmp_path / "store")
    store.write_table(root, FRAMES, "tr1", frames_rows("tr1", "training", 20))
    store.write_table(root, FRAMES, "tr2", frames_rows("tr2", "training", 17))
    store.write_table(root, FRAMES, "va1", frames_rows("va1", "validation", 16))
    return root


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["dataset", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_build_prints_id_path_and_counts_then_reuses(capsys, store_dir):
    rc, out, _ = cli(capsys, "build", "--store", store_dir, "--recipe", "paper")
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].startswith("dataset paper-") and "reused" not in lines[0]
    dataset_id = lines[0].split()[1]
    path = lines[1].removeprefix("path ")
    assert path == os.path.join(store_dir, "datasets", dataset_id)
    assert lines[2:] == [
        "train 3 windows (1 segments)",  # 17 - 15 + 1: tr2 trains
        "val 6 windows (1 segments)",  # 20 - 15 + 1: tr1 is carved off for validation
        "test 2 windows (1 segments)",
    ]
    ds = load_dataset(dataset_id, store_dir)
    assert ds.numpy("train")[0].shape == (3, 10, 15)
    rc, again, _ = cli(capsys, "build", "--store", store_dir, "--recipe", "paper")
    assert rc == 0 and again.splitlines()[0] == f"dataset {dataset_id}  (reused)"
    rc, forced, _ = cli(capsys, "build", "--store", store_dir, "--recipe", "paper", "--force")
    assert "reused" not in forced.splitlines()[0]


def test_build_options_and_list(capsys, store_dir, tmp_path):
    out_dir = str(tmp_path / "out")
    rc, out, _ = cli(
        capsys, "build", "--store", store_dir, "--past", "4", "--future", "2", "--stride", "2",
        "--out", out_dir,
    )  # fmt: skip
    assert rc == 0 and out.startswith("dataset corrected-")
    dataset_id = out.split()[1]
    ds = load_dataset(os.path.join(out_dir, dataset_id))
    assert ds.manifest["params"] == {"past": 4, "future": 2, "stride": 2}
    # windows of 6 frames every 2nd frame: 20 -> 8, 17 -> 6, 16 -> 6
    assert sum(ds.counts.values()) == 20
    rc, listing, _ = cli(capsys, "list", "--store", store_dir, "--out", out_dir)
    assert rc == 0 and listing.startswith(f"{dataset_id}  corrected v1  train=")
    rc, listing, err = cli(capsys, "list", "--store", store_dir)
    assert rc == 0 and listing == "" and "no datasets" in err


def test_build_error_exits_1(capsys, tmp_path):
    root = str(tmp_path / "bad")
    store.write_table(root, FRAMES, "s", frames_rows("s", "training", 16))
    store.write_table(root, FRAMES, "s", frames_rows("s", "validation", 16))
    rc, _, err = cli(capsys, "build", "--store", root)
    assert rc == 1 and "more than one split" in err


def test_a_segment_with_nan_costs_only_its_windows(capsys, tmp_path):
    """Issue 8: one segment's NaN no longer fails the build for the whole store."""
    root = str(tmp_path / "nan")
    rows = frames_rows("s", "training", 16)
    rows["front_gap_m"] = np.full(16, np.nan)
    store.write_table(root, FRAMES, "s", rows)
    store.write_table(root, FRAMES, "t", frames_rows("t", "training", 16))
    rc, out, _ = cli(capsys, "build", "--store", root)
    assert rc == 0
    path = next(line.split(" ", 1)[1] for line in out.splitlines() if line.startswith("path "))
    entry = load_dataset(path).manifest["non_finite_windows"]
    assert list(entry) == ["s"] and entry["s"]["columns"] == ["front_gap_m"]


def test_a_missing_or_empty_store_exits_2_saying_how_to_fill_it(capsys, tmp_path):
    missing = str(tmp_path / "nothing")
    rc, out, err = cli(capsys, "build", "--store", missing)
    assert rc == 2 and out == "" and f"no store at {missing}" in err and "drivecast etl" in err
    assert not os.path.exists(missing)  # nothing created
    os.mkdir(missing)
    rc, _, err = cli(capsys, "build", "--store", missing)
    assert rc == 2 and "holds no frames" in err and err.count("\n") == 1


def test_a_recipe_that_yields_no_window_exits_2_naming_why(capsys, store_dir):
    """Issue 20: ``--future 100`` exited 0 and listed a dataset of 0 windows in every split."""
    rc, out, err = cli(capsys, "build", "--store", store_dir, "--future", "100")
    assert rc == 2 and out == "" and err.count("\n") == 1
    assert "yields no window" in err and "longest run in the store has 20 frames" in err
    rc, _, err = cli(capsys, "list", "--store", store_dir)
    assert rc == 0 and "no datasets" in err
