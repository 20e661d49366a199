"""One dispatcher for the training and retraining verbs: the same one-line errors, exit 2."""

from __future__ import annotations

import pytest

from drivecast.cli import main


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refusals
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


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
    from training.cli import UserError

    with pytest.raises(UserError, match="no run matches"):
        main(["--debug", "runs", "show", "nosuch", "--store", str(tmp_path)])


def test_runs_show_of_no_run_is_one_line(tmp_path, capsys):
    code, _, err = run(["runs", "show", "nosuch", "--store", str(tmp_path)], capsys)
    assert code == 2 and err == f"drivecast runs: no run matches 'nosuch' in {tmp_path}\n"
