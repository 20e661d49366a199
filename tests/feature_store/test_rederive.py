"""Features re-derived from the store equal the ETL's, and another tolerance needs no tars."""

from __future__ import annotations

import numpy as np
import pytest

from feature_store.catalog import connect
from feature_store.features import FeatureParams
from feature_store.rederive import rederive
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    world = tmp_path_factory.mktemp("w")
    write_world(world, tars=1, segments_per_tar=1, frames=30, image_width=96, seed=3)
    store = tmp_path_factory.mktemp("store")
    etl.run(ETLConfig(input=[str(world / "*.tar")], store=str(store), cameras="none"))
    return str(store)


def test_rederived_columns_equal_the_etl_frames(store):
    con = connect(store)
    for (segment,) in con.execute("SELECT DISTINCT segment FROM frames").fetchall():
        got = rederive(con, segment, FeatureParams(tolerance_m=1.0))
        stored = con.execute(
            "SELECT * FROM frames WHERE segment = ? ORDER BY frame_index", [segment]
        ).fetchnumpy()
        for name, values in got.items():
            np.testing.assert_array_equal(np.asarray(stored[name]), values, err_msg=name)


def test_a_wider_tolerance_finds_at_least_as_many_front_cars(store):
    con = connect(store)
    segment = con.execute("SELECT min(segment) FROM frames").fetchall()[0][0]
    narrow = rederive(con, segment, FeatureParams(tolerance_m=0.0))["paper_front_found"]
    wide = rederive(con, segment, FeatureParams(tolerance_m=2.0))["paper_front_found"]
    assert wide.sum() >= narrow.sum() and np.all(wide[narrow])
