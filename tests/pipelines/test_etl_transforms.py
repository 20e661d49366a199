"""The ETL's composite transforms through TestPipeline, and segments of unusual shape."""

from __future__ import annotations

import io
import tarfile

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions
from apache_beam.testing.test_pipeline import TestPipeline as BeamTestPipeline
from apache_beam.testing.util import assert_that, equal_to

from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.stages import EmbedImages, ExtractSegments
from pipelines.synthetic.writer import write_world
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName, Frame
from pipelines.waymo.sources import list_sources
from pipelines.waymo.tfrecord import TFRecordWriter, iter_records
from pipelines.work_items import EmbedUnit, SegmentWork

pytestmark = pytest.mark.slow

IN_PROCESS = PipelineOptions(["--runner=FnApiRunner"])


def _cfg(inputs, store, **kw) -> ETLConfig:
    return ETLConfig(input=[str(i) for i in inputs], store=str(store), **kw)


def test_extract_segments_outcomes_and_embedding_units(small_world, tmp_path):
    sources = list_sources(str(small_world / "*.tar"))
    cfg = _cfg([small_world / "*.tar"], tmp_path / "store", cameras="FRONT")
    work = [SegmentWork(s) for s in sources]
    with BeamTestPipeline(options=IN_PROCESS) as p:
        out = p | beam.Create(work) | ExtractSegments(etl.stage_config(cfg), ["FRONT"])
        summary = out.outcomes | "Counts" >> beam.Map(
            lambda o: (o.status, o.n_frames, o.n_images, o.n_dead_letters)
        )
        assert_that(summary, equal_to([("ok", 24, 120, 0)] * 4), label="outcomes")
        units = out["embed"] | "Unit" >> beam.Map(lambda u: (u.source.display, u.camera))
        assert_that(units, equal_to([(s.display, "FRONT") for s in sources]), label="units")


def test_embed_images_transform_writes_vectors(small_world, tmp_path):
    store = tmp_path / "store"
    source = list_sources(str(small_world / "training_0000.tar"))[0]
    etl.run(_cfg([source.path], store, cameras="none"))
    segment = connect(str(store)).execute("SELECT min(segment) FROM frames").fetchall()[0][0]
    units = [EmbedUnit(source, segment, "FRONT")]
    cfg = _cfg([source.path], store, cameras="FRONT", embedding_model="resnet18", weights="random")
    spec = {"model": "resnet18", "weights": "random", "seed": 0}
    with BeamTestPipeline(options=IN_PROCESS) as p:
        done = p | beam.Create(units) | EmbedImages(spec, cfg.store, 8)
        counts = done | beam.Map(lambda o: (o.segment, o.camera, o.n_images, o.n_embedded))
        assert_that(counts, equal_to([(segment, "FRONT", 24, 24)]))
    n = connect(str(store)).execute("SELECT count(*) FROM embeddings").fetchall()[0][0]
    assert n == 24


def test_single_frame_segment(tmp_path):
    write_world(tmp_path / "w", tars=1, segments_per_tar=1, frames=1, image_width=96)
    store = tmp_path / "store"
    etl.run(_cfg([tmp_path / "w" / "*.tar"], store, cameras="none"))
    rows = connect(str(store)).execute("SELECT frame_index, ax, ay, dt_s FROM frames").fetchall()
    assert rows == [(0, 0.0, 0.0, 0.0)] * 2  # one training and one validation segment


def _rewrite_member(world, out, edit) -> None:
    """A copy of the world's training tar with each Frame passed through ``edit``."""
    with tarfile.open(world / "training_0000.tar") as src, tarfile.open(out, "w") as dst:
        for m in src.getmembers():
            buf = io.BytesIO()
            writer = TFRecordWriter(buf)
            for i, rec in enumerate(iter_records(src.extractfile(m), m.name)):
                frame = Frame.FromString(rec)
                edit(i, frame)
                writer.write(frame.SerializeToString())
            info = tarfile.TarInfo(m.name)
            info.size = buf.tell()
            buf.seek(0)
            dst.addfile(info, buf)


def test_segment_with_a_camera_missing(small_world, tmp_path):
    front, side = CameraName.Name.Value("FRONT"), CameraName.Name.Value("SIDE_LEFT")

    def edit(i: int, frame: Frame) -> None:
        keep = [im for im in frame.images if im.name != side and not (i == 5 and im.name == front)]
        del frame.images[:]
        frame.images.extend(keep)

    tar = tmp_path / "training_0000.tar"
    _rewrite_member(small_world, tar, edit)
    store = tmp_path / "store"
    etl.run(_cfg([tar], store, cameras="all", embedding_model="resnet18", weights="random"))
    con = connect(str(store))
    cams = dict(con.execute("SELECT camera, count(*) FROM images GROUP BY 1").fetchall())
    assert "SIDE_LEFT" not in cams and cams["FRONT"] == 2 * 23 and cams["SIDE_RIGHT"] == 48
    emb = dict(con.execute("SELECT camera, count(*) FROM embeddings GROUP BY 1").fetchall())
    assert emb["FRONT"] == 46 and "SIDE_LEFT" not in emb
    # frame 5 lost its FRONT image; its own velocity comes from another camera, by name
    vx = con.execute("SELECT vx FROM frames WHERE frame_index = 5").fetchall()
    assert len(vx) == 2 and all(np.isfinite(v[0]) and v[0] != 0.0 for v in vx)
    assert con.execute("SELECT count(*) FROM dead_letters").fetchall()[0][0] == 0
