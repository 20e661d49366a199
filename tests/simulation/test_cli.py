"""``drivecast simulate`` end to end on the small world: the table, the rollouts table through
SQL, the outputs; and each bad input is one line and exit 2."""

from __future__ import annotations

import json

import pytest

from drivecast.cli import main
from feature_store import catalog, schema
from tests.simulation.conftest import MIN_EVENT_S

pytestmark = pytest.mark.slow
MODELS = ("idm", "zero", "persist", "lstm_12")


def _argv(store, models, out, *more):
    return ["simulate", "--store", store, "--models", models, "--out", str(out),
            "--min-event-s", str(MIN_EVENT_S), *more]  # fmt: skip


def _results(out):
    """The one results folder under ``out`` (``--out``'s folder of the replay's dataset) and
    its summary."""
    (path,) = out.glob("*/summary.json")
    summary = json.loads(path.read_text())
    assert path.parent.name == summary["dataset_id"]
    return path.parent, summary


def test_simulate_prints_the_table_and_writes_the_rollouts(sim_store, sim_models, tmp_path,
                                                           capsys):  # fmt: skip
    argv = _argv(sim_store, sim_models, tmp_path)
    for m in MODELS:
        argv += ["--model", m]
    assert main(argv) == 0
    out = capsys.readouterr().out
    print(out)  # the replay table, for the report
    first = out.splitlines()[0]
    assert " events, " in first and "test segments of dataset" in first
    folder, summary = _results(tmp_path)
    assert set(summary["models"]) == {f"{m}:v0001" for m in MODELS}
    assert summary["command"].startswith("drivecast simulate --store ")
    assert summary["table"] == (folder / "table.md").read_text().split("\n\n")[0].splitlines()
    assert set(summary["figures"]) == {"gap.png", "spacing_error.png", "ttc.png"}
    n = summary["events"]
    assert n >= 3 and all(s["events"] == n for s in summary["models"].values())
    assert summary["models"]["idm:v0001"]["collisions"] == 0
    assert "paired differences" in out
    rows = catalog.query(
        sim_store, "SELECT model, count(DISTINCT event) AS events, min(step) AS s0, "
        "max(abs(position_m + gap_m - logged_position_m - logged_gap_m)) AS leader_m "
        "FROM rollouts GROUP BY model ORDER BY model",
    ).to_pylist()  # fmt: skip
    assert [r["model"] for r in rows] == sorted(MODELS)
    assert all(r["events"] == n and r["s0"] == 0 and r["leader_m"] < 1e-9 for r in rows)
    cols = catalog.query(sim_store, "SELECT * FROM rollouts LIMIT 1").column_names
    assert sorted(cols) == sorted(schema.ROLLOUTS.names)
    for name in ("gap.png", "spacing_error.png", "ttc.png"):
        assert (folder / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    events_csv = (folder / "events.csv").read_text().splitlines()
    assert len(events_csv) == 1 + n * len(MODELS)


@pytest.mark.parametrize(
    ("model", "more", "message"),
    [
        ("no_such_model", [], "no_such_model"),
        ("nn", [], "cannot be served online: its recipe 'paper'"),  # nn: the paper recipe's
        ("cnn", [], "reads camera inputs"),
        ("idm", ["--min-event-s", "1000"], "no events in"),
        ("idm", ["--dataset", "corrected-0000000000000000"], "dataset not found"),
        ("idm", ["--min-event-s", "0"], "--min-event-s must be above 0"),
    ],
)
def test_a_bad_input_is_one_line_and_exit_2(sim_store, sim_models, tmp_path, capsys, model,
                                            more, message):  # fmt: skip
    code = main([*_argv(sim_store, sim_models, tmp_path), "--model", model, *more])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("drivecast simulate: ") and err.count("\n") == 1, err
    assert message in err


def test_the_frozen_benchmark_gives_the_segments_when_there_is_one(sim_store, sim_models,
                                                                   tmp_path, capsys):  # fmt: skip
    import shutil

    from training.registry import Registry

    models = str(tmp_path / "models")
    shutil.copytree(sim_models, models)
    assert main([*_argv(sim_store, models, tmp_path / "a"), "--model", "idm", "--no-store"]) == 0
    _, every = _results(tmp_path / "a")
    one = every["segments"][-1]
    Registry(models).set_benchmark({"recipe": "corrected", "recipe_id": "r", "segments": [one],
                                    "made_at": "", "made_by": "test", "dataset_id": "bench-1",
                                    "history": []})  # fmt: skip
    capsys.readouterr()
    assert main([*_argv(sim_store, models, tmp_path / "b"), "--model", "idm", "--no-store"]) == 0
    assert "of the frozen benchmark" in capsys.readouterr().out.splitlines()[0]
    _, summary = _results(tmp_path / "b")
    assert summary["segments"] == [one] and summary["dataset_id"] == "bench-1"


def test_the_segment_page_overlays_the_rollouts_on_the_log(sim_store, sim_models, tmp_path,
                                                           capsys):  # fmt: skip
    """The browser's segment page carries each rollout of the segment (the rollouts table's
    simulated and logged speed and gap), and draws them (#rollouts)."""
    import re

    import httpx

    from serving.app import create_app
    from serving.settings import Settings
    from tests.helpers.serving_server import serving

    assert main([*_argv(sim_store, sim_models, tmp_path), "--model", "idm"]) == 0
    capsys.readouterr()
    want = catalog.query(
        sim_store, "SELECT segment, event, list(gap_m ORDER BY step) AS gap, "
        "list(logged_speed_mps ORDER BY step) AS logged FROM rollouts WHERE model = 'idm' "
        "GROUP BY ALL ORDER BY event",
    ).to_pylist()  # fmt: skip
    seg = want[0]["segment"]
    app = create_app(Settings(store=sim_store, models_dir=sim_models,
                              cache_dir=str(tmp_path / "cache")))  # fmt: skip
    with serving(app) as url:
        html = httpx.get(f"{url}/segments/{seg}", timeout=120).text
    m = re.search(r'<script id="segment-data" type="application/json">(.*?)</script>', html, re.S)
    data = json.loads(m.group(1))
    mine = [r for r in data["rollouts"] if r["model"] == "idm:v0001"]
    expected = [w for w in want if w["segment"] == seg]
    assert [r["event"] for r in mine] == [w["event"] for w in expected]
    for r, w in zip(mine, expected, strict=True):
        assert r["gap_m"] == pytest.approx(w["gap"]) and r["logged_speed_mps"] == w["logged"]
        assert r["frame_index"] == sorted(r["frame_index"])
    assert 'id="rollouts"' in html and "Closed-loop rollouts" in html


def _platoon_argv(store, models, out, *more):
    return ["simulate", "--store", store, "--models", models, "--out", str(out), *more]


def test_simulate_platoon_prints_the_tables_writes_the_outputs_and_not_the_store(
    sim_store, sim_models, tmp_path, capsys, monkeypatch
):
    """``--platoon 3``: zero keeps its speed and collides under the brake (a finding, exit 0);
    a model returning NaN behind a braking car fails that platoon only; nothing is written
    into the store."""
    from pathlib import Path

    import numpy as np

    from serving.predictor import Predictor

    before = sorted((p, p.stat().st_mtime_ns) for p in Path(sim_store).rglob("*"))
    forward = Predictor.forward

    def nan_behind_a_brake(self, x_raw, emb=None, img=None, steps=None):  # persist: NaN at
        out = forward(self, x_raw, emb, img, steps)  # -3 m/s^2 ahead
        if self.name == "persist":
            lead = x_raw[:, -1, list(self.inputs).index("front_accel_long_mps2")]
            out[lead < -3] = np.nan
        return out

    monkeypatch.setattr(Predictor, "forward", nan_behind_a_brake)
    argv = _platoon_argv(sim_store, sim_models, tmp_path, "--platoon", "3", "--perturbation",
                         "brake", "--perturbation", "sine")  # fmt: skip
    for m in ("zero", "persist", "idm", "lstm_12"):
        argv += ["--model", m]
    assert main(argv) == 0
    out = capsys.readouterr().out
    print(out)  # the platoon tables, for the report
    assert "zero:v0001, brake: string stable: no: 3 of 3 followers collided" in out
    assert "| model | perturbation |" in out
    res = tmp_path / "platoons"  # --out (--simulations)'s platoons folder
    doc = json.loads((res / "platoon.json").read_text())
    assert doc["settings"]["followers"] == 3
    assert doc["settings"]["perturbations"] == ["brake", "sine"]
    zero = doc["models"]["zero:v0001"]
    assert zero["warmup"]["settled"] and zero["warmup"]["gap_m"] == 30.0
    brake = zero["perturbations"]["brake"]
    assert brake["collisions"] == 3 and brake["string_stable"] is False and not brake["failed"]
    assert [v["peak_deviation_mps"] for v in brake["vehicles"]] == [15.0, 0.0, 0.0, 0.0]
    assert all(v["collided"] and v["min_gap_m"] <= 0 for v in brake["vehicles"][1:])
    persist = doc["models"]["persist:v0001"]["perturbations"]
    assert persist["brake"]["failed"] and persist["brake"]["string_stable"] is False
    assert not persist["sine"]["failed"]
    assert set(doc["models"]) == {f"{m}:v0001" for m in ("zero", "persist", "idm", "lstm_12")}
    for label, model in doc["models"].items():
        for name, row in model["perturbations"].items():
            if "figure" in row:
                png = res / row["figure"]
                assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
                assert png.name == f"timespace_{label.replace(':', '-')}_{name}.png"
    assert (res / "platoon.md").read_text().count("| model | perturbation |") == 1
    after = sorted((p, p.stat().st_mtime_ns) for p in Path(sim_store).rglob("*"))
    assert after == before


@pytest.mark.parametrize(
    ("model", "message"),
    [
        ("no_such_model", "no_such_model"),
        ("nn", "cannot be served online: its recipe 'paper'"),
        ("cnn", "reads camera inputs"),
    ],
)
def test_a_bad_platoon_model_is_one_line_and_exit_2(sim_store, sim_models, tmp_path, capsys,
                                                    model, message):  # fmt: skip
    argv = _platoon_argv(sim_store, sim_models, tmp_path, "--platoon", "--model", model)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("drivecast simulate: ") and err.count("\n") == 1, err
    assert message in err
    assert not (tmp_path / "platoon.json").exists()
