"""``drivecast simulate --platoon``'s flags: each mistake is one line and exit 2, before any
model or store is read (no registry needed)."""

from __future__ import annotations

import pytest

from drivecast.cli import main


@pytest.mark.parametrize(
    ("more", "message"),
    [
        (["--platoon", "0"], "--platoon: must be a whole number, at least 1, not '0'"),
        (["--platoon", "-3"], "--platoon: must be a whole number, at least 1, not '-3'"),
        (["--platoon", "eight"], "--platoon: must be a whole number, at least 1"),
        (["--perturbation", "dip"], "--perturbation is the platoon's leader: give --platoon"),
        (["--platoon", "--perturbation", "wobble"], "--perturbation: invalid choice: 'wobble'"),
    ],
)
def test_a_bad_platoon_flag_is_one_line_and_exit_2(tmp_path, capsys, more, message):
    argv = ["simulate", "--models", str(tmp_path / "none"), "--store", str(tmp_path / "none"),
            "--out", str(tmp_path / "out"), "--model", "idm", *more]  # fmt: skip
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("drivecast simulate: ") and err.count("\n") == 1, err
    assert message in err
    assert not (tmp_path / "out").exists()
