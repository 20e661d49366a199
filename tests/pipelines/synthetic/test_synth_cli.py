"""Tests of ``drivecast synth`` (pipelines/synthetic/cli.py)."""

from __future__ import annotations

import tarfile
from pathlib import Path

import pytest

from drivecast.cli import main
from pipelines.synthetic.writer import read_truth
from pipelines.waymo.protos import drivecast_waymo_pb2 as wpb
from pipelines.waymo.tfrecord import iter_records


def test_synth_writes_what_it_says(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "world"
    rc = main(
        [
            "synth",
            "--out",
            str(out),
            "--tars",
            "1",
            "--segments-per-tar",
            "2",
            "--frames",
            "2",
            "--seed",
            "3",
            "--image-width",
            "64",
            "--cameras",
            "FRONT",
        ]
    )
    assert rc == 0
    captured = capsys.readouterr()
    progress = [line for line in captured.err.splitlines() if line.startswith("synth: segment")]
    assert len(progress) == 4 and progress[-1].startswith("synth: segment 4/4")
    last = captured.out.strip().splitlines()[-1]
    assert last.startswith("wrote 2 tars (1 training, 1 validation), 4 segments of 2 frames")
    assert sorted(p.name for p in out.iterdir()) == [
        "training_0000.tar",
        "truth",
        "validation_0000.tar",
    ]
    for tar_path in (out / "training_0000.tar", out / "validation_0000.tar"):
        with tarfile.open(tar_path) as tar:
            members = tar.getmembers()
            assert len(members) == 2
            for m in members:
                frames = [wpb.Frame.FromString(r) for r in iter_records(tar.extractfile(m), m.name)]
                assert len(frames) == 2
                assert [im.name for im in frames[0].images] == [wpb.CameraName.FRONT]
    assert read_truth(out).num_rows == 8


def test_synth_defaults_and_rejects_bad_counts(tmp_path: Path) -> None:
    from drivecast.cli import build_parser

    args = build_parser("synth").parse_args(["synth", "--out", str(tmp_path)])
    assert (
        args.tars,
        args.segments_per_tar,
        args.frames,
        args.seed,
        args.image_width,
        args.cameras,
    ) == (1, 2, 199, 0, 480, "all")
    with pytest.raises(SystemExit):
        build_parser("synth").parse_args(["synth", "--out", str(tmp_path), "--tars", "0"])
    with pytest.raises(SystemExit):
        build_parser("synth").parse_args(["synth", "--out", str(tmp_path), "--cameras", "REAR"])
