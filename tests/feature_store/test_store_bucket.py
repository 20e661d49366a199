"""A store on object storage, against a real local S3 server (moto_server): a bucket that does
not exist is a user's mistake (one line, exit 2), and a dataset is written there byte for byte
as it is written locally."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from drivecast.cli import main
from tests.helpers.s3_server import moto_server

# It starts a local S3 server (moto_server, ~1.5 s of CPU and boto's imports): make test runs
# it, make test-fast does not.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    yield from moto_server(str(tmp_path_factory.mktemp("moto") / "moto.log"))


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
def test_a_store_in_a_missing_bucket_is_one_line_and_exit_2(s3, argv, capsys):
    """It was exit 1 and "error: FileNotFoundError: The specified bucket does not exist"
    (sql: a DuckDB error quoting its query), as for a bug of ours."""
    store = "s3://no-such-bucket-for-drivecast/store"
    code = main([*argv, "--store", store])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "no bucket s3://no-such-bucket-for-drivecast" in err
    assert "Traceback" not in err and "FileNotFoundError" not in err


def test_an_existing_bucket_is_no_problem(s3):
    from feature_store import fsio

    bucket = s3.bucket()
    assert fsio.bucket_problem(f"{bucket}/store") is None
    assert fsio.bucket_problem("/a/local/store") is None


def test_a_dataset_on_s3_has_the_bytes_of_a_local_one(s3, tmp_path):
    from feature_store import datasets, fsio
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
    remote = f"{s3.bucket()}/datasets/d"
    for final in (local, remote):
        datasets._write(final, manifest, arrays, keys, force=False)
    names = [fsio.relpath(p, local) for p in fsio.find(local)]
    assert sorted(names) == sorted(fsio.relpath(p, remote) for p in fsio.find(remote))
    assert datasets.MANIFEST in names and len(names) == 2 + len(DATASET_SPLITS) * len(
        datasets.ARRAYS
    )
    for name in names:
        assert fsio.read_bytes(fsio.join(local, name)) == fsio.read_bytes(fsio.join(remote, name))
