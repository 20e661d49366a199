"""Issue 8's defects of the ETL, one test each (each failed on the code before the fix).

Tiny inputs (12 frames, one 64-px camera, no embeddings), so each run takes seconds. The
defects' numbers are the issue's: 1 long names, 2 identity, 3 truncated tars, 4 partial and
changed sources, 5 environmental failures, 6 non-finite values, 8 loose ends, 9 command lines.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import subprocess
import sys

import pytest

from feature_store import schema
from feature_store import store as fstore
from feature_store.catalog import connect
from feature_store.datasets import build_dataset
from pipelines import etl
from pipelines.config import ETLConfig

pytestmark = pytest.mark.slow


def config(inputs, store, **kw) -> ETLConfig:
    return ETLConfig(input=[str(p) for p in inputs], store=str(store), **{"cameras": "none", **kw})


def frames_by_segment(store) -> dict[str, int]:
    with connect(str(store)) as con:
        return dict(con.execute("SELECT segment, count(*) FROM frames GROUP BY 1").fetchall())


def letters(store) -> list[tuple]:
    with connect(str(store)) as con:
        sql = "SELECT source, record_index, stage, reason FROM dead_letters ORDER BY 1, 2"
        return con.execute(sql).fetchall()


def ledger_status(store) -> dict[str, str]:
    return {seg: row["status"] for seg, row in fstore.read_ledger(str(store)).items()}


def cli(args, capsys) -> tuple[int, str, str]:
    from drivecast.cli import main

    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def one_clear_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("[drivecast etl]")]
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    return lines[0]


# ------------------------------------------------------------------------------ 1: names


def test_odd_segment_names_cost_nothing(tiny_world, inputs, tmp_path):
    """A 300-character context name sank the run (ENAMETOOLONG) and every good segment."""
    (_, data), _ = inputs.members(tiny_world / "training_0000.tar")
    names = ["L" * 300, "a/../../b", "ünï cödé 名前", ".."]
    files = [
        inputs.segment_file(tmp_path / "in", f"odd{i}", inputs.renamed(data, n))
        for i, n in enumerate(names)
    ]
    store = tmp_path / "store"
    etl.run(config([*files, tiny_world / "validation_0000.tar"], store))
    counts = frames_by_segment(store)
    assert {n: counts.get(n) for n in names} == dict.fromkeys(names, 12)
    assert len(counts) == len(names) + 2  # and both good validation segments
    assert all(os.path.commonpath([p, str(store)]) == str(store) for p in _all_files(store))


def _all_files(store) -> list[str]:
    return [os.path.join(r, f) for r, _, fs_ in os.walk(store) for f in fs_]


# ---------------------------------------------------------------------------- 2: identity


@pytest.mark.parametrize("decoy", ["0000decoy", "zzzzdecoy"])  # before and after it by name
def test_a_file_named_for_another_segment_never_replaces_its_rows(
    tiny_world, inputs, tmp_path, decoy
):
    """A file holding segment B's first frames replaced B's 12 rows with its 5, order-dependent
    on the first run and always on the rerun."""
    (member, data), _ = inputs.members(tiny_world / "training_0000.tar")
    segment = inputs.frames(data)[0].context.name
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / member).write_bytes(data)
    bad = inputs.segment_file(folder, decoy, inputs.records(data)[:5])
    store = tmp_path / "store"
    cfg = config([folder], store)
    first = etl.run(cfg)
    assert frames_by_segment(store) == {segment: 12}
    conflict = [d for d in letters(store) if d[2] == "conflict"]
    assert [(d[0], d[1]) for d in conflict] == [(str(bad), -1)]
    assert "5 frames" in conflict[0][3] and "12 frames" in conflict[0][3]
    out = io.StringIO()
    etl.print_summary(first, cfg, out=out)
    assert f"{bad}: holds 5 frames" in out.getvalue()
    again = etl.run(cfg)
    assert again.plan.nothing_to_do
    assert frames_by_segment(store) == {segment: 12}


def test_an_exact_copy_under_another_name_is_processed_once(tiny_world, inputs, tmp_path):
    (member, data), _ = inputs.members(tiny_world / "training_0000.tar")
    segment = inputs.frames(data)[0].context.name
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / member).write_bytes(data)
    (folder / "segment-a-copy_with_camera_labels.tfrecord").write_bytes(data)
    store = tmp_path / "store"
    summary = etl.run(config([folder], store))
    assert len(summary.plan.to_process) == 1
    assert list(fstore.read_ledger(str(store))) == [segment]
    assert frames_by_segment(store) == {segment: 12}
    assert [line for line in summary.plan.same_sources if "an exact copy of" in line]
    assert letters(store) == []  # a copy is nothing bad
    assert etl.run(config([folder], store)).plan.nothing_to_do


# ------------------------------------------------------------------------ 3: cut tars


def test_a_truncated_tar_costs_only_what_is_cut(tiny_world, inputs, tmp_path):
    """One truncated tar aborted the run ('unexpected end of data') and nothing landed."""
    whole = (tiny_world / "training_0000.tar").read_bytes()
    (first, _), (second, data2) = inputs.members(tiny_world / "training_0000.tar")
    cut = tmp_path / "in" / "training_0001.tar"
    cut.parent.mkdir()
    cut.write_bytes(whole[: whole.index(data2) + len(data2) // 2])
    store = tmp_path / "store"
    etl.run(config([cut, tiny_world / "validation_0000.tar"], store))
    counts = frames_by_segment(store)
    names = {
        m: inputs.frames(d)[0].context.name
        for m, d in inputs.members(tiny_world / "training_0000.tar")
    }
    assert counts[names[first]] == 12
    assert 0 < counts[names[second]] < 12  # the frames before the cut
    assert len(counts) == 4  # and the two validation segments
    assert ledger_status(store)[names[second]] == "partial"
    cut_letters = [d for d in letters(store) if d[0] == f"{cut}/{second}"]
    assert any("the tar ends inside this member" in d[3] for d in cut_letters)


# ------------------------------------------------------------ 4: partial, changed, deleted


def test_a_cut_segment_is_partial_and_read_again_once_complete(tiny_world, inputs, tmp_path):
    (member, data), _ = inputs.members(tiny_world / "training_0000.tar")
    segment = inputs.frames(data)[0].context.name
    path = tmp_path / "in" / member
    path.parent.mkdir()
    path.write_bytes(data[: int(len(data) * 0.4)])
    store = tmp_path / "store"
    etl.run(config([path], store))
    assert ledger_status(store) == {segment: "partial"}
    assert 0 < frames_by_segment(store)[segment] < 12
    path.write_bytes(data)  # the complete file copied over the cut one
    summary = etl.run(config([path], store))
    assert len(summary.plan.to_process) == 1
    assert ledger_status(store) == {segment: "ok"} and frames_by_segment(store) == {segment: 12}
    assert letters(store) == []  # the cut record's letter went with the cut file


@pytest.mark.parametrize("table", [schema.FRAMES, schema.CAMERA_BOXES])
def test_a_deleted_table_file_makes_its_segment_pending(tiny_world, tmp_path, snapshot, table):
    store = tmp_path / "store"
    cfg = config([tiny_world / "training_0000.tar"], store)
    etl.run(cfg)
    before = snapshot(store)
    segment = sorted(frames_by_segment(store))[0]
    (path,) = fstore.segment_files(str(store), table, segment)
    os.remove(path)
    out = io.StringIO()
    summary = etl.run(cfg)
    etl.print_summary(summary, cfg, out=out)
    assert [w.segment for w in summary.plan.work] == [segment]
    assert snapshot(store) == before
    in_table = sum(frames_by_segment(store).values())
    assert f"frames in store                 {in_table}" in out.getvalue()


# -------------------------------------------------------------- 5: the environment's faults


@pytest.fixture
def mounts():
    """mount(args) as root, undone afterwards; skips with the reason when not permitted."""
    done = []

    def mount(*args, target):
        if os.geteuid() != 0:
            pytest.skip("mounting a tmpfs or a read-only bind needs root")
        res = subprocess.run(["mount", *map(str, args), str(target)], capture_output=True)
        if res.returncode != 0:
            pytest.skip(f"mount not permitted here: {res.stderr.decode().strip()}")
        if target not in done:
            done.append(target)

    yield mount
    for target in reversed(done):
        subprocess.run(["umount", "-l", str(target)], capture_output=True)


def test_a_full_disk_is_retried_by_the_next_run(tiny_world, tmp_path, mounts, capsys, snapshot):
    """ENOSPC printed tracebacks, then the rerun exited 0 with segments missing for good."""
    reference = tmp_path / "reference"
    etl.run(config([tiny_world / "*.tar"], reference))
    disk = tmp_path / "disk"
    disk.mkdir()
    mounts("-t", "tmpfs", "-o", "size=160k", "tmpfs", target=disk)
    args = ["etl", "--input", tiny_world / "*.tar", "--store", disk / "store", "--cameras", "none"]
    code, out, err = cli(args, capsys)
    assert code == 1 and "Traceback" not in err
    assert "INCOMPLETE" in out or "incomplete" in err
    ledger = fstore.read_ledger(str(disk / "store"))
    assert len(ledger) < 4  # the disk could not hold every segment
    for row in ledger.values():  # what the ledger claims is all there
        assert all(os.path.exists(disk / "store" / f) for f in row["files"])
    mounts("-o", "remount,size=64m", target=disk)
    code, out, err = cli(args, capsys)
    assert code == 0, err
    assert snapshot(disk / "store") == snapshot(reference)
    assert not [p for p in _all_files(disk / "store") if ".tmp-" in p]


def test_a_read_only_store_is_one_line(tiny_world, tmp_path, mounts, capsys):
    store = tmp_path / "store"
    tar = tiny_world / "training_0000.tar"
    etl.run(config([tar], store))
    ro = tmp_path / "ro"
    ro.mkdir()
    mounts("--bind", store, target=ro)
    mounts("-o", "remount,ro,bind", target=ro)
    code, out, err = cli(["etl", "--input", tar, "--store", ro, "--cameras", "none"], capsys)
    assert code == 0 and "Traceback" not in err
    assert out.strip().count("\n") == 0 and "nothing to do" in out
    more = ["etl", "--input", tar, tiny_world / "validation_0000.tar", "--store", ro,
            "--cameras", "none"]  # fmt: skip
    code, out, err = cli(more, capsys)
    assert code == 1 and "cannot write the store" in one_clear_line(err)


# ------------------------------------------------------------------- 6: non-finite values


def test_a_non_finite_value_is_a_dead_letter_naming_file_index_and_field(
    tiny_world, inputs, tmp_path
):
    """v_x = NaN landed as ok, then `dataset build` failed for the whole store."""
    (_, data), _ = inputs.members(tiny_world / "training_0000.tar")
    frames = inputs.frames(data)
    frames[4].images[0].velocity.v_x = math.nan
    frames[7].laser_labels[0].box.center_x = math.inf
    segment = frames[0].context.name
    bad = inputs.segment_file(tmp_path / "in", segment, frames)
    store = tmp_path / "store"
    etl.run(config([bad, tiny_world / "validation_0000.tar"], store))
    got = [(d[0], d[1]) for d in letters(store)]
    assert got == [(str(bad), 4), (str(bad), 7)]
    reasons = [d[3] for d in letters(store)]
    assert "velocity.v_x = nan" in reasons[0] and "laser_labels[0].box.center_x = inf" in reasons[1]
    assert frames_by_segment(store)[segment] == 10
    assert ledger_status(store)[segment] == "partial"
    built = build_dataset(str(store), "corrected", past=2, future=1)  # runs of 4 frames
    assert sum(built.counts.values()) > 0


# --------------------------------------------------------------------- 8: loose ends


def test_a_text_file_named_tar_costs_only_itself(tiny_world, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "README.tar").write_text("this is not a tar\n" * 20)
    (folder / "training_0000.tar").write_bytes((tiny_world / "training_0000.tar").read_bytes())
    store = tmp_path / "store"
    etl.run(config([folder], store))
    assert len(frames_by_segment(store)) == 2
    ((source, index, stage, reason),) = letters(store)
    assert (source, index, stage) == (str(folder / "README.tar"), -1, "list")
    assert "not a readable tar" in reason


def test_a_license_member_is_skipped_not_a_failed_segment(tiny_world, inputs, tmp_path, capsys):
    members = dict(inputs.members(tiny_world / "training_0000.tar"))
    tar = inputs.tar(tmp_path / "in" / "training_0000.tar", {"LICENSE": b"terms", **members})
    store = tmp_path / "store"
    code, out, _ = cli(["etl", "--input", tar, "--store", store, "--cameras", "none",
                        "--strict"], capsys)  # fmt: skip
    assert code == 0
    assert len(ledger_status(store)) == 2 and "LICENSE" not in ledger_status(store)
    assert f"not a segment file by its name: {tar}/LICENSE" in out


def test_an_empty_glob_creates_nothing(tmp_path, capsys):
    store = tmp_path / "store"
    code, _, err = cli(["etl", "--input", tmp_path / "none" / "*.tar", "--store", store], capsys)
    assert code == 2 and "no files match" in one_clear_line(err)
    assert not store.exists()


def test_an_int64_extreme_timestamp_is_named_as_such(tiny_world, inputs, tmp_path):
    (_, data), _ = inputs.members(tiny_world / "training_0000.tar")
    frames = inputs.frames(data)
    frames[3].timestamp_micros = 2**63 - 1
    frames[5].timestamp_micros = -(2**63)
    bad = inputs.segment_file(tmp_path / "in", "ts", frames)
    store = tmp_path / "store"
    etl.run(config([bad], store))
    got = {d[1]: d[3] for d in letters(store)}
    assert sorted(got) == [3, 5]
    assert all("timestamp_micros" in r and "outside" in r for r in got.values())
    assert frames_by_segment(store) == {frames[0].context.name: 10}


def test_a_killed_runs_beam_folder_is_removed_by_the_next_run(tiny_world, tmp_path):
    store = tmp_path / "store"
    (store / "beam-killedrun1").mkdir(parents=True)
    (store / "beam-killedrun1" / "tmpfile").write_bytes(b"x")
    etl.run(config([tiny_world / "training_0000.tar"], store))
    assert not [p for p in os.listdir(store) if p.startswith("beam-")]


# -------------------------------------------------------------------- 9: command lines


@pytest.fixture
def tar(tiny_world):
    return tiny_world / "training_0000.tar"


@pytest.mark.parametrize(
    "content, expect",
    [(None, "cannot read"), ("store: [unclosed\n", "not valid YAML"), ("- a\n- b\n", "mapping")],
)
def test_a_bad_config_file_is_one_line(tar, tmp_path, capsys, content, expect):
    path = tmp_path / "etl.yaml"
    if content is not None:
        path.write_text(content)
    code, _, err = cli(["etl", "--input", tar, "--store", tmp_path / "s", "--config", path], capsys)
    assert code == 2 and expect in one_clear_line(err) and str(path) in err


def test_a_store_naming_a_file_is_one_line(tar, tmp_path, capsys):
    afile = tmp_path / "store.txt"
    afile.write_text("x")
    code, _, err = cli(["etl", "--input", tar, "--store", afile], capsys)
    assert code == 2 and "is a file" in one_clear_line(err)


def test_tolerance_inf_is_refused(tar, tmp_path, capsys):
    code, _, err = cli(["etl", "--input", tar, "--store", tmp_path / "s", "--tolerance", "inf"],
                       capsys)  # fmt: skip
    assert code == 2 and "tolerance" in one_clear_line(err)
    assert not (tmp_path / "s").exists()


def test_unknown_beam_options_are_refused(tar, tmp_path, capsys):
    args = ["etl", "--input", tar, "--store", tmp_path / "s", "--", "--no_such_option=3"]
    code, _, err = cli(args, capsys)
    assert code == 2 and "not recognised" in one_clear_line(err) and "no_such_option" in err
    assert not (tmp_path / "s").exists()


def test_garbage_weights_are_one_line_before_any_segment(tar, tmp_path, capsys):
    weights = tmp_path / "weights.pt"
    weights.write_bytes(b"this is no state dict" * 10)
    store = tmp_path / "s"
    args = ["etl", "--input", tar, "--store", store, "--cameras", "FRONT", "--embedding-model",
            "resnet18", "--weights", weights]  # fmt: skip
    code, _, err = cli(args, capsys)
    assert code == 2 and str(weights) in one_clear_line(err)
    assert fstore.read_ledger(str(store)) == {}  # no segment was processed


def test_imagenet_offline_fails_before_any_segment_in_a_few_lines(
    tar, tmp_path, capsys, monkeypatch
):
    import urllib.error

    import torch

    from pipelines.embedding.models import clear_model_cache

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))

    def refuse(url, *args, **kwargs):
        raise urllib.error.URLError("network unreachable (test)")

    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    clear_model_cache()
    store = tmp_path / "s"
    args = ["etl", "--input", tar, "--store", store, "--cameras", "FRONT",
            "--embedding-model", "resnet18"]  # fmt: skip
    code, _, err = cli(args, capsys)
    assert code == 2 and "Traceback" not in err
    assert len([ln for ln in err.splitlines() if not ln.startswith("[drivecast etl]")]) <= 5
    assert "resnet18-f37072fd.pth" in err
    assert str(tmp_path / "torch" / "hub" / "checkpoints") in err
    assert "--weights random --seed N" in err and "--weights PATH" in err
    assert "--embedding-seed" not in err
    assert fstore.read_ledger(str(store)) == {}


def test_s3_input_without_credentials_is_one_line(tmp_path, capsys, monkeypatch):
    from pipelines.waymo import sources

    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent/credentials")
    monkeypatch.setenv("AWS_CONFIG_FILE", "/nonexistent/config")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    with contextlib.suppress(AttributeError):
        sources._boto3_has_credentials.cache_clear()
    code, _, err = cli(["etl", "--input", "s3://no-such-bucket/x.tar", "--store",
                        tmp_path / "s"], capsys)  # fmt: skip
    assert code == 2 and "s3://no-such-bucket/x.tar" in one_clear_line(err)


def test_synth_into_an_unwritable_place_is_one_line(tmp_path, capsys):
    afile = tmp_path / "file"
    afile.write_text("x")
    code, _, err = cli(["synth", "--out", afile / "world", "--frames", "2"], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("synth: ")]
    assert code == 2 and "Traceback" not in err
    assert len(lines) == 1 and "cannot write" in lines[0] and str(afile) in lines[0]


def test_the_cli_runs_from_a_subprocess_with_one_line(tmp_path):
    """The same as users meet it: no traceback on stderr for a missing --config."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    res = subprocess.run(
        [sys.executable, "-m", "drivecast", "etl", "--input", "x.tar", "--config",
         str(tmp_path / "missing.yaml")],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    assert res.returncode == 2 and "Traceback" not in res.stderr
