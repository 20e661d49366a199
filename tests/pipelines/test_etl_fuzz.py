"""Fuzzed inputs and faults against the whole ETL: every good frame of every input lands, every
bad record is a dead letter naming its file and index, and a rerun (after a kill -9, beside a
second run) gives the store an uninterrupted run gives.

What is good is decided by an independent reader (``expected``: struct and crc32c, no drivecast
code) and by construction (the records this module breaks on purpose). The classes: bit flips,
truncation, huge record lengths, non-Frame payloads, NaN/inf values, extreme timestamps, odd
and long names, mixed and duplicate segments, cut, damaged and fake tars, kill -9, concurrent
runs (a full disk and a read-only store are in test_etl_defects.py).
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field

import crc32c
import numpy as np
import pytest

from feature_store import store as fstore
from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world
from pipelines.waymo.protos.drivecast_waymo_pb2 import Frame, Label

pytestmark = pytest.mark.slow

SEED = 8
N_FLIPS, N_HEADER_FLIPS, N_CUTS = 12, 3, 5


def config(inputs, store, **kw) -> ETLConfig:
    return ETLConfig(input=[str(p) for p in inputs], store=str(store), **{"cameras": "none", **kw})


# ------------------------------------------------------------------ the independent reader


def _masked(data: bytes) -> int:
    c = crc32c.crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def expected(data: bytes) -> tuple[dict[int, bytes], set[int], int | None]:
    """(index -> payload of each record with both CRCs right, indices whose data CRC is wrong,
    index of the framing error that ends the file or None)."""
    good: dict[int, bytes] = {}
    bad: set[int] = set()
    pos = index = 0
    while pos < len(data):
        if len(data) - pos < 12:
            return good, bad, index
        (length,) = struct.unpack("<Q", data[pos : pos + 8])
        (length_crc,) = struct.unpack("<I", data[pos + 8 : pos + 12])
        end = pos + 12 + length + 4
        if _masked(data[pos : pos + 8]) != length_crc or end > len(data):
            return good, bad, index
        payload = data[pos + 12 : pos + 12 + length]
        if _masked(payload) == struct.unpack("<I", data[end - 4 : end])[0]:
            good[index] = payload
        else:
            bad.add(index)
        pos, index = end, index + 1
    return good, bad, None


def frame_record(payload: bytes) -> bytes:
    header = struct.pack("<Q", len(payload))
    return b"".join(
        (header, struct.pack("<I", _masked(header)), payload, struct.pack("<I", _masked(payload)))
    )


# ---------------------------------------------------------------------------- the inputs


@dataclass
class Case:
    """One fuzzed segment file: what must land (timestamps) and which indices must be letters."""

    kind: str
    path: str
    segment: str
    timestamps: set[int] = field(default_factory=set)
    bad: set[int] = field(default_factory=set)  # record indices that must be dead letters


def _case(kind: str, folder, name: str, data: bytes, extra_bad=()) -> Case:
    """Write ``data`` as segment ``name``'s file; what lands follows from ``expected``."""
    path = folder / f"segment-{name}_with_camera_labels.tfrecord"
    path.write_bytes(data)
    good, bad, framing = expected(data)
    case = Case(kind, str(path), name, bad=bad | set(extra_bad))
    if framing is not None:
        case.bad.add(framing)
    for index, payload in good.items():
        if index in case.bad:
            continue
        frame = Frame.FromString(payload)
        if frame.context.name == name:
            case.timestamps.add(frame.timestamp_micros)
    return case


def build_cases(world, folder, inputs) -> tuple[list[Case], list]:
    """The fuzzed files (Cases) and the tars that must be handled whole (names, expectations)."""
    rng = np.random.default_rng(SEED)
    folder.mkdir()
    bases = [d for tar in sorted(world.glob("*.tar")) for _, d in inputs.members(tar)]
    cases: list[Case] = []

    def renamed(i: int, name: str) -> list[Frame]:
        return inputs.renamed(bases[i % len(bases)], name)

    def encoded(frames) -> bytes:
        return b"".join(frame_record(f.SerializeToString()) for f in frames)

    for i in range(N_FLIPS):  # bit flips anywhere: headers, CRCs, payloads
        name = f"fz-flip-{i}"
        data = bytearray(encoded(renamed(i, name)))
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 4))):
            data[pos] ^= 1 << int(rng.integers(0, 8))
        cases.append(_case("bit flip", folder, name, bytes(data)))
    for i in range(N_HEADER_FLIPS):  # a bit flip in one record's length or its CRC
        name = f"fz-header-{i}"
        frames = renamed(i, name)
        records = [frame_record(f.SerializeToString()) for f in frames]
        k = int(rng.integers(0, len(records)))
        start = sum(len(r) for r in records[:k]) + int(rng.integers(0, 12))
        data = bytearray(b"".join(records))
        data[start] ^= 1 << int(rng.integers(0, 8))
        cases.append(_case("bit flip in a header", folder, name, bytes(data)))
        assert cases[-1].bad == {k}  # a framing error: the rest of the file is unreadable
    for i in range(N_CUTS):  # truncated at any byte
        name = f"fz-cut-{i}"
        data = encoded(renamed(i, name))
        cases.append(_case("truncation", folder, name, data[: int(rng.integers(1, len(data)))]))
    for i, length in enumerate((2**40, 2**64 - 1)):  # a huge length with a valid length CRC
        name = f"fz-huge-{i}"
        records = [frame_record(f.SerializeToString()) for f in renamed(i, name)]
        header = struct.pack("<Q", length)
        records[5] = header + struct.pack("<I", _masked(header)) + records[5][12:]
        cases.append(_case("huge length", folder, name, b"".join(records)))
    label = Label(id="not-a-frame", type=Label.TYPE_VEHICLE).SerializeToString()
    nameless = Frame(timestamp_micros=5).SerializeToString()
    for i, payload in enumerate((bytes(rng.integers(0, 256, 300, dtype=np.uint8)), label, b"",
                                 nameless)):  # fmt: skip
        name = f"fz-notframe-{i}"
        payloads = [f.SerializeToString() for f in renamed(i, name)]
        payloads[3] = payload
        data = b"".join(frame_record(p) for p in payloads)
        cases.append(_case("non-Frame payload", folder, name, data, extra_bad={3}))
    breakers = [
        lambda f: setattr(f.images[0].velocity, "v_y", math.nan),
        lambda f: setattr(f.laser_labels[0].metadata, "speed_x", -math.inf),
        lambda f: f.pose.transform.__setitem__(11, math.nan),
        lambda f: setattr(f, "timestamp_micros", 2**63 - 1),
        lambda f: setattr(f, "timestamp_micros", -1),
    ]
    for i, brk in enumerate(breakers):
        name = f"fz-value-{i}"
        frames = renamed(i, name)
        brk(frames[6])
        kind = "NaN/inf" if i < 3 else "extreme timestamp"
        cases.append(_case(kind, folder, name, encoded(frames), extra_bad={6}))
    for i, odd in enumerate(("L" * 300, "../../etc/x", "名前/ünï", "a b\tc", "..")):
        cases.append(_case("odd name", folder, f"fz-name-{i}", encoded(renamed(i, odd))))
        cases[-1].segment = odd
        cases[-1].timestamps = {f.timestamp_micros for f in renamed(i, odd)}
    own, other = renamed(0, "fz-mixed-0"), renamed(1, "fz-flip-1")
    mixed = _case("mixed segments", folder, "fz-mixed-0", encoded(own[:8] + other[8:11]))
    mixed.bad |= {8, 9, 10}
    cases.append(mixed)
    good = renamed(2, "fz-dup-0")
    original = _case("duplicate", folder, "fz-dup-0", encoded(good))
    cases.append(original)
    (folder / "segment-fz-dup-copy_with_camera_labels.tfrecord").write_bytes(
        (folder / "segment-fz-dup-0_with_camera_labels.tfrecord").read_bytes()
    )
    conflict = folder / "segment-fz-dup-decoy_with_camera_labels.tfrecord"
    conflict.write_bytes(encoded(good[:4]))
    tars = _tars(folder, inputs, bases)
    return cases, [conflict, *tars]


def _tars(folder, inputs, bases) -> list:
    """A tar cut inside its second member, a text file named .tar, a tar with a LICENSE."""
    members = {f"segment-fz-tar-{i}_with_camera_labels.tfrecord": b"" for i in range(2)}
    for i, name in enumerate(members):
        frames = inputs.renamed(bases[i], f"fz-tar-{i}")
        members[name] = b"".join(frame_record(f.SerializeToString()) for f in frames)
    whole = inputs.tar(folder / "whole.tar", members).read_bytes()
    os.remove(folder / "whole.tar")
    second = list(members.values())[1]
    cut = folder / "cut.tar"
    cut.write_bytes(whole[: whole.index(second) + len(second) // 3])
    fake = folder / "fake.tar"
    fake.write_text("a text file with a tar's name\n" * 30)
    frames = inputs.renamed(bases[3], "fz-lic")
    lic = inputs.tar(folder / "licensed.tar", {
        "LICENSE": b"terms of use",
        "segment-fz-lic_with_camera_labels.tfrecord": b"".join(
            frame_record(f.SerializeToString()) for f in frames),
    })  # fmt: skip
    return [cut, fake, lic]


# ------------------------------------------------------------------------------ the fuzz run


def test_fuzzed_inputs_lose_nothing_good_and_name_every_bad_record(
    tiny_world, inputs, tmp_path, capsys
):
    folder = tmp_path / "fuzz"
    cases, (decoy, cut, fake, lic) = build_cases(tiny_world, folder, inputs)
    store = tmp_path / "store"
    cfg = config([folder, tiny_world / "*.tar"], store)
    summary = etl.run(cfg)
    assert summary.complete
    with connect(str(store)) as con:
        frames = con.execute("SELECT segment, timestamp_micros FROM frames").fetchall()
        letters = con.execute("SELECT source, record_index, stage, reason FROM dead_letters")
        letters = letters.fetchall()
    landed: dict[str, set[int]] = {}
    for seg, ts in frames:
        landed.setdefault(seg, set()).add(ts)
    by_source: dict[str, set[int]] = {}
    for source, index, _, _ in letters:
        by_source.setdefault(source, set()).add(index)
    for case in cases:
        assert landed.get(case.segment, set()) == case.timestamps, (case.kind, case.path)
        named = by_source.get(case.path, set())
        assert case.bad <= named, (case.kind, case.path, case.bad, named)
        assert named - {-1} <= case.bad, (case.kind, case.path)
        if case.bad:
            assert fstore.read_ledger(str(store))[case.segment]["status"] in ("partial", "failed")
    # the world's own segments landed whole
    for tar in tiny_world.glob("*.tar"):
        for _, data in inputs.members(tar):
            seg = inputs.frames(data)[0].context.name
            assert len(landed[seg]) == 12
    # duplicates: the copy is not read, the decoy is a conflict letter, the segment is whole
    assert len(landed["fz-dup-0"]) == 12
    assert [s for s in summary.plan.same_sources if "an exact copy" in s]
    assert by_source[str(decoy)] == {-1}
    # tars: the cut one's complete member and the frames before the cut, a letter for the rest
    assert len(landed["fz-tar-0"]) == 12 and 0 < len(landed.get("fz-tar-1", ())) < 12
    assert by_source[f"{cut}/segment-fz-tar-1_with_camera_labels.tfrecord"] >= {-1}
    assert by_source[str(fake)] == {-1}
    assert len(landed["fz-lic"]) == 12 and f"{lic}/LICENSE" in summary.plan.listing.skipped
    # a plain rerun reads nothing and rewrites nothing
    before = _mtimes(store)
    again = etl.run(cfg)
    assert again.plan.nothing_to_do and _mtimes(store) == before
    n_files = len(cases) + 2 + 3  # the cases, the copy and the decoy, three tars
    print(f"fuzzed files: {n_files}; cases by kind: {_kinds(cases)}", file=sys.stderr)


def _kinds(cases: list[Case]) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in cases:
        out[c.kind] = out.get(c.kind, 0) + 1
    return out


def _mtimes(store) -> dict[str, int]:
    out = {}
    for root, _, files in os.walk(store):
        for f in files:
            out[os.path.join(root, f)] = os.stat(os.path.join(root, f)).st_mtime_ns
    return out


# ------------------------------------------------------------------------- kill -9, two runs


@pytest.fixture(scope="module")
def twelve_segments(tmp_path_factory):
    out = tmp_path_factory.mktemp("twelve")
    write_world(out, tars=2, segments_per_tar=3, frames=12, seed=5, image_width=64,
                cameras="FRONT")  # fmt: skip
    return out


@pytest.fixture(scope="module")
def reference(twelve_segments, tmp_path_factory):
    """The store of an uninterrupted run over the twelve segments."""
    store = tmp_path_factory.mktemp("reference") / "store"
    etl.run(config([twelve_segments / "*.tar"], store))
    return store


def _cmd(world, store) -> list[str]:
    return [sys.executable, "-m", "drivecast", "etl", "--input", str(world / "*.tar"),
            "--store", str(store), "--cameras", "none"]  # fmt: skip


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}


def test_kill_9_at_three_points_then_a_rerun_equals_an_uninterrupted_run(
    twelve_segments, reference, tmp_path, snapshot
):
    store = tmp_path / "store"
    kills = 0
    for rows in (1, 4, 8):  # kill once the ledger holds this many segments
        proc = subprocess.Popen(_cmd(twelve_segments, store), env=_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            ledger = store / "ledger"
            if ledger.is_dir() and sum(p.suffix == ".parquet" for p in ledger.iterdir()) >= rows:
                break
            time.sleep(0.01)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
    assert kills >= 2, "the runs finished before they could be killed"
    assert etl.run(config([twelve_segments / "*.tar"], store)).complete
    assert snapshot(store) == snapshot(reference)
    assert not [p for p in _mtimes(store) if ".tmp-" in p or "/beam-" in p]
    print(f"kill -9: {kills} runs killed mid-run", file=sys.stderr)


def test_two_runs_at_once_lose_nothing(twelve_segments, reference, tmp_path, snapshot):
    store = tmp_path / "store"
    procs = [
        subprocess.Popen(_cmd(twelve_segments, store), env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]  # fmt: skip
    results = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    for code, err in results:
        if code == 2:
            assert "another drivecast etl" in err and "Traceback" not in err
    last = etl.run(config([twelve_segments / "*.tar"], store))
    assert last.complete and last.plan.nothing_to_do
    assert snapshot(store) == snapshot(reference)
    print(f"two runs at once: exit codes {codes}", file=sys.stderr)
