"""Input expansion: files, tars (listed by seeking), directories, globs, missing inputs."""

from __future__ import annotations

import io
import os
import pickle

import pytest

from pipelines.waymo.sources import (
    MissingFilesystemError,
    SegmentSource,
    _module_available,
    list_sources,
    list_tar_members,
    scan_inputs,
)


class CountingReader(io.RawIOBase):
    """Wraps a real file and counts the bytes actually read from it."""

    def __init__(self, path):
        self._f = open(path, "rb")
        self.bytes_read = 0
        self.seeks = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.bytes_read += len(data)
        return data

    def readinto(self, buffer) -> int:
        n = self._f.readinto(buffer)
        self.bytes_read += n
        return n

    def seek(self, pos: int, whence: int = 0) -> int:
        self.seeks += 1
        return self._f.seek(pos, whence)

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()
        super().close()


def test_plain_file_is_one_source(tmp_path):
    path = tmp_path / "segment-a_with_camera_labels.tfrecord"
    path.write_bytes(b"0123456789")
    (source,) = list_sources(str(path))
    assert source == SegmentSource(str(path), None, 0, 10, path.stat().st_mtime_ns)
    assert source.display == str(path)
    with source.open() as stream:
        assert stream.read() == b"0123456789"


def test_tar_members_are_sources_reading_exactly_their_bytes(tmp_path, make_tar):
    members = {"segment-b.tfrecord": b"B" * 700, "segment-a.tfrecord": b"A" * 5, "e.tfrecord": b""}
    tar = make_tar(tmp_path / "training_0000.tar", members)
    sources = list_sources(str(tar))
    # archive order, not name order
    assert [s.member for s in sources] == list(members)
    assert [s.size for s in sources] == [700, 5, 0]
    assert sources[0].display == f"{tar}/segment-b.tfrecord"
    raw = tar.read_bytes()
    for source, data in zip(sources, members.values(), strict=True):
        assert raw[source.offset : source.offset + source.size] == data
        with source.open() as stream:
            assert stream.read() == data
            assert stream.read(10) == b""  # bounded: never runs into the next member
            stream.seek(2)
            assert stream.read(1) == data[2:3] and stream.tell() == min(3, len(data))


def test_tar_listing_seeks_over_member_data(tmp_path, make_tar):
    big = os.urandom(1 << 16) * 32  # 2 MiB per member
    names = [f"segment-{i}_with_camera_labels.tfrecord" for i in range(4)]
    tar = make_tar(tmp_path / "training_0001.tar", {n: big for n in names})
    tar_size = tar.stat().st_size
    counting = CountingReader(tar)
    listing = list_tar_members(counting, str(tar), mtime_ns=tar.stat().st_mtime_ns)
    sources = listing.sources
    assert listing.problems == [] and listing.skipped == []
    assert [s.member for s in sources] == names
    assert all(s.size == len(big) for s in sources)
    assert counting.seeks >= len(names)
    # headers only: 512 bytes a member and the end-of-archive blocks, not the 8 MiB of data
    assert counting.bytes_read < 16 * 1024
    assert counting.bytes_read / tar_size < 0.002
    assert sources == list_sources(str(tar))


def test_directory_input_takes_tars_and_tfrecords_sorted(tmp_path, make_tar):
    make_tar(tmp_path / "b.tar", {"m2.tfrecord": b"x", "m1.tfrecord": b"y"})
    (tmp_path / "a.tfrecord").write_bytes(b"aa")
    (tmp_path / "c.tfrecord-00000-of-00001").write_bytes(b"ccc")
    (tmp_path / "notes.txt").write_text("not an input")
    (tmp_path / "sub.tfrecord").mkdir()  # a directory with an input-like name is no file
    got = [(os.path.basename(s.path), s.member) for s in list_sources(str(tmp_path))]
    assert got == [
        ("a.tfrecord", None),
        ("b.tar", "m2.tfrecord"),
        ("b.tar", "m1.tfrecord"),
        ("c.tfrecord-00000-of-00001", None),
    ]


def test_glob_and_repeated_inputs(tmp_path):
    for name in ("s2.tfrecord", "s1.tfrecord", "other.bin"):
        (tmp_path / name).write_bytes(b"z")
    pattern = str(tmp_path / "s*.tfrecord")
    sources = list_sources([pattern, str(tmp_path / "s1.tfrecord")])
    assert [os.path.basename(s.path) for s in sources] == ["s1.tfrecord", "s2.tfrecord"]


@pytest.mark.parametrize("name", ["missing.tfrecord", "missing/*.tar", "missing-dir/"])
def test_missing_input_names_itself(tmp_path, name):
    spec = str(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="missing"):
        list_sources(spec)


def test_directory_without_inputs_is_an_error(tmp_path):
    (tmp_path / "readme.md").write_text("x")
    with pytest.raises(FileNotFoundError, match="no .tar or .tfrecord"):
        list_sources(str(tmp_path))


def test_bad_and_empty_tars_name_the_file(tmp_path, make_tar):
    not_tar = tmp_path / "fake.tar"
    not_tar.write_bytes(b"definitely not a tar archive" * 40)
    with pytest.raises(ValueError, match="fake.tar: not a readable tar"):
        list_sources(str(not_tar))
    whole = make_tar(tmp_path / "whole.tar", {"s.tfrecord": b"s" * 5000}).read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(whole[:2000])
    with pytest.raises(ValueError, match="cut.tar/s.tfrecord: the tar ends inside this member"):
        list_sources(str(cut))
    empty = make_tar(tmp_path / "empty.tar", {})
    with pytest.raises(ValueError, match="empty.tar: tar file holds no member"):
        list_sources(str(empty))


def test_sources_pickle(tmp_path, make_tar):
    tar = make_tar(tmp_path / "t.tar", {"s.tfrecord": b"data"})
    (source,) = list_sources(str(tar))
    back = pickle.loads(pickle.dumps(source))
    assert back == source
    with back.open() as stream:
        assert stream.read() == b"data"


@pytest.mark.skipif(_module_available("google_auth_httplib2"), reason="gcp extra installed")
def test_gs_without_extra_names_the_extra():
    with pytest.raises(MissingFilesystemError, match=r"pip install 'drivecast\[gcp\]'"):
        list_sources("gs://waymo_open_dataset_v_1_4_3/training/training_0000.tar")


@pytest.mark.skipif(_module_available("boto3"), reason="aws extra installed")
def test_s3_without_extra_names_the_extra():
    with pytest.raises(MissingFilesystemError, match=r"pip install 'drivecast\[aws\]'"):
        list_sources(["s3://bucket/segments/*.tfrecord"])


def test_unknown_scheme_is_a_clear_error():
    with pytest.raises(MissingFilesystemError, match="nosuchfs://"):
        list_sources("nosuchfs://x/y.tar")


def test_reading_a_local_file_does_not_import_beam(tmp_path, make_tar):
    """Beam's import costs ~1.5 s: `drivecast inspect` of a local file must not pay it."""
    import subprocess
    import sys

    tar = make_tar(tmp_path / "t.tar", {"s.tfrecord": b"data"})
    code = (
        "import sys\n"
        "from pipelines.waymo.sources import list_sources\n"
        "from pipelines.waymo import reader\n"
        f"(s,) = list_sources([{str(tar)!r}, {str(tmp_path)!r} + '/*.tar'])\n"
        "assert s.open().read() == b'data'\n"
        "print('apache_beam' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_truncated_tar_lists_its_complete_members_and_what_is_left_of_the_cut_one(
    tmp_path, make_tar
):
    """Defect 3: one cut tar made the whole listing fail ("unexpected end of data")."""
    members = {f"segment-{i}.tfrecord": bytes([65 + i]) * 3000 for i in range(3)}
    whole = make_tar(tmp_path / "whole.tar", members).read_bytes()
    cut = tmp_path / "training_0001.tar"
    cut.write_bytes(whole[: 512 + 3072 + 512 + 1000])  # 1000 bytes into the second member
    (tmp_path / "training_0002.tar").write_bytes(whole)
    listing = scan_inputs(str(tmp_path / "training_*.tar"))
    assert listing.problems == []
    got = [(os.path.basename(s.path), s.member, s.size, s.missing_bytes) for s in listing.sources]
    assert got == [
        ("training_0001.tar", "segment-0.tfrecord", 3000, 0),
        ("training_0001.tar", "segment-1.tfrecord", 1000, 2000),
        *[("training_0002.tar", m, 3000, 0) for m in members],
    ]
    with listing.sources[1].open() as stream:
        assert stream.read() == b"B" * 1000


def test_a_damaged_member_header_costs_only_that_member(tmp_path, make_tar):
    members = {f"segment-{i}.tfrecord": bytes([65 + i]) * 3000 for i in range(3)}
    data = bytearray(make_tar(tmp_path / "t.tar", members).read_bytes())
    second = 512 + 3072  # the second member's header
    data[second + 100] ^= 0xFF  # its mode field: the header checksum no longer matches
    (tmp_path / "t.tar").write_bytes(bytes(data))
    listing = scan_inputs(str(tmp_path / "t.tar"))
    assert [s.member for s in listing.sources] == ["segment-0.tfrecord", "segment-2.tfrecord"]
    (problem,) = listing.problems
    assert problem.source == str(tmp_path / "t.tar") and "damaged tar header" in problem.reason


def test_a_text_file_named_tar_costs_only_itself(tmp_path, make_tar):
    """Defect 8: a text file named .tar in a directory aborted the whole listing."""
    (tmp_path / "notes.tar").write_text("not a tar at all\n" * 50)
    make_tar(tmp_path / "training_0000.tar", {"segment-a.tfrecord": b"a" * 10})
    listing = scan_inputs(str(tmp_path))
    assert [s.member for s in listing.sources] == ["segment-a.tfrecord"]
    (problem,) = listing.problems
    assert problem.source == str(tmp_path / "notes.tar")
    assert "not a readable tar file" in problem.reason and not problem.environmental


def test_non_segment_members_are_skipped_by_name_and_reported(tmp_path, make_tar):
    """Defect 8: Waymo's tars hold a LICENSE member, which became a failed segment."""
    tar = make_tar(tmp_path / "t.tar", {"LICENSE": b"terms", "segment-a.tfrecord": b"a"})
    listing = scan_inputs(str(tar))
    assert [s.member for s in listing.sources] == ["segment-a.tfrecord"]
    assert listing.skipped == [f"{tar}/LICENSE"] and listing.problems == []


def test_fingerprint_follows_the_bytes_not_the_mount(tmp_path, make_tar):
    (tmp_path / "a").mkdir()
    tar = make_tar(tmp_path / "a" / "t.tar", {"segment-a.tfrecord": b"a" * 10})
    (source,) = list_sources(str(tar))
    moved = tmp_path / "b" / "t.tar"
    moved.parent.mkdir()
    os.rename(tar, moved)
    (again,) = list_sources(str(moved))
    assert again.fingerprint == source.fingerprint and again.display != source.display
    make_tar(moved, {"segment-a.tfrecord": b"a" * 11})
    assert list_sources(str(moved))[0].fingerprint != source.fingerprint


def test_s3_without_credentials_is_one_clear_error(monkeypatch):
    """Defect 9: Beam's S3 client retried missing credentials for minutes, with tracebacks."""
    if not _module_available("boto3"):
        pytest.skip("aws extra not installed (the extra's own error is tested above)")
    from pipelines.waymo import sources

    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/nonexistent/credentials")
    monkeypatch.setenv("AWS_CONFIG_FILE", "/nonexistent/config")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    sources._boto3_has_credentials.cache_clear()
    with pytest.raises(MissingFilesystemError, match="no AWS credentials"):
        list_sources("s3://no-such-bucket/x.tar")


def test_inspect_prints_the_complete_members_of_a_cut_tar(
    tmp_path, make_frames, make_segment_bytes, make_tar, capsys
):
    """Defect 3: `drivecast inspect` of a truncated tar printed nothing at all."""
    import json

    from drivecast.cli import main

    first = make_segment_bytes(make_frames(3, "aaa"))
    second = make_segment_bytes(make_frames(4, "bbb"))
    whole = make_tar(tmp_path / "t.tar", {"segment-aaa.tfrecord": first,
                                         "segment-bbb.tfrecord": second}).read_bytes()  # fmt: skip
    cut = tmp_path / "cut.tar"
    cut.write_bytes(whole[: whole.index(second) + len(second) // 2])
    assert main(["inspect", str(cut), "--json"]) == 1
    out, err = capsys.readouterr()
    segments = [json.loads(line)["segment"] for line in out.splitlines()]
    assert segments[:3] == ["aaa"] * 3 and 0 < segments.count("bbb") < 4
    assert "the tar ends inside this member" in err and "Traceback" not in err
