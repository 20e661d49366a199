"""benchmarks/learning_curve.py end to end in quick mode on a small synthetic store: a row per
(N, model), N increasing, nested training subsets, intervals around each MAE, the figure and
the table written, and the test split never predicted."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import pytest

from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world

pytestmark = pytest.mark.slow

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "learning_curve.py"
MODELS = ("persist", "zero", "idm", "lightgbm", "nn")
COUNTS = (1, 3, 6)


def load_benchmark():
    spec = importlib.util.spec_from_file_location("drivecast_benchmark_learning_curve", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being defined
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    """Ten training segments of 40 frames (two or more go to validation), numbers only."""
    root = tmp_path_factory.mktemp("curve_store")
    write_world(root / "world", tars=1, segments_per_tar=10, frames=40, seed=7, image_width=160,
                cameras="FRONT", splits=("training",))  # fmt: skip
    tars = sorted(str(p) for p in (root / "world").glob("*.tar"))
    out = str(root / "store")
    etl.run(ETLConfig(input=tars, store=out, cameras="none", previews=False))
    return out


@pytest.fixture(scope="module")
def run(store, tmp_path_factory):
    bench = load_benchmark()
    out = tmp_path_factory.mktemp("curve_out")
    argv = ["--store", store, "--quick", "--segments", ",".join(map(str, COUNTS)),
            "--model", ",".join(MODELS), "--out", str(out)]  # fmt: skip
    assert bench.main(argv) == 0
    with open(out / "learning_curve.csv") as f:
        return bench, out, list(csv.DictReader(f))


def test_a_row_per_count_and_model_with_n_increasing(run):
    _, _, rows = run
    assert [(int(r["n_segments"]), r["model"]) for r in rows] == [
        (n, m) for n in COUNTS for m in MODELS
    ]
    ns = [int(r["n_segments"]) for r in rows]
    assert ns == sorted(ns)
    # two validation segments: the bootstrap's resamples differ, so the intervals have width
    assert all(float(r["val_mae_x_low"]) < float(r["val_mae_x_high"]) for r in rows)
    for r in rows:
        assert r["quick"] == "True"
        low, mae, high = (float(r[k]) for k in ("val_mae_x_low", "val_mae_x", "val_mae_x_high"))
        assert 0 <= low <= mae <= high, r["model"]
        assert float(r["fit_seconds"]) >= 0
        if r["model"] == "persist":
            assert r["delta_persist_x"] == ""
        else:
            d = [float(r[k]) for k in ("delta_persist_x_low", "delta_persist_x",
                                       "delta_persist_x_high")]  # fmt: skip
            assert d[0] <= d[1] <= d[2], r["model"]


def test_training_subsets_are_nested_and_of_size_n(run):
    _, _, rows = run
    by_n: dict[int, set[str]] = {}
    for r in rows:
        segs = set(r["train_segments"].split(";"))
        n = int(r["n_segments"])
        assert len(segs) == n
        assert by_n.setdefault(n, segs) == segs, "every model of one N sees the same segments"
    ns = sorted(by_n)
    for small, large in zip(ns, ns[1:], strict=False):
        assert by_n[small] < by_n[large]
    windows = [int(r["train_windows"]) for r in rows if r["model"] == "persist"]
    assert windows == sorted(windows) and windows[0] < windows[-1]


def test_persist_and_the_differences_agree(run):
    _, _, rows = run
    persist = {int(r["n_segments"]): float(r["val_mae_x"]) for r in rows if r["model"] == "persist"}
    assert len(set(persist.values())) == 1  # nothing fitted: the same on every subset
    for r in rows:
        if r["model"] != "persist":
            diff = float(r["val_mae_x"]) - persist[int(r["n_segments"])]
            assert float(r["delta_persist_x"]) == pytest.approx(diff, abs=1e-9)


def test_the_table_and_the_figure_are_written_and_say_smoke(run):
    _, out, _ = run
    md = (out / "learning_curve.md").read_text()
    assert "Smoke run" in md
    assert md.count("\n| ") == 1 + len(COUNTS) * len(MODELS)  # header + rows
    for ext in ("png", "pdf"):
        assert (out / f"learning_curve.{ext}").stat().st_size > 1000


def test_a_seed_draws_another_order_and_the_test_split_is_not_read(run, store, monkeypatch):
    bench, _, _ = run
    from feature_store.datasets import build_dataset
    from training.data import build_tensors

    segments = build_tensors(build_dataset(store, "corrected")).splits["train"].segment
    orders = {tuple(bench.segment_order(segments, seed)) for seed in range(6)}
    assert len(orders) > 1 and all(sorted(o) == sorted(set(segments)) for o in orders)
    assert bench.segment_order(segments, 3) == bench.segment_order(segments, 3)

    from training.predictor import Predictor

    splits = []
    real = Predictor.predict_split

    def spy(self, t, split):
        splits.append(split)
        return real(self, t, split)

    monkeypatch.setattr(Predictor, "predict_split", spy)
    out = str(Path(store).parent / "o")
    argv = ["--store", store, "--quick", "--segments", "1", "--model", "persist,idm,lightgbm,nn"]
    assert bench.main([*argv, "--out", out]) == 0
    assert splits and set(splits) == {"val"}


def test_counts_above_the_training_segments_are_left_out(run, store, tmp_path, capsys):
    bench, _, _ = run
    assert bench.main(["--store", store, "--quick", "--segments", "1,99", "--model", "persist",
                       "--out", str(tmp_path)]) == 0  # fmt: skip
    assert "N = 99: only" in capsys.readouterr().err
    with open(tmp_path / "learning_curve.csv") as f:
        assert [r["n_segments"] for r in csv.DictReader(f)] == ["1"]
    with pytest.raises(SystemExit):
        bench.main(["--store", store, "--model", "lstm_front", "--out", str(tmp_path)])


def test_runs_of_other_models_merge_into_one_curve(run, tmp_path):
    """Two runs side by side (persist + zero, persist + the others) merge into the one run's
    rows; a model in both runs is refused with one line."""
    bench, out, rows = run
    fields = list(rows[0])
    parts = {"a": ("persist", "zero"), "b": tuple(m for m in MODELS if m != "zero")}
    for name, models in parts.items():
        with open(tmp_path / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fields)
            w.writeheader()
            w.writerows(r for r in rows if r["model"] in models)
    csvs = [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]
    assert bench.main(["--merge", *csvs, "--out", str(tmp_path / "m")]) == 0
    with open(tmp_path / "m" / "learning_curve.csv") as f:
        merged = list(csv.DictReader(f))
    key = lambda r: (int(r["n_segments"]), r["model"])  # noqa: E731
    assert sorted(map(key, merged)) == sorted(map(key, rows))
    by = {key(r): r for r in rows}
    assert all(r["val_mae_x"] == by[key(r)]["val_mae_x"] for r in merged)
    assert (tmp_path / "m" / "learning_curve.png").stat().st_size > 1000
    assert bench.main(["--merge", csvs[1], csvs[1], "--out", str(tmp_path / "x")]) == 2
