"""A store on object storage, against a real local S3 server (moto_server) and a local GCS
emulator (gcp-storage-emulator), from the same code: a bucket that does not exist is a user's
mistake (one line, exit 2), a dataset is written there byte for byte as it is written locally,
and fsio's conditional writes (the registry's and the lease's compare-and-swap) behave as
stated, as far as each server enforces them."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from object_storage import BACKENDS, bucket_server, needs_the_refusal

from drivecast.cli import main
from feature_store import fsio

# It starts a local S3 server and a GCS emulator (~1.5 s of CPU each, and the clients'
# imports): make test runs it, make test-fast does not.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", params=BACKENDS)
def server(request, tmp_path_factory):
    log = str(tmp_path_factory.mktemp(request.param) / "server.log")
    yield from bucket_server(request.param, log)


@pytest.mark.parametrize(
    "argv",
    [
        ["sql", "SELECT count(*) FROM frames"],
        ["dataset", "build"],
        ["train", "--quick"],
        ["evaluate"],
    ],
    ids=lambda a: a[0],
)
def test_a_store_in_a_missing_bucket_is_one_line_and_exit_2(server, argv, capsys):
    """It was exit 1 and "error: FileNotFoundError: The specified bucket does not exist"
    (sql: a DuckDB error quoting its query), as for a bug of ours."""
    store = f"{server.scheme}://no-such-bucket-for-drivecast/store"
    code = main([*argv, "--store", store])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"no bucket {server.scheme}://no-such-bucket-for" in err
    assert "Traceback" not in err and "FileNotFoundError" not in err


def test_an_existing_bucket_is_no_problem(server):
    bucket = server.bucket()
    assert fsio.bucket_problem(f"{bucket}/store") is None
    assert fsio.bucket_problem("/a/local/store") is None


def test_a_dataset_there_has_the_bytes_of_a_local_one(server, tmp_path):
    from feature_store import datasets
    from feature_store.recipes import DATASET_SPLITS

    rng = np.random.default_rng(0)
    arrays = {
        (split, a): rng.standard_normal((3, 2)).astype(np.float32)
        for split in DATASET_SPLITS
        for a in datasets.ARRAYS
    }
    keys = pa.table({"segment": ["s"], "timestamp_micros": [1]})
    manifest = {"id": "d", "n": 3}
    local = str(tmp_path / "datasets" / "d")
    remote = f"{server.bucket()}/datasets/d"
    for final in (local, remote):
        datasets._write(final, manifest, arrays, keys, force=False)
    names = [fsio.relpath(p, local) for p in fsio.find(local)]
    assert sorted(names) == sorted(fsio.relpath(p, remote) for p in fsio.find(remote))
    assert datasets.MANIFEST in names and len(names) == 2 + len(DATASET_SPLITS) * len(
        datasets.ARRAYS
    )
    for name in names:
        assert fsio.read_bytes(fsio.join(local, name)) == fsio.read_bytes(fsio.join(remote, name))


def test_a_replace_if_match_the_current_token_replaces_and_makes_a_new_one(server):
    """The winner's half of the compare-and-swap: an exclusive create, then a replace on the
    token read (S3's ETag, GCS's generation), which the server takes and answers with a new
    token: the champion's first promotion, then every later one."""
    path = f"{server.bucket()}/_aliases/champion.json"
    fsio.write_bytes(path, b"v1", exclusive=True)
    first = fsio.read_versioned(path)
    assert first is not None and first[0] == b"v1"
    fsio.write_bytes(path, b"v2", if_match=first[1])
    assert fsio.read_versioned(path)[0] == b"v2" and fsio.version_token(path) != first[1]


def test_an_exclusive_create_of_an_existing_object_is_refused(server, request):
    """The claim of a version number, the ETL's lease: a second create of one name fails."""
    path = f"{server.bucket()}/nn/v0001.claim"
    needs_the_refusal(path, request)
    fsio.write_bytes(path, b"mine", exclusive=True)
    with pytest.raises(FileExistsError):
        fsio.write_bytes(path, b"theirs", exclusive=True)
    assert fsio.read_bytes(path) == b"mine"


def test_a_replace_on_a_stale_token_is_a_conflict(server, request):
    """The loser's half: a replace on a token that another write made stale, or on an object
    that went, is a Conflict and leaves the object as the other writer left it."""
    path = f"{server.bucket()}/_aliases/champion.json"
    needs_the_refusal(path, request)
    fsio.write_bytes(path, b"v1", exclusive=True)
    stale = fsio.version_token(path)
    fsio.write_bytes(path, b"theirs", if_match=stale)
    with pytest.raises(fsio.Conflict):
        fsio.write_bytes(path, b"mine", if_match=stale)
    assert fsio.read_bytes(path) == b"theirs"
