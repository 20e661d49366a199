"""The retraining cycle (retraining/cycle.py) on a tiny synthetic world, with the real ETL,
dataset builder, trainers, registry, store and a real ``drivecast serve`` app on uvicorn: the
first champion (the server switches to it), a new tar judged on the frozen benchmark, a slice
bound that blocks, a better challenger promoted (the server switches under load), nothing new,
a one-epoch challenger rejected, a rebase; the server answers every request meanwhile.

On these 40-frame worlds the quick models lose to the trivial baselines (persist's benchmark
MAE is about a seventh of lightgbm's, zero's about two thirds), which gives honest better and
worse challengers.
"""

from __future__ import annotations

import os
import threading
import time

import httpx
import pytest
from cycle_world import cycle_config, new_tar
from serving_server import running
from serving_windows import store_instances, table_windows

from drivecast.cli import main
from retraining.config import GateConfig
from retraining.cycle import run_cycle
from retraining.runs import read_runs
from serving.settings import Settings
from training.registry import Registry

pytestmark = pytest.mark.slow


def _versions(models: str) -> dict[str, list[str]]:
    reg = Registry(models)
    return {n: [e.version for e in reg.versions(n)] for n in reg.names()}


def _served(h: httpx.Client) -> tuple[int, str]:
    r = h.get("/v1/models/champion")
    return r.status_code, f"{r.json()['name']}:{r.json()['version']}" if r.is_success else ""


@pytest.fixture(scope="module")
def history(tmp_path_factory):
    """The cycles of one registry, in order, with what each left behind and what a server
    following the champion alias answered."""
    root = tmp_path_factory.mktemp("cycle")
    store, models = str(root / "store"), str(root / "models")
    reg = Registry(models)
    out: dict = {"root": root, "registry": reg}
    new_tar(root, 1)
    settings = Settings(store=store, models_dir=models, models=("champion",),
                        reload_interval_s=0.05)  # fmt: skip
    with running(settings) as url, httpx.Client(base_url=url, timeout=30) as h:
        out["served_before"] = _served(h)
        out["first"] = run_cycle(cycle_config(root, challengers=["lightgbm", "zero"]))
        out["first_benchmark"], out["first_alias"] = reg.benchmark_record(), reg.alias()
        end = time.monotonic() + 30
        while _served(h) != (200, out["first"].champion_after) and time.monotonic() < end:
            time.sleep(0.05)
        out["served_after"] = _served(h)
        entry = reg.resolve("lightgbm:v0001")  # the recipe's inputs, as every model here
        instance = store_instances(store, table_windows(store, entry).take([-1]), entry)[0]
        answers: list = []
        stop = threading.Event()

        def load() -> None:
            with httpx.Client(base_url=url, timeout=30) as c:
                while not stop.is_set():
                    try:
                        r = c.post("/v1/models/champion:predict", json={"instances": [instance]})
                        answers.append((r.status_code, r.json().get("model")))
                    except httpx.HTTPError as exc:
                        answers.append((0, repr(exc)))
                    time.sleep(0.02)

        loader = threading.Thread(target=load)
        loader.start()
        try:
            new_tar(root, 2)  # a new tar arrives
            strict = GateConfig(slice_bound_mps2=-1.0, min_slice_windows=1)
            out["strict"] = run_cycle(
                cycle_config(root, challengers=["persist", "lightgbm"], gate=strict)
            )
            out["better"] = run_cycle(cycle_config(root, challengers=["persist"], force=True))
            before = _versions(models)
            datasets = set(os.listdir(root / "store" / "datasets"))
            out["nothing"] = run_cycle(cycle_config(root, challengers=["persist"]))
            out["nothing_trained"] = _versions(models) == before
            out["nothing_built"] = set(os.listdir(root / "store" / "datasets")) == datasets
            worse = cycle_config(root, challengers=["lstm_12"], force=True,
                                 training={"quick": True, "threads": 1, "epochs": 1})  # fmt: skip
            out["worse"] = run_cycle(worse)
            out["rebase"] = run_cycle(
                cycle_config(root, challengers=["zero"], force=True, rebase_benchmark=True)
            )
        finally:
            stop.set()
            loader.join()
        out["answers"] = answers
    return out


def test_the_first_cycle_promotes_the_first_champion_and_the_server_follows(history):
    run = history["first"]
    assert (run.status, run.decision, run.champion_before) == ("ok", "promoted", "")
    assert run.segments_added == 6 and run.frames_added == 240
    champion = history["first_alias"]
    assert champion is not None and run.champion_after == champion.ref
    # The lower of the two benchmark MAEs won, and each challenger's verdict is recorded.
    maes = {c["ref"]: c["mae"]["value"] for c in run.metrics["challengers"]}
    assert set(maes) == {"lightgbm:v0001", "zero:v0001"}
    assert champion.ref == min(maes, key=maes.get)
    assert "no champion yet" in run.reason
    bench = history["first_benchmark"]
    assert bench["made_by"] == run.run_id and len(bench["segments"]) == 3
    # The running server had no champion, and answers with the promoted version.
    assert history["served_before"][0] == 503
    assert history["served_after"] == (200, champion.ref)


def test_the_server_switched_under_load_without_a_failed_request(history):
    answers = history["answers"]
    assert len(answers) > 20
    assert [a for a in answers if a[0] != 200] == []
    seen = [f"{a[1]['name']}:{a[1]['version']}" for a in answers]
    first, then = history["first"].champion_after, history["better"].champion_after
    assert set(seen) == {first, then} and seen[0] == first and seen[-1] == then
    assert seen.index(then) > 0 and first not in seen[seen.index(then) :]


def test_a_new_tar_is_judged_on_the_frozen_benchmark_and_a_slice_bound_blocks(history):
    first, run = history["first"], history["strict"]
    assert run.status == "ok" and run.segments_added == 6
    assert run.dataset_id and run.dataset_id != first.dataset_id
    b = run.metrics["benchmark"]
    assert b["segments"] == history["first_benchmark"]["segments"] and not b["made_now"]
    new = run.metrics["new_test_segments"]
    assert len(new) == 3 and not set(new) & set(b["segments"])
    assert run.metrics["challengers"][0]["new_segments"]["windows"] > 0  # reported apart
    # persist is better overall beyond noise, but no slice improves by the 1 m/s^2 demanded.
    verdict = run.metrics["challengers"][0]
    assert verdict["difference"]["high"] < 0
    assert run.decision == "rejected" and run.champion_after == first.champion_after
    assert "lower, its 95 % interval below zero" in run.reason
    assert "slice time_of_day=" in run.reason and "worse than the champion" in run.reason
    for c in run.metrics["challengers"]:  # each challenger's slices are judged and recorded
        assert any(r.startswith("slice ") for r in c["reasons"]), c["reasons"]


def test_a_better_challenger_is_promoted(history):
    run, reg = history["better"], history["registry"]
    assert (run.status, run.decision) == ("ok", "promoted")
    assert run.champion_before == history["first"].champion_after
    assert run.champion_after == "persist:v0001" == reg.alias().ref
    assert run.best_mae_mps2 < run.champion_mae_mps2
    assert "lower, its 95 % interval below zero" in run.reason
    assert "promoted persist:v0001" in run.reason


def test_nothing_new_skips_in_seconds_training_nothing(history):
    run = history["nothing"]
    assert (run.status, run.decision) == ("skipped", "skipped")
    assert run.reason == "nothing new: champion persist:v0001 stays"
    assert set(run.steps) == {"etl", "check"} and run.segments_added == 0
    assert history["nothing_trained"] and history["nothing_built"]


def test_a_one_epoch_challenger_is_rejected_with_its_reason(history):
    run, reg = history["worse"], history["registry"]
    assert (run.status, run.decision, run.champion_after) == ("ok", "rejected", "persist:v0001")
    (verdict,) = run.metrics["challengers"]
    assert verdict["ref"].startswith("lstm_12:") and not verdict["passed"]
    assert verdict["difference"]["low"] > 0
    assert "higher (worse)" in run.reason and "champion persist:v0001 stays" in run.reason
    assert reg.alias().ref == "persist:v0001"


def test_rebase_benchmark_takes_every_test_segment_and_keeps_the_old(history):
    run, reg = history["rebase"], history["registry"]
    rec = reg.benchmark_record()
    assert len(rec["segments"]) == 6 and rec["made_by"] == run.run_id
    assert rec["history"][0]["segments"] == history["first_benchmark"]["segments"]
    assert run.metrics["new_test_segments"] == []


def test_runs_table_models_list_and_runs_list(history, capsys):
    root = history["root"]
    runs = read_runs(str(root / "store"))
    order = ["first", "strict", "better", "nothing", "worse", "rebase"]
    assert [r.run_id for r in runs] == [history[k].run_id for k in order]
    assert all(r.trigger == "manual" and r.ended_at and r.error == "" for r in runs)
    assert [r.decision for r in runs] == ["promoted", "rejected", "promoted", "skipped",
                                          "rejected", "rejected"]  # fmt: skip
    store, models = str(root / "store"), str(root / "models")
    assert main(["sql", "--store", store, "SELECT decision, status FROM runs ORDER BY run_id"]) == 0
    assert "promoted" in capsys.readouterr().out
    assert main(["runs", "list", "--store", store]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert len(listing) == 7 and history["better"].run_id in listing[3]
    assert main(["models", "list", "--models", models]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    marked = [(r[0], r[1]) for r in rows if r[-1] == "champion"]
    assert marked == [("persist", "v0001")]
