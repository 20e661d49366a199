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
    assert source == SegmentSource(str(path), None, 0, 10)
    assert source.display == str(path)
    with source.open() as stream:
        assert stream.read() == b"0123456789"


def test_tar_members_are_sources_reading_exactly_their_bytes(tmp_path, make_tar):
    members = {"segment-b.tfrecord": b"B" * 700, "segment-a.tfrecord": b"A" * 5, "empty": b""}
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
    sources = list_tar_members(counting, str(tar))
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
    with pytest.raises(ValueError, match="cut.tar"):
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


@pytest.mark.skipif(_module_available("google.cloud.storage"), reason="gcp extra installed")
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
