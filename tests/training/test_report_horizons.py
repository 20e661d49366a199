"""The report's MAE x by horizon (persist beside every model) and its learning curve over the
datasets of one recipe, from a small registry of real evaluations (no training)."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from training import figures
from training.evaluate import Evaluation
from training.registry import Registry
from training.report import write_report

P, SEGMENTS, PER_SEGMENT = 5, 12, 10
RECIPE_ID = "r" * 16
# The model -> the noise of its errors at each horizon 1..P (m/s^2): lstm_12 beats persist at
# every horizon; nn beats it at h1..h4 and is far worse at h5.
NOISE = {
    "persist": [0.3] * P,
    "lstm_12": [0.1] * P,
    "nn": [0.1, 0.1, 0.1, 0.1, 1.5],
}


@pytest.fixture(autouse=True)
def _no_unrelated_figures(monkeypatch):
    """The figures these tests do not look at (seconds of CPU each) are not drawn."""
    for name in ("pred_vs_true", "time_plot"):
        monkeypatch.setattr(figures, name, lambda *a, **k: [])


def _evaluation(model: str, dataset_id: str, noise: list[float], seed: int) -> Evaluation:
    w = SEGMENTS * PER_SEGMENT
    rng = np.random.default_rng(seed)
    true = rng.normal(size=(w, P, 2)).astype(np.float32)
    err = rng.normal(size=(w, P, 2)) * np.asarray(noise)[None, :, None]
    return Evaluation(
        model=model,
        version="",
        dataset_id=dataset_id,
        target_names=["accel_long_mps2", "accel_lat_mps2"],
        pred=(true + err).astype(np.float32),
        true=true,
        segment=np.repeat([f"{dataset_id}-seg{g}" for g in range(SEGMENTS)], PER_SEGMENT),
        timestamp_micros=np.tile(np.arange(PER_SEGMENT, dtype=np.int64), SEGMENTS),
        frame_index=np.tile(np.arange(PER_SEGMENT, dtype=np.int32), SEGMENTS),
    )


def _dataset(store: str, dataset_id: str, train_segments: int) -> None:
    """A dataset manifest as feature_store.datasets writes it (the fields the report reads)."""
    folder = os.path.join(store, "datasets", dataset_id)
    os.makedirs(folder)
    counts = {"train": {"segments": train_segments, "windows": 100 * train_segments},
              "val": {"segments": 2, "windows": 20},
              "test": {"segments": SEGMENTS, "windows": SEGMENTS * PER_SEGMENT}}  # fmt: skip
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        json.dump({"dataset_id": dataset_id, "store": store, "counts": counts}, f)


def _register(
    registry: Registry,
    store: str,
    dataset_id: str,
    model: str,
    created: str,
    noise: list[float] | None = None,
    seed: int = 0,
) -> str:
    """Register ``model`` trained and evaluated on ``dataset_id``; returns its version."""
    ev = _evaluation(model, dataset_id, noise or NOISE[model], seed)
    with registry.draft(model) as d:
        meta = {"dataset_id": dataset_id, "store": store, "dataset_dir": f"datasets/{dataset_id}",
                "recipe": "corrected", "recipe_id": RECIPE_ID, "created_at": created,
                "target_names": ev.target_names, "options": {"quick": False}}  # fmt: skip
        ev.save(d.path)
        return registry.commit(d, meta).version


def _world(tmp_path, datasets: dict[str, int]) -> tuple[Registry, str]:
    """A registry with persist, lstm_12 and nn on each dataset (id -> training segments)."""
    store = str(tmp_path / "store")
    registry = Registry(str(tmp_path / "models"))
    for i, (did, n) in enumerate(datasets.items()):
        _dataset(store, did, n)
        for j, model in enumerate(NOISE):
            _register(registry, store, did, model, f"2024-01-0{i + 1}T00:00:0{j}Z", seed=i)
    return registry, store


def _section(text: str, heading: str) -> str:
    return text.split(f"## {heading}")[1].split("\n## ")[0]


def _md_tables(section: str) -> list[list[list[str]]]:
    """The markdown tables of a section, each as its rows of cells (header first)."""
    tables, current = [], []
    for line in section.splitlines() + [""]:
        if line.startswith("|"):
            if not line.startswith("|---"):
                current.append([c.strip() for c in line.strip("|").split("|")])
        elif current:
            tables.append(current)
            current = []
    return tables


def test_mae_x_by_horizon_has_p_columns_with_persist_beside_every_model(tmp_path):
    registry, _ = _world(tmp_path, {"corrected-a": 10})
    out = tmp_path / "report"
    text = open(write_report(registry, str(out))).read()
    section = _section(text, "MAE x by horizon")
    mae, diff = _md_tables(section)
    assert mae[0] == ["model", *[f"h{h} (0.{h} s)" for h in range(1, P + 1)]]
    assert [r[0] for r in mae[1:]] == ["persist", "nn", "lstm_12"]
    assert diff[0][1:] == [f"Δ h{h} (0.{h} s) vs persist" for h in range(1, P + 1)]
    assert [r[0] for r in diff[1:]] == ["nn", "lstm_12"]
    # The table's numbers are the evaluation's own MAE by horizon (metrics' mae_by_step_x).
    nn = registry.latest("nn").metrics()["mae_by_step_x"]
    cells = next(r for r in mae if r[0] == "nn")[1:]
    assert [float(c.split(" [")[0]) for c in cells] == [round(v, 4) for v in nn]
    rows = {r["model"]: r for r in csv.DictReader(open(out / "mae_by_horizon.csv"))}
    assert set(rows) == {"persist", "nn", "lstm_12"}
    for h in range(1, P + 1):
        r = rows["nn"]
        assert (
            float(r[f"MAE x h{h} low"]) <= float(r[f"MAE x h{h}"]) <= float(r[f"MAE x h{h} high"])
        )
        assert float(r[f"low x h{h} vs persist"]) <= float(r[f"diff x h{h} vs persist"])
        assert rows["persist"][f"diff x h{h} vs persist"] == "–"
    assert "mae_by_horizon.png" in text


def test_a_model_worse_than_persist_at_a_horizon_is_not_said_to_beat_it_there(tmp_path):
    registry, _ = _world(tmp_path, {"corrected-a": 10})
    store = str(tmp_path / "store")
    _register(registry, store, "corrected-a", "idm", "2024-01-01T00:00:09Z", NOISE["persist"])
    text = open(write_report(registry, str(tmp_path / "report"))).read()
    lines = [ln for ln in _section(text, "MAE x by horizon").splitlines() if ln.startswith("- ")]
    assert "- nn beats persist at h1, h2, h3, h4; worse than persist at h5." in lines
    assert "- lstm_12 beats persist at h1, h2, h3, h4, h5." in lines
    # idm predicts what persist predicts (the same draw): a difference of 0 beats nothing.
    assert "- idm beats persist at no horizon; within noise at h1, h2, h3, h4, h5." in lines
    rows = {r["model"]: r for r in csv.DictReader(open(tmp_path / "report" / "mae_by_horizon.csv"))}
    assert float(rows["nn"]["low x h5 vs persist"]) > 0  # worse, and the interval says so


def test_without_persist_the_horizon_section_says_so(tmp_path):
    store = str(tmp_path / "store")
    registry = Registry(str(tmp_path / "models"))
    _dataset(store, "corrected-a", 10)
    _register(registry, store, "corrected-a", "lstm_12", "2024-01-01T00:00:00Z")
    text = open(write_report(registry, str(tmp_path / "report"))).read()
    section = _section(text, "MAE x by horizon")
    assert len(_md_tables(section)) == 1  # no table of differences to a missing persist
    assert "persist is not in this report: train it" in section


def test_the_learning_curve_appears_only_with_two_datasets_or_more(tmp_path):
    registry, store = _world(tmp_path, {"corrected-a": 10})
    out = tmp_path / "report"
    text = open(write_report(registry, str(out))).read()
    assert "Learning curve" not in text and "learning_curve.png" not in text
    assert not any(p.name.startswith("learning_curve.") for p in out.iterdir())

    _dataset(store, "corrected-b", 30)
    for j, model in enumerate(NOISE):
        _register(registry, store, "corrected-b", model, f"2024-01-02T00:00:0{j}Z", seed=1)
    text = open(write_report(registry, str(out))).read()
    section = _section(text, "Learning curve")
    (table,) = _md_tables(section)
    assert table[0] == ["model", "10 train segments (corrected-a)",
                        "30 train segments (corrected-b)"]  # fmt: skip
    assert [r[0] for r in table[1:]] == ["persist", "nn", "lstm_12"]
    assert "(learning_curve.png)" in text
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "learning_curve.pdf").exists()
    rows = list(csv.DictReader(open(out / "learning_curve.csv")))
    assert {(r["dataset"], r["train segments"], r["model"]) for r in rows} == {
        (d, n, m) for d, n in (("corrected-a", "10"), ("corrected-b", "30")) for m in NOISE
    }
    for r in rows:
        assert float(r["MAE x low"]) <= float(r["MAE x"]) <= float(r["MAE x high"])
        assert r["test segments"] == str(SEGMENTS)
    nn_b = next(r for r in rows if r["model"] == "nn" and r["dataset"] == "corrected-b")
    assert nn_b["version"] == registry.latest("nn").version == "v0002"
    assert float(nn_b["MAE x"]) == round(registry.latest("nn").metrics()["mae_x"], 4)


def test_the_learning_curve_takes_each_models_newest_version_per_dataset(tmp_path):
    registry, store = _world(tmp_path, {"corrected-a": 10, "corrected-b": 30})
    newer = _register(registry, store, "corrected-a", "nn", "2024-01-03T00:00:00Z", seed=7)
    _dataset(store, "corrected-c", 100)
    ev = _evaluation("lstm_12", "corrected-c", NOISE["lstm_12"], 2)
    with registry.draft("lstm_12") as d:  # another recipe: not on this recipe's curve
        ev.save(d.path)
        registry.commit(d, {"dataset_id": "corrected-c", "store": store, "recipe": "paper",
                            "dataset_dir": "datasets/corrected-c", "recipe_id": "p" * 16,
                            "created_at": "2024-01-01T00:00:00Z"})  # fmt: skip
    out = tmp_path / "report"
    write_report(registry, str(out), dataset_id="corrected-a")
    rows = list(csv.DictReader(open(out / "learning_curve.csv")))
    assert {r["dataset"] for r in rows} == {"corrected-a", "corrected-b"}
    (nn_a,) = [r for r in rows if r["model"] == "nn" and r["dataset"] == "corrected-a"]
    assert nn_a["version"] == newer


def test_an_earlier_reports_learning_curve_does_not_outlive_its_datasets(tmp_path):
    two, _ = _world(tmp_path / "two", {"corrected-a": 10, "corrected-b": 30})
    one, _ = _world(tmp_path / "one", {"corrected-a": 10})
    out = tmp_path / "report"
    write_report(two, str(out))
    assert (out / "learning_curve.csv").exists()
    text = open(write_report(one, str(out))).read()
    assert "learning_curve" not in text
    assert not any(p.name.startswith("learning_curve.") for p in out.iterdir())


def test_a_dataset_without_its_manifest_is_named_not_drawn(tmp_path):
    registry, store = _world(tmp_path, {"corrected-a": 10, "corrected-b": 30})
    os.remove(os.path.join(store, "datasets", "corrected-a", "manifest.json"))
    out = tmp_path / "report"
    text = open(write_report(registry, str(out))).read()
    section = _section(text, "Learning curve")
    assert "Not drawn" in section and "corrected-a" in section and "|" not in section
    assert not (out / "learning_curve.png").exists()
