"""A user's mistake on a training verb is one line on stderr and exit 2, never a traceback."""

import pytest

from drivecast.cli import main


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refusals
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--store", "{missing}"],
        ["evaluate", "--store", "{missing}"],
        ["report", "--store", "{missing}"],
        ["dataset", "build", "--store", "{missing}"],
    ],
)
def test_a_missing_store_names_the_path_and_how_to_create_it(argv, tmp_path, capsys):
    missing = str(tmp_path / "no-store")
    code, out, err = run([a.format(missing=missing) for a in argv], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and f"no store at {missing}" in err and "drivecast etl" in err


def test_an_empty_store_is_one_line(tmp_path, capsys):
    (tmp_path / "store").mkdir()
    code, _, err = run(["train", "--store", str(tmp_path / "store")], capsys)
    assert code == 2 and err.count("\n") == 1 and "holds no frames" in err


def test_report_without_models_says_run_train(tmp_path, capsys):
    models = str(tmp_path / "models")
    code, _, err = run(["report", "--models-dir", models, "--out", str(tmp_path / "r")], capsys)
    assert code == 2
    assert err.strip() == f"drivecast report: no models in {models}: run drivecast train"


@pytest.mark.parametrize("epochs", ["0", "-1", "x"])
def test_train_refuses_epochs_below_one(epochs, tmp_path, capsys):
    code, _, err = run(["train", "--store", str(tmp_path), "--epochs", epochs], capsys)
    assert code == 2 and "--epochs" in err and "Traceback" not in err


def test_config_file_unknown_key_and_bad_value(tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "x.parquet").write_bytes(b"")  # the store check only looks
    cfg = tmp_path / "train.yaml"
    cfg.write_text(f"store: {tmp_path}\nepoch: 3\n")
    code, _, err = run(["train", "--config", str(cfg)], capsys)
    assert code == 2 and "epoch: Extra inputs are not permitted" in err
    cfg.write_text(f"store: {tmp_path}\nepochs: 0\n")
    code, _, err = run(["train", "--config", str(cfg)], capsys)
    assert code == 2 and "epochs: Input should be greater than or equal to 1" in err
    cfg.write_text("- a list\n")
    code, _, err = run(["train", "--config", str(cfg)], capsys)
    assert code == 2 and "mapping" in err
    code, _, err = run(["train", "--config", str(tmp_path / "nope.yaml")], capsys)
    assert code == 2 and "nope.yaml" in err and err.count("\n") == 1
    code, _, err = run(["train", "--store", str(tmp_path), "--model", "lstm_13"], capsys)
    assert code == 2 and "unknown model 'lstm_13'" in err


def test_help_shows_the_registries_choices_and_defaults(capsys):
    code, out, _ = run(["train", "--help"], capsys)
    assert code == 0
    flat = " ".join(out.split())
    assert "{corrected,paper,womd}" in flat and "default: corrected" in flat
    assert "{resnet152,resnet18,resnet50}" in flat and "persist, zero, idm" in flat
    assert "--seed SEED seed of --weights random, as for drivecast etl" in flat
    assert "--resnet" not in flat


def test_config_values_and_flags(tmp_path):
    from drivecast.config import load_config
    from training.config import TrainingConfig

    cfg = tmp_path / "t.yaml"
    cfg.write_text("recipe: paper\nmodels: [persist, lstm_12]\nquick: true\n")
    c = load_config(TrainingConfig, str(cfg), {"quick": None, "train_seed": 3})
    assert (c.recipe, c.model_names, c.quick, c.train_seed) == ("paper", ("persist", "lstm_12"),
                                                                True, 3)  # fmt: skip
    assert TrainingConfig().model_names[:2] == ("persist", "zero")
    assert not TrainingConfig().embedding_given and TrainingConfig(seed=1).embedding_given


def test_a_bad_flag_value_names_the_flag_in_plain_words(tmp_path, capsys):
    """`--model nosuch` said "models: Value error, unknown model ..." (pydantic's field and
    prefix); the user typed --model. A key of a --config file keeps the file's key name."""
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "x.parquet").write_bytes(b"")  # the store check only looks
    code, _, err = run(["train", "--store", str(tmp_path), "--model", "nosuch"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("drivecast train: --model: unknown model 'nosuch'; one of all, persist")
    assert "Value error" not in err
    cfg = tmp_path / "t.yaml"
    cfg.write_text("models: [nosuch]\n")
    code, _, err = run(["train", "--store", str(tmp_path), "--config", str(cfg)], capsys)
    assert code == 2 and err.startswith("drivecast train: models: unknown model 'nosuch'")


# The training and retraining verbs share one dispatcher (training/cli.py: dispatch).


@pytest.mark.parametrize("verb", ["train", "retrain", "schedule"])
def test_a_missing_config_file_is_named_once(verb, tmp_path, capsys):
    """`train --config nope.yaml` said "--config nope.yaml: --config nope.yaml: cannot read it"
    (its own prefix on ConfigError's, which names the file already)."""
    missing = tmp_path / "nope.yaml"
    code, out, err = run([verb, "--config", str(missing)], capsys)
    assert code == 2 and out == ""
    assert (
        err == f"drivecast {verb}: --config {missing}: cannot read it (No such file or directory)\n"
    )


@pytest.mark.parametrize("verb", ["train", "retrain"])
def test_a_bad_value_in_a_config_file_is_one_line_naming_the_field(verb, tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "x.parquet").write_bytes(b"")  # the store check only looks
    cfg = tmp_path / "c.yaml"
    key = "epochs: 0" if verb == "train" else "training:\n  epochs: 0"
    cfg.write_text(f"store: {tmp_path}\n{key}\n")
    code, _, err = run([verb, "--config", str(cfg)], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"drivecast {verb}: ")
    assert "epochs: Input should be greater than or equal to 1" in err
    assert "Value error" not in err and "Traceback" not in err


def test_a_user_error_with_debug_shows_the_traceback(tmp_path):
    from drivecast.errors import UsageError

    with pytest.raises(UsageError, match="no run matches"):
        main(["--debug", "runs", "show", "nosuch", "--store", str(tmp_path)])


def test_runs_show_of_no_run_is_one_line(tmp_path, capsys):
    code, _, err = run(["runs", "show", "nosuch", "--store", str(tmp_path)], capsys)
    assert code == 2 and err == f"drivecast runs: no run matches 'nosuch' in {tmp_path}\n"


def test_train_names_models_as_every_verb_does(tmp_path, capsys):
    """``--model champion`` is the champion's model (it was "unknown model 'champion'"); a
    version is refused in plain words, since training makes a new one."""
    from drivecast.cli import build_parser
    from training import cli
    from training.registry import Registry

    models = str(tmp_path / "models")
    reg = Registry(models)
    with reg.draft("lstm_12") as d:
        reg.commit(d, {"dataset_id": "d1"})
    reg.promote("lstm_12")
    args = build_parser("train").parse_args(
        ["train", "--models", models, "--model", "champion,persist"]
    )
    assert cli.config_from_args(args).model == ["lstm_12", "persist"]
    for model, message in (("lstm_12:3", "--model: 'lstm_12:3': training makes a new version"),
                           ("lstm_12:", "--model: 'lstm_12:' is not NAME, NAME:VERSION or "
                            "champion: no version after ':'")):  # fmt: skip
        code, _, err = run(["train", "--store", str(tmp_path), "--models", models, "--model",
                            model], capsys)  # fmt: skip
        assert code == 2 and err.count("\n") == 1 and message in err, err
    empty = str(tmp_path / "none")
    code, _, err = run(["train", "--store", str(tmp_path), "--models", empty, "--model",
                        "champion"], capsys)  # fmt: skip
    assert code == 2 and err.count("\n") == 1 and f"no champion in {empty}" in err


def test_report_on_a_dataset_that_does_not_exist_says_so(tmp_path, capsys):
    """Issue 20: ``report --dataset nosuch`` suggested ``drivecast evaluate --dataset nosuch``
    instead of saying that no such dataset exists."""
    from training.registry import Registry

    reg = Registry(str(tmp_path / "models"))
    with reg.draft("lstm_12") as d:
        open(d.checkpoint, "wb").close()
        reg.commit(d, {"dataset_id": "corrected-abc", "options": {}})
    code, _, err = run(["report", "--models", reg.root, "--dataset", "nosuch",
                        "--out", str(tmp_path / "r")], capsys)  # fmt: skip
    assert code == 2 and err.count("\n") == 1
    assert (
        "no dataset 'nosuch'" in err and "corrected-abc" in err and "drivecast evaluate" not in err
    )
    # The models' own dataset exists: evaluating on it is the way to a report.
    code, _, err = run(["report", "--models", reg.root, "--dataset", "corrected-abc",
                        "--out", str(tmp_path / "r")], capsys)  # fmt: skip
    assert code == 2 and "run drivecast evaluate --dataset corrected-abc" in err
