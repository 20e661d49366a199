"""How the store's filesystem names a folder: one canonical name however it was given, and a
location recorded relative to the store (feature_store/fsio.py)."""

from __future__ import annotations

import os

from feature_store import fsio


def test_a_local_folder_has_one_name_from_anywhere_and_through_a_link(tmp_path, monkeypatch):
    real = tmp_path / "W" / "store"
    real.mkdir(parents=True)
    (tmp_path / "link").symlink_to(tmp_path / "W", target_is_directory=True)
    (tmp_path / "elsewhere").mkdir()
    want = os.path.realpath(real)
    monkeypatch.chdir(tmp_path / "W")
    here = ["store", "./store", "store/", f"file://{real}", str(real)]
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert {fsio.canonical(os.path.join("..", "W", n)) for n in ("store", "store/")} == {want}
    monkeypatch.chdir(tmp_path / "W")
    assert {fsio.canonical(n) for n in here} == {want}
    assert fsio.canonical(str(tmp_path / "link" / "store")) == want
    monkeypatch.chdir(tmp_path / "link")  # the working directory itself through the link
    assert fsio.canonical("store") == want


def test_a_url_is_never_taken_for_a_local_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s3:" / "bucket").mkdir(parents=True)  # a local folder that looks like it
    assert fsio.canonical("s3://bucket/store/") == "s3://bucket/store"
    assert fsio.canonical("gs://bucket/a/../store") == "gs://bucket/a/../store"


def test_a_location_is_recorded_relative_to_its_store(tmp_path, monkeypatch):
    store = tmp_path / "W" / "store"
    (store / "datasets" / "d1").mkdir(parents=True)
    (tmp_path / "link").symlink_to(tmp_path / "W", target_is_directory=True)
    monkeypatch.chdir(tmp_path / "W")
    assert fsio.store_relative("store/datasets/d1", "store") == "datasets/d1"
    assert fsio.store_relative(str(tmp_path / "link/store/datasets/d1"), "store") == "datasets/d1"
    outside = tmp_path / "elsewhere" / "d1"
    outside.mkdir(parents=True)
    assert fsio.store_relative(str(outside), "store") == os.path.realpath(outside)
    assert fsio.store_relative("store", "store") == "."
    assert fsio.in_store("datasets/d1", "../link/store") == "../link/store/datasets/d1"
    assert fsio.in_store(str(outside), "store") == str(outside)  # an absolute one stands alone
    # On object storage: the same rule, the URL never resolved as a local path.
    assert fsio.store_relative("s3://b/store/datasets/d1", "s3://b/store/") == "datasets/d1"
    assert fsio.store_relative("s3://b/other/d1", "s3://b/store") == "s3://b/other/d1"
    assert fsio.store_relative("s3://b/store2/d1", "s3://b/store") == "s3://b/store2/d1"
    assert fsio.in_store("datasets/d1", "s3://b/store") == "s3://b/store/datasets/d1"
    assert fsio.in_store("s3://b/other/d1", "s3://b/store") == "s3://b/other/d1"


def test_a_local_token_changes_with_the_bytes_even_on_the_same_inode_and_mtime(tmp_path):
    """A rename within one tick of the kernel's coarse clock can give a replaced file the inode
    just freed and the same mtime (two racing promoters then both won, once, under load): the
    local token holds the bytes' hash, so it tells such a file from the one read before."""
    path = tmp_path / "champion.json"
    path.write_bytes(b'{"version": "v0001"}')
    before = fsio.version_token(str(path))
    st = os.stat(path)
    with open(path, "r+b") as f:  # the same inode, the same size
        f.write(b'{"version": "v0002"}')
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # and the same mtime
    assert (os.stat(path).st_ino, os.stat(path).st_mtime_ns) == (st.st_ino, st.st_mtime_ns)
    assert fsio.version_token(str(path)) != before
    assert fsio.version_token(str(path)) == fsio.version_token(str(path))
    assert fsio.version_token(str(tmp_path / "none.json")) is None
