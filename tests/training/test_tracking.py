"""MLflow experiment tracking of train, retrain and models promote (training/tracking.py), with
the real mlflow-skinny (the ``[mlflow]`` extra, in ``dev``) on a file store in a tmp folder,
read back through MLflow's own client as a user reads it (``mlflow.search_runs``)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from cycle_world import config_file, new_tar

from drivecast.cli import main
from training.registry import Registry
from training.tracking import ALLOW_FILE_STORE_ENV, URI_ENV, open_tracking

from .conftest import tiny_store  # noqa: F401 (fixture)

pytestmark = pytest.mark.slow

QUICK = ["--quick", "--threads", "1"]


def run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own refusals
        return exc.code


@pytest.fixture
def tracking_env(monkeypatch):
    """No tracking URI set, and the file-store opt-out unset but restored after the test
    (open_tracking sets it for a file URI; setenv records its absence, delenv removes it)."""
    monkeypatch.delenv(URI_ENV, raising=False)
    monkeypatch.setenv(ALLOW_FILE_STORE_ENV, "")
    monkeypatch.delenv(ALLOW_FILE_STORE_ENV)
    return monkeypatch


def mlflow_at(uri: str):
    import mlflow
    from mlflow import MlflowClient

    mlflow.set_tracking_uri(uri)
    return mlflow, MlflowClient(tracking_uri=uri, registry_uri=uri)


def runs_of(mlflow, verb: str):
    df = mlflow.search_runs(experiment_names=["drivecast"])
    return df[df["tags.drivecast.verb"] == verb]


def test_train_is_a_run_with_params_metrics_tags_figures_and_the_same_versions(
    tiny_store, tmp_path, tracking_env, capsys  # noqa: F811
):  # fmt: skip
    uri = (tmp_path / "tracked").as_uri()
    tracking_env.setenv(URI_ENV, uri)  # no --tracking: the variable turns it on
    models, report = str(tmp_path / "models"), tmp_path / "report"
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "lstm_12,persist",
                *QUICK, "--report-dir", str(report)]) == 0  # fmt: skip
    mlflow, client = mlflow_at(uri)
    reg = Registry(models)
    lstm, persist = reg.resolve("lstm_12:v0001"), reg.resolve("persist:v0001")
    meta = lstm.meta()

    trains = runs_of(mlflow, "train")
    parents = trains[trains["tags.mlflow.parentRunId"].isna()]
    children = trains[trains["tags.mlflow.parentRunId"].notna()]
    assert len(parents) == 1 and sorted(children["tags.mlflow.runName"]) == [
        "lstm_12:v0001", "persist:v0001"]  # fmt: skip
    parent = parents.iloc[0]
    assert set(children["tags.mlflow.parentRunId"]) == {parent["run_id"]}
    assert parent["tags.dataset_id"] == meta["dataset_id"]
    assert parent["tags.code_version"] == meta["code_version"]
    assert parent["params.quick"] == "true" and parent["params.model"] == '["lstm_12", "persist"]'
    figures = {a.path for a in client.list_artifacts(parent["run_id"], "report")}
    assert "report/report.md" in figures and "report/mae_by_horizon.png" in figures

    child = children[children["tags.drivecast.model"] == "lstm_12"].iloc[0]
    assert child["tags.dataset_id"] == meta["dataset_id"]
    assert child["tags.code_version"] == meta["code_version"]
    assert child["params.cell"] == "lstm" and child["params.chosen_target_form"] == "absolute"
    m = lstm.metrics()
    (target, *_) = meta["target_names"]
    mae = child[f"metrics.test_mae_{target}"]
    assert mae == pytest.approx(m["mae_x"])
    assert (
        child[f"metrics.test_mae_{target}_low"] <= mae <= child[f"metrics.test_mae_{target}_high"]
    )
    by_h = client.get_metric_history(child["run_id"], f"test_mae_{target}_by_horizon")
    assert [p.step for p in sorted(by_h, key=lambda p: p.step)] == list(
        range(1, meta["future"] + 1))  # fmt: skip
    assert [p.value for p in sorted(by_h, key=lambda p: p.step)] == pytest.approx(
        m["mae_by_step_x"])  # fmt: skip
    for key in ("train_loss", "val_loss"):
        got = sorted(client.get_metric_history(child["run_id"], key), key=lambda p: p.step)
        assert [p.value for p in got] == pytest.approx(meta["history"][key])
    trivial = children[children["tags.drivecast.model"] == "persist"].iloc[0]
    assert client.get_metric_history(trivial["run_id"], "train_loss") == []  # no epochs

    # The same names and numbers as drivecast's registry, each linked to its run.
    for entry, child_id in ((lstm, child["run_id"]), (persist, trivial["run_id"])):
        (v,) = client.search_model_versions(f"name='{entry.name}'")
        assert (str(v.version), v.tags["drivecast.version"], v.run_id) == ("1", "v0001", child_id)
        assert v.source == Path(entry.path).absolute().as_uri()

    # Promoting in drivecast sets the alias in MLflow; a new version keeps the number.
    assert run(["models", "promote", "persist", "--models", models]) == 0
    assert str(client.get_model_version_by_alias("persist", "champion").version) == "1"
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "persist",
                *QUICK]) == 0  # fmt: skip
    assert sorted(str(v.version) for v in client.search_model_versions("name='persist'")) == [
        "1",
        "2",
    ]
    assert str(client.get_model_version_by_alias("persist", "champion").version) == "1"
    assert len(runs_of(mlflow, "train")) == 5  # two train runs, three versions


def test_versions_trained_before_tracking_are_backfilled_so_numbers_agree(
    tiny_store, tmp_path, tracking_env  # noqa: F811
):  # fmt: skip
    models = str(tmp_path / "models")
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "zero"]) == 0
    assert not (tmp_path / "mlruns").exists()  # neither the flag nor the variable: no change
    # --tracking mlflow without the variable: a file store beside the registry.
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "zero",
                "--tracking", "mlflow"]) == 0  # fmt: skip
    mlflow, client = mlflow_at((tmp_path / "mlruns").as_uri())
    versions = {str(v.version): v for v in client.search_model_versions("name='zero'")}
    assert sorted(versions) == ["1", "2"]
    assert versions["1"].tags == {"drivecast.version": "v0001", "drivecast.backfilled": "true"}
    assert versions["2"].tags == {"drivecast.version": "v0002"} and versions["2"].run_id
    tracking_env.setenv(URI_ENV, (tmp_path / "mlruns").as_uri())
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "zero",
                "--tracking", "none"]) == 0  # fmt: skip
    assert len(runs_of(mlflow, "train")) == 2  # the parent and zero:v0002's, no more


def test_retrain_is_a_run_with_its_decision_and_the_champion_alias(tmp_path, tracking_env):
    uri = (tmp_path / "tracked").as_uri()
    new_tar(tmp_path, 1)
    cfg = config_file(tmp_path, challengers=["persist"])
    tracking_env.setenv(URI_ENV, uri)
    assert run(["retrain", "--config", str(cfg)]) == 0
    from retraining.runs import read_runs

    (*_, row) = read_runs(str(tmp_path / "store"))
    mlflow, client = mlflow_at(uri)
    retrains = runs_of(mlflow, "retrain")
    parent = retrains[retrains["tags.mlflow.parentRunId"].isna()].iloc[0]
    assert parent["tags.drivecast.run_id"] == row.run_id == parent["tags.mlflow.runName"]
    assert parent["tags.drivecast.decision"] == "promoted" and parent["tags.dataset_id"]
    assert parent["metrics.best_mae_mps2"] == pytest.approx(row.best_mae_mps2)
    children = retrains[retrains["tags.mlflow.parentRunId"].notna()]
    assert list(children["tags.mlflow.runName"]) == ["persist:v0001"]
    assert str(client.get_model_version_by_alias("persist", "champion").version) == "1"


@pytest.mark.parametrize(
    "verb, argv",
    [
        ("train", ["train", "--store", "{store}", "--models", "{tmp}/models"]),
        (
            "retrain",
            [
                "retrain",
                "--input",
                "{tmp}/x.tar",
                "--store",
                "{tmp}/store",
                "--models",
                "{tmp}/models",
            ],
        ),  # fmt: skip
        ("models", ["models", "promote", "persist", "--models", "{tmp}/models"]),
    ],
)
def test_tracking_mlflow_without_the_extra_is_one_line_and_exit_2(
    verb, argv, tiny_store, tmp_path, tracking_env, capsys  # noqa: F811
):  # fmt: skip
    """MLflow hidden as if not installed (``import mlflow`` fails): nothing trained, no
    traceback."""
    (tmp_path / "x.tar").write_bytes(b"")
    tracking_env.setitem(sys.modules, "mlflow", None)
    argv = [a.format(store=tiny_store, tmp=tmp_path) for a in argv] + ["--tracking", "mlflow"]
    assert run(argv) == 2
    err = capsys.readouterr().err
    assert err == (f"drivecast {verb}: tracking mlflow needs the mlflow extra: "
                   "pip install 'drivecast[mlflow]'\n")  # fmt: skip
    assert not (tmp_path / "models").exists() and not (tmp_path / "store").exists()


def test_the_variable_alone_without_the_extra_is_a_warning_and_no_tracking(
    tmp_path, tracking_env, caplog
):
    tracking_env.setitem(sys.modules, "mlflow", None)
    tracking_env.setenv(URI_ENV, (tmp_path / "mlruns").as_uri())
    assert open_tracking(None, str(tmp_path / "models")) is None
    assert "MLFLOW_TRACKING_URI is set but MLflow is not installed" in caplog.text
    with pytest.raises(Exception, match="needs the mlflow extra"):
        open_tracking("mlflow", str(tmp_path / "models"))


def test_mlflow_failing_after_training_is_exit_1_naming_what_is_registered(
    tiny_store, tmp_path, tracking_env, capsys  # noqa: F811
):  # fmt: skip
    from mlflow import MlflowClient

    def down(*args, **kwargs):
        raise ConnectionError("the tracking server went away")

    tracking_env.setenv(URI_ENV, (tmp_path / "mlruns").as_uri())
    tracking_env.setattr(MlflowClient, "create_run", down)
    models = str(tmp_path / "models")
    assert run(["train", "--store", tiny_store, "--models", models, "--model", "persist"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("drivecast train: MLflow tracking at "), err
    assert "the tracking server went away" in err and "registered: persist:v0001" in err
    assert Registry(models).resolve("persist").version == "v0001"


def test_a_cycle_reuses_a_version_trained_without_tracking():
    """Whether MLflow tracked a run is no property of the model it trained."""
    from retraining.cycle import _same_options

    options = {"store": "/s", "quick": True, "tracking": None}
    meta = {"store": "/s", "options": {"store": "/s", "quick": True}}  # before the key existed
    assert _same_options(meta, options | {"tracking": "mlflow"})
    assert not _same_options(meta, options | {"quick": False})


def test_a_registry_on_object_storage_needs_a_tracking_uri(monkeypatch, tmp_path):
    """The default file store sits beside a local registry; beside s3://... it would be a local
    folder named 's3:'. Without MLFLOW_TRACKING_URI that is one line (UsageError), nothing
    written."""
    from drivecast.errors import UsageError

    monkeypatch.delenv(URI_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError, match="needs MLFLOW_TRACKING_URI"):
        open_tracking("mlflow", "s3://drivecast/models")
    assert list(tmp_path.iterdir()) == []
