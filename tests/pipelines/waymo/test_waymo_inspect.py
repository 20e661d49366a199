"""``drivecast inspect``: frame summaries, JSON lines, text lines, errors, --limit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drivecast.cli import main
from pipelines.waymo.inspect_cli import frame_summary
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Label

REPO = str(Path(__file__).resolve().parents[3])
KEYS = {"segment", "timestamp_micros", "images", "laser_labels", "pose"}
LABEL_KEYS = ["UNKNOWN", "VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST"]


@pytest.fixture
def world_tar(tmp_path, make_frames, make_segment_bytes, make_tar):
    """A tar of two segments (2 and 3 frames), members in non-alphabetical order."""
    return make_tar(
        tmp_path / "training_0000.tar",
        {
            "segment-bbb_with_camera_labels.tfrecord": make_segment_bytes(make_frames(2, "bbb")),
            "segment-aaa_with_camera_labels.tfrecord": make_segment_bytes(make_frames(3, "aaa")),
        },
    )


def test_frame_summary(make_frame):
    frame = make_frame(
        jpeg_bytes={"FRONT": 300, "SIDE_RIGHT": 90},
        label_types=[Label.TYPE_CYCLIST, Label.TYPE_VEHICLE, Label.TYPE_CYCLIST],
        x_m=4.0,
    )
    summary = frame_summary(frame)
    assert summary == {
        "segment": frame.context.name,
        "timestamp_micros": frame.timestamp_micros,
        "images": {"FRONT": 300, "SIDE_RIGHT": 90},
        "laser_labels": {"UNKNOWN": 0, "VEHICLE": 1, "PEDESTRIAN": 0, "SIGN": 0, "CYCLIST": 2},
        "pose": [1, 0, 0, 4.0, 0, 1, 0, 2.0, 0, 0, 1, 0.5, 0, 0, 0, 1],
    }
    assert list(summary["laser_labels"]) == LABEL_KEYS
    assert type(summary["timestamp_micros"]) is int
    json.dumps(summary)  # plain JSON-ready values


def test_json_lines_have_exactly_the_documented_keys(world_tar, capsys):
    assert main(["inspect", str(world_tar), "--json"]) == 0
    out, err = capsys.readouterr()
    rows = [json.loads(line) for line in out.splitlines()]
    assert err == ""
    assert [(r["segment"], r["timestamp_micros"]) for r in rows] == [
        ("bbb", 1_550_083_467_346_370),
        ("bbb", 1_550_083_467_446_370),
        ("aaa", 1_550_083_467_346_370),
        ("aaa", 1_550_083_467_446_370),
        ("aaa", 1_550_083_467_546_370),
    ]  # every member, in archive order
    for row in rows:
        assert set(row) == KEYS
        assert row["images"] == {"FRONT": 300, "SIDE_LEFT": 120}
        assert list(row["laser_labels"]) == LABEL_KEYS
        assert row["laser_labels"]["VEHICLE"] == 2 and row["laser_labels"]["SIGN"] == 0
        assert len(row["pose"]) == 16 and all(isinstance(v, float) for v in row["pose"])


def test_limit_stops_after_n_frames(world_tar, capsys):
    assert main(["inspect", str(world_tar), "--json", "--limit", "3"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 3


def test_text_lines_are_aligned(world_tar, capsys):
    assert main(["inspect", str(world_tar)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 5
    assert len({len(line) for line in lines}) == 1  # same columns on every line
    assert "bbb" in lines[0] and "aaa" in lines[4] and "V=2" in lines[0]
    assert {line.index("cams=") for line in lines} == {lines[0].index("cams=")}


def test_bad_records_are_reported_and_the_rest_printed(tmp_path, make_frames, make_records, capsys):
    frames = make_frames(3)
    path = make_records(
        tmp_path / "s.tfrecord",
        [frames[0].SerializeToString(), b"\x10\x05", frames[2].SerializeToString()],
    )
    assert main(["inspect", str(path), "--json"]) == 1
    out, err = capsys.readouterr()
    assert [json.loads(line)["timestamp_micros"] for line in out.splitlines()] == [
        frames[0].timestamp_micros,
        frames[2].timestamp_micros,
    ]
    (line,) = err.splitlines()
    assert (
        line.startswith(f"drivecast inspect: {path}: record 1 at byte ")
        and "not a Waymo Frame" in line
    )


def test_missing_path_exits_2(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope.tar")]) == 2
    assert "nope.tar" in capsys.readouterr().err


def test_installed_console_script(world_tar):
    script = Path(sys.executable).parent / "drivecast"
    result = subprocess.run(
        [str(script), "inspect", str(world_tar), "--json", "--limit", "2"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [set(r) for r in rows] == [KEYS, KEYS]
    assert [r["segment"] for r in rows] == ["bbb", "bbb"]


def _strict_json(line: str):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(line, parse_constant=refuse)


def test_json_has_null_for_non_finite_numbers(tmp_path, make_frame, make_records, capsys):
    frame = make_frame()
    frame.pose.transform[3] = float("nan")
    frame.pose.transform[7] = float("inf")
    frame.pose.transform[11] = float("-inf")
    path = make_records(tmp_path / "s.tfrecord", [frame.SerializeToString()])
    assert main(["inspect", str(path), "--json"]) == 0
    row = _strict_json(capsys.readouterr().out.splitlines()[0])
    assert row["pose"][3] is None and row["pose"][7] is None and row["pose"][11] is None
    assert row["pose"][0] == 1.0


def test_image_sizes_from_the_wire_equal_the_parsed_ones(make_frame):
    from pipelines.waymo.inspect_cli import image_sizes

    frame = make_frame(jpeg_bytes={"FRONT": 300_000, "SIDE_LEFT": 5, "FRONT_RIGHT": 128})
    frame.images.add().name = CameraName.FRONT  # a duplicate camera with no bytes
    frame.images[0].velocity.v_x = 3.0
    data = frame.SerializeToString()
    assert image_sizes(data) == [
        ("FRONT", 300_000),
        ("SIDE_LEFT", 5),
        ("FRONT_RIGHT", 128),
        ("FRONT", 0),
    ]
    assert frame_summary(frame, image_sizes(data)) == frame_summary(frame)


def test_undecodable_images_are_a_bad_record(tmp_path, make_frame, make_records, capsys):
    good = make_frame()
    bad = make_frame().SerializeToString() + b"\x22\x03\x12\x05a"  # an image claiming 5 bytes
    path = make_records(tmp_path / "s.tfrecord", [bad, good.SerializeToString()])
    assert main(["inspect", str(path), "--json"]) == 1
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == 1 and "record 0" in err and "undecodable" in err


def test_closed_pipe_is_quiet(tmp_path, make_frames, make_records):
    path = make_records(tmp_path / "s.tfrecord", [f.SerializeToString() for f in make_frames(2000)])
    cmd = f"{sys.executable} -m drivecast inspect {path} --json | head -1"
    proc = subprocess.run(
        ["bash", "-c", cmd],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": REPO},
    )
    assert json.loads(proc.stdout)["segment"]
    assert proc.stderr == ""  # no BrokenPipeError traceback


# Start-up (its time is benchmarks/reader.py's figure): what inspecting a file imports.
# Third-party libraries other verbs need (ETL, training, SQL, typed configs).
HEAVY = ("apache_beam", "torch", "pandas", "duckdb", "pyarrow", "numpy", "pydantic")
# Standard-library machinery inspect never uses: logging setup, and the package-metadata
# lookup that crc32c's own __init__ makes for its version (~0.1 s with its email imports).
UNUSED = ("logging", "importlib.metadata")


def _imported_by_inspect(path: Path, *flags: str) -> tuple[str, list[str]]:
    """(stdout, the modules of HEAVY and UNUSED imported) of ``python -m drivecast inspect``
    run as a user runs it: a fresh interpreter, ``runpy`` as ``-m`` does."""
    code = (
        "import runpy, sys\n"
        f"sys.argv = ['drivecast', 'inspect', {str(path)!r}, *{list(flags)!r}]\n"
        "try:\n"
        "    runpy.run_module('drivecast', run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    rc = e.code\n"
        f"names = {HEAVY + UNUSED!r}\n"
        "tops = {m.split('.')[0] for m in sys.modules}\n"
        "found = [n for n in names if n in sys.modules or ('.' not in n and n in tops)]\n"
        "print('IMPORTED', rc, ' '.join(found))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": REPO},
        timeout=120,
    )
    last = proc.stdout.splitlines()[-1] if proc.stdout else ""
    assert last.startswith("IMPORTED 0"), proc.stdout + proc.stderr
    return proc.stdout, last.split()[2:]


@pytest.mark.parametrize("as_tar", [False, True], ids=["tfrecord", "tar"])
def test_inspect_imports_nothing_it_does_not_use(
    tmp_path, make_frames, make_records, make_tar, make_segment_bytes, as_tar
):
    frames = make_frames(2)
    if as_tar:
        member = "segment-x_with_camera_labels.tfrecord"
        path = make_tar(tmp_path / "t.tar", {member: make_segment_bytes(frames)})
    else:
        path = make_records(tmp_path / "s.tfrecord", [f.SerializeToString() for f in frames])
    out, imported = _imported_by_inspect(path, "--json")
    assert out.count('"segment"') == 2  # it did read the file
    assert imported == []


def test_inspect_without_logging_still_reports_bad_records(tmp_path, make_frames, make_records):
    """With logging never configured, a bad record is still one line on stderr, exit 1."""
    good = make_frames(1)[0].SerializeToString()
    path = make_records(tmp_path / "s.tfrecord", [good, b"\x08not a frame"])
    proc = subprocess.run(
        [sys.executable, "-m", "drivecast", "inspect", str(path)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": REPO},
        timeout=120,
    )
    assert proc.returncode == 1
    assert len(proc.stdout.splitlines()) == 1
    (line,) = proc.stderr.splitlines()
    assert (
        line.startswith("drivecast inspect: ")
        and str(path) in line
        and "Traceback" not in proc.stderr
    )
