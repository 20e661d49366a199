"""The dataset builder on a real tmp store: windows, runs, smoothing, causality, splits, ids."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pytest
import torch

from feature_store import kinematics as kin
from feature_store import store
from feature_store.datasets import (
    NoWindows,
    build_dataset,
    dataset_record,
    find_dataset,
    list_datasets,
    load_dataset,
    of_store,
)
from feature_store.recipes import CORRECTED_RECIPE, PAPER_RECIPE, Recipe
from feature_store.schema import FRAMES
from feature_store.smoothing import centred_moving_average, trailing_moving_average

STEP = 100_000  # 10 Hz, in micros
PAST, FUTURE = 10, 5
SPAN = PAST + FUTURE


def frames_rows(segment: str, split: str, t: np.ndarray, seed: int) -> dict[str, object]:
    """Every FRAMES column for frames at ``t``: a ramp plus noise in every number, the time
    handling from feature_store.kinematics (so a gap starts a new run)."""
    rng = np.random.default_rng(seed)
    t = np.asarray(t, dtype=np.int64)
    n = len(t)
    cols: dict[str, object] = {}
    for c in FRAMES.columns:
        if pa.types.is_floating(c.type):
            cols[c.name] = 0.05 * np.arange(n) + rng.normal(size=n)
        elif pa.types.is_boolean(c.type):
            cols[c.name] = rng.random(n) < 0.5
        elif pa.types.is_integer(c.type):
            cols[c.name] = rng.integers(0, 12, n)
        elif pa.types.is_string(c.type):
            cols[c.name] = [""] * n
        else:  # pose
            cols[c.name] = [list(np.eye(4).ravel())] * n
    cols.update(
        segment=[segment] * n,
        split=[split] * n,
        source=["synthetic"] * n,
        timestamp_micros=t,
        frame_index=np.arange(n),
        dt_s=kin.dt_seconds(t),
        duplicate_timestamp=kin.duplicate_timestamp(t),
        time_gap=kin.time_gap(t),
        run_start=kin.run_start(t),
        run_index=kin.run_index(t),
    )
    return cols


def even(n: int, start: int = 0) -> np.ndarray:
    return start + STEP * np.arange(n, dtype=np.int64)


# segment -> (split, timestamps). seg_gap: a 0.5 s gap after its 20th frame (runs of 20 and 18).
SEGMENTS = {
    "seg_a": ("training", even(30)),
    "seg_gap": ("training", np.concatenate([even(20), even(18, 20 * STEP + 500_000)])),
    "seg_c": ("training", even(16)),
    "seg_d": ("training", even(14)),  # shorter than one window: no window
    "seg_v1": ("validation", even(22)),
    "seg_v2": ("validation", even(17)),
    "seg_u": ("unknown", even(19)),
}
RUN_LENGTHS = {"seg_a": [30], "seg_gap": [20, 18], "seg_c": [16], "seg_d": [14],
               "seg_v1": [22], "seg_v2": [17], "seg_u": [19]}  # fmt: skip


def write_store(root: str, segments=SEGMENTS, overrides=None) -> dict[str, dict]:
    rows = {}
    for i, (seg, (split, t)) in enumerate(sorted(segments.items())):
        cols = frames_rows(seg, split, t, seed=i)
        for (oseg, col, idx), value in (overrides or {}).items():
            if oseg == seg:
                cols[col] = np.array(cols[col], copy=True)
                cols[col][idx] = value
        store.write_table(root, FRAMES, seg, cols)
        rows[seg] = cols
    return rows


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("store"))
    raw = write_store(root)
    return root, raw, build_dataset(root, "corrected"), build_dataset(root, "paper")


def hand_count(lengths: list[int], stride: int = 1) -> int:
    return sum((n - SPAN) // stride + 1 for n in lengths if n >= SPAN)


def test_window_count_equals_hand_count(built):
    root, _, corrected, paper = built
    train_val = ["seg_a", "seg_gap", "seg_c", "seg_d"]
    paper_train = sum(hand_count(RUN_LENGTHS[s]) for s in train_val)

    # The paper recipe carves its validation part from the training tars' segments.
    val = set(paper.split_segments("val"))
    assert val and val < set(train_val)
    assert val == set(corrected.split_segments("val")) & set(train_val)
    assert paper.counts["train"] + paper.counts["val"] == paper_train == 16 + (6 + 4) + 2 + 0
    assert paper.counts["test"] == hand_count([22]) + hand_count([17]) == 11
    everything = sum(hand_count(v) for v in RUN_LENGTHS.values())
    assert sum(corrected.counts.values()) == everything  # unknown is hashed in, not dropped
    strided = build_dataset(root, "paper", stride=3)
    strided_n = strided.counts["train"] + strided.counts["val"]
    assert strided_n == sum(hand_count(RUN_LENGTHS[s], 3) for s in train_val)
    shapes = paper.numpy("train")
    n_train = paper.counts["train"]
    assert shapes[0].shape == (n_train, PAST, 15) and shapes[1].shape == (n_train, 5, 3)
    assert shapes[0].dtype == shapes[1].dtype == np.float32


def test_windows_never_cross_a_segment_or_a_time_gap(built):
    _, _, corrected, paper = built
    for ds in (corrected, paper):
        keys = ds.frame_keys()
        seg = keys.column("segment").to_numpy(zero_copy_only=False)
        run = keys.column("run_index").to_numpy()
        for split in ("train", "val", "test"):
            rows = ds.rows(split)
            assert rows.shape[1] == SPAN
            assert (seg[rows] == seg[rows[:, :1]]).all()
            assert (run[rows] == run[rows[:, :1]]).all()
            wk = ds.window_keys(split)
            assert (np.diff(wk["timestamp_micros"], axis=1) == STEP).all()  # no gap inside
            assert (np.diff(wk["frame_index"], axis=1) == 1).all()
            firsts = zip(wk["segment"], wk["frame_index"][:, 0], strict=True)
            starts = {(s, int(f)) for s, f in firsts}
            assert len(starts) == len(rows)  # no duplicate window
    gap_starts = []
    for split in ("train", "val"):  # seg_gap is a training tar's segment: train or val
        gap = paper.window_keys(split)
        in_gap_segment = gap["segment"] == "seg_gap"
        gap_starts += sorted(int(f) for f in gap["frame_index"][in_gap_segment, 0])
    assert gap_starts == list(range(0, 6)) + list(range(20, 24))


def expected_smoothed(raw: dict, seg: str, column: str, kind: str, window: int) -> np.ndarray:
    """Per frame of ``seg``: ``column`` smoothed by the numpy function, run by run."""
    values = np.asarray(raw[seg][column], dtype=float)
    runs = np.asarray(raw[seg]["run_index"])
    out = np.empty_like(values)
    for r in np.unique(runs):
        m = runs == r
        fn = centred_moving_average if kind == "centred" else trailing_moving_average
        out[m] = fn(values[m], window)
    return out


@pytest.mark.parametrize("which", ["corrected", "paper"])
def test_sql_smoothing_equals_numpy_smoothing_edges_included(built, which):
    _, raw, corrected, paper = built
    ds = corrected if which == "corrected" else paper
    rec = ds.recipe
    for split in ("train", "val", "test"):
        x, y = ds.numpy(split)
        wk = ds.window_keys(split)
        for w in range(len(x)):
            seg, fi = wk["segment"][w], wk["frame_index"][w]
            for j, col in enumerate(rec.input_names):
                s = rec.smoothing
                exp = expected_smoothed(raw, seg, col, s.kind, s.window)[fi[:PAST]]
                np.testing.assert_allclose(x[w, :, j], exp, rtol=1e-5, atol=1e-5)
            for j, col in enumerate(rec.targets):
                s = rec.target_smoothing
                exp = expected_smoothed(raw, seg, col, s.kind, s.window)[fi[PAST:]]
                np.testing.assert_allclose(y[w, :, j], exp, rtol=1e-5, atol=1e-5)
    # The edges were exercised: windows starting at a run's first frame, ending at its last.
    wk = ds.window_keys("train")
    assert 0 in wk["frame_index"][:, 0] and 29 in wk["frame_index"][:, -1]


def window_of(ds, seg: str, first: int) -> tuple[np.ndarray, np.ndarray]:
    for split in ("train", "val", "test"):
        wk = ds.window_keys(split)
        hit = np.flatnonzero((wk["segment"] == seg) & (wk["frame_index"][:, 0] == first))
        if hit.size:
            x, y = ds.numpy(split)
            return x[hit[0]], y[hit[0]]
    raise AssertionError(f"no window of {seg} at {first}")


def test_corrected_inputs_are_causal_and_paper_inputs_leak(tmp_path):
    """Changing frames after a window's last observed frame: corrected x unchanged (causal),
    paper x changed (its centred average reads the future: the documented leak)."""
    first = 5
    after = first + PAST  # the first frame the model must predict
    base_root, changed_root = str(tmp_path / "base"), str(tmp_path / "changed")
    write_store(base_root)
    changes = {}
    for col in ("speed_long_mps", "accel_long_mps2", "vx", "ax"):
        for k in range(after, after + 3):
            changes[("seg_a", col, k)] = 50.0 + k
    write_store(changed_root, overrides=changes)
    for name, leaks in (("corrected", False), ("paper", True)):
        x0, y0 = window_of(build_dataset(base_root, name), "seg_a", first)
        x1, y1 = window_of(build_dataset(changed_root, name), "seg_a", first)
        assert not np.array_equal(y0, y1)  # the change is real: the targets see it
        if leaks:
            assert not np.array_equal(x0, x1)
            changed = np.flatnonzero(~np.isclose(x0, x1).all(axis=0))
            assert set(PAPER_RECIPE.input_names[i] for i in changed) == {"vx", "ax"}
        else:
            np.testing.assert_array_equal(x0, x1)
    assert CORRECTED_RECIPE.causal and not PAPER_RECIPE.causal


def test_split_rules(built):
    _, _, corrected, paper = built
    for ds in (corrected, paper):
        keys = ds.frame_keys().to_pylist()
        per_segment: dict[str, set] = {}
        for r in keys:
            per_segment.setdefault(r["segment"], set()).add(r["dataset_split"])
        assert all(len(s) == 1 for s in per_segment.values())  # no segment in two splits
    paper_split = {r["segment"]: r["dataset_split"] for r in paper.frame_keys().to_pylist()}
    assert {s for s, v in paper_split.items() if v in ("train", "val")} == {
        "seg_a", "seg_gap", "seg_c", "seg_d"
    }  # fmt: skip
    assert "val" in {paper_split[s] for s in ("seg_a", "seg_gap", "seg_c", "seg_d")}
    assert {s for s, v in paper_split.items() if v == "test"} == {"seg_v1", "seg_v2"}
    assert "seg_u" not in paper_split and paper.manifest["excluded_segments"] == ["seg_u"]
    corr = {r["segment"]: r["dataset_split"] for r in corrected.frame_keys().to_pylist()}
    assert corr["seg_v1"] == corr["seg_v2"] == "test"
    training = [corr[s] for s in ("seg_a", "seg_gap", "seg_c", "seg_d")]
    assert "val" in training and "train" in training and "test" not in training
    assert "seg_u" in corr
    assert corrected.manifest["counts"]["val"]["segments"] >= 1
    for ds, split_of in ((paper, paper_split), (corrected, corr)):
        for split in ("train", "val", "test"):  # split_segments: the frames' assignment
            assert ds.split_segments(split) == sorted(s for s, v in split_of.items() if v == split)
    with pytest.raises(KeyError, match="no split 'validation'"):
        corrected.split_segments("validation")


def test_ids_stable_rebuild_skipped_and_change_with_store(tmp_path):
    root = str(tmp_path / "store")
    write_store(root, {k: SEGMENTS[k] for k in ("seg_a", "seg_v1")})
    first = build_dataset(root, "corrected")
    again = build_dataset(root, "corrected")
    assert again.dataset_id == first.dataset_id and again.reused and not first.reused
    assert again.manifest["created_at"] == first.manifest["created_at"]
    assert build_dataset(root, "corrected", past=8).dataset_id != first.dataset_id
    assert build_dataset(root, "paper").dataset_id != first.dataset_id
    forced = build_dataset(root, "corrected", force=True)
    assert forced.dataset_id == first.dataset_id and not forced.reused
    store.write_table(root, FRAMES, "seg_c", frames_rows("seg_c", "training", even(16), 9))
    changed = build_dataset(root, "corrected")
    assert changed.dataset_id != first.dataset_id
    counts = changed.manifest["counts"]
    assert counts["train"]["segments"] + counts["val"]["segments"] == 2
    os.utime(store.table_files(root, FRAMES)[0], ns=(1, 1))  # same bytes, another mtime
    assert build_dataset(root, "corrected").dataset_id != changed.dataset_id
    ids = {d.dataset_id for d in list_datasets(root)}
    assert {first.dataset_id, changed.dataset_id} <= ids
    assert not [n for n in os.listdir(os.path.join(root, "datasets")) if n.startswith(".")]


def test_manifest_content(built):
    root, _, corrected, _ = built
    with open(os.path.join(corrected.path, "manifest.json")) as f:
        m = json.load(f)
    assert m["dataset_id"] == corrected.dataset_id == os.path.basename(corrected.path)
    assert m["recipe"]["name"] == "corrected" and m["recipe"]["version"] == 1
    assert m["recipe"]["recipe_id"] == CORRECTED_RECIPE.recipe_id
    assert Recipe.from_definition(m["recipe"]["definition"]) == CORRECTED_RECIPE
    assert m["feature_names"] == list(CORRECTED_RECIPE.input_names)
    assert m["target_names"] == ["accel_long_mps2", "accel_lat_mps2"]
    assert m["params"] == {"past": 10, "future": 5, "stride": 1}
    files = store.table_files(root, FRAMES)
    assert [os.path.join(root, f["path"]) for f in m["store_files"]] == files
    sizes = [os.path.getsize(p) for p in files]
    assert [f["size"] for f in m["store_files"]] == sizes
    assert sum(c["windows"] for c in m["counts"].values()) == sum(corrected.counts.values())
    assert m["arrays"]["train"]["x"]["shape"] == [corrected.counts["train"], 10, 13]
    assert m["drivecast_version"] and m["created_at"] and "AVG(" in m["sql"]


def test_load_round_trip_and_torch(built):
    root, _, corrected, _ = built
    loaded = load_dataset(corrected.dataset_id, root)
    by_path = load_dataset(corrected.path)
    for split in ("train", "val", "test"):
        arrays = (corrected.numpy(split), loaded.numpy(split), by_path.numpy(split))
        for a, b, c in zip(*arrays, strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a, c)
        np.testing.assert_array_equal(corrected.rows(split), loaded.rows(split))
    assert loaded.frame_keys().equals(corrected.frame_keys())
    x, y = loaded.torch("train")
    assert isinstance(x, torch.Tensor) and x.dtype == torch.float32
    assert np.shares_memory(x.numpy(), loaded.numpy("train")[0])
    assert torch.equal(y, torch.from_numpy(corrected.numpy("train")[1]))
    with pytest.raises(FileNotFoundError):
        load_dataset("corrected-nope", root)


def test_a_non_finite_value_costs_only_its_windows_and_names_the_segment(tmp_path, caplog):
    """Defect 6 of issue 8: one NaN failed the build for the whole store, naming no segment."""
    clean = str(tmp_path / "clean")
    write_store(clean, {"seg_a": SEGMENTS["seg_a"], "seg_c": SEGMENTS["seg_c"]})
    root = str(tmp_path / "nan")
    overrides = {("seg_a", "front_gap_m", 3): np.nan, ("seg_a", "ax", 20): np.inf}
    write_store(root, {"seg_a": SEGMENTS["seg_a"], "seg_c": SEGMENTS["seg_c"]}, overrides)
    ds = build_dataset(root, "corrected")
    ref = build_dataset(clean, "corrected")
    entry = ds.manifest["non_finite_windows"]
    assert list(entry) == ["seg_a"] and set(entry["seg_a"]["columns"]) <= {"front_gap_m", "ax"}
    assert "front_gap_m" in entry["seg_a"]["columns"]
    assert entry["seg_a"]["windows"] > 0 and "seg_a" in caplog.text
    lost = sum(c["non_finite_windows"] for c in ds.manifest["counts"].values())
    assert lost == entry["seg_a"]["windows"]
    assert sum(ds.counts.values()) == sum(ref.counts.values()) - lost
    for split in ("train", "val", "test"):
        x, y = ds.numpy(split)
        assert np.isfinite(x).all() and np.isfinite(y).all()


def test_mixed_splits_are_an_error(tmp_path):
    mixed = str(tmp_path / "mixed")
    store.write_table(mixed, FRAMES, "s", frames_rows("s", "training", even(16), 0))
    store.write_table(mixed, FRAMES, "s", frames_rows("s", "validation", even(16), 0))
    with pytest.raises(ValueError, match="more than one split"):
        build_dataset(mixed, "paper")


def test_a_recipe_that_yields_no_window_is_an_error_naming_why(tmp_path):
    """Issue 20: an empty store, or windows longer than any run, built an empty dataset (0
    windows in every split) and said nothing."""
    empty = str(tmp_path / "empty")
    with pytest.raises(NoWindows, match="no frames"):
        build_dataset(empty, "corrected")
    root = str(tmp_path / "s")
    write_store(root, {k: SEGMENTS[k] for k in ("seg_a", "seg_v1")})
    with pytest.raises(NoWindows, match=r"future 100 yields no window: .* longest run .* has"):
        build_dataset(root, "corrected", future=100)
    assert not os.path.exists(os.path.join(root, "datasets"))  # nothing written


def test_a_dataset_is_found_again_by_its_store_named_any_way(tmp_path, monkeypatch):
    """A record made where the store was ``store`` (relative) names the same dataset from
    another working directory and through a symbolic link; so does an older record, whose
    ``dataset_path`` is relative to the working directory of the run that wrote it."""
    real = tmp_path / "W" / "store"
    write_store(str(real), {k: SEGMENTS[k] for k in ("seg_a", "seg_v1")})
    (tmp_path / "link").symlink_to(tmp_path / "W", target_is_directory=True)
    other = tmp_path / "other"
    write_store(str(other), {k: SEGMENTS[k] for k in ("seg_c", "seg_v2")})
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "link")  # trained through the link, with relative names
    ds = build_dataset("store", "corrected")
    record = dataset_record(ds, "store")
    assert record == {"dataset_id": ds.dataset_id, "store": os.path.realpath(real),
                      "dataset_dir": f"datasets/{ds.dataset_id}"}  # fmt: skip
    assert ds.manifest["store"] == os.path.realpath(real)
    older = {"dataset_id": ds.dataset_id, "dataset_path": f"store/datasets/{ds.dataset_id}"}
    monkeypatch.chdir(tmp_path / "elsewhere")
    for name in (str(real), str(tmp_path / "link" / "store"), "../W/store", "../link/store"):
        for rec in (record, older):
            assert of_store(rec, name), (name, rec)
            assert find_dataset(rec, name).dataset_id == ds.dataset_id
        assert not of_store(record, str(other)) and not of_store(older, str(other))
    moved = tmp_path / "moved"
    os.rename(tmp_path / "W", moved)  # the store moved: its datasets are still its own
    assert of_store(record, str(moved / "store"))
    assert find_dataset(record, str(moved / "store")).dataset_id == ds.dataset_id
