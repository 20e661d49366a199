"""The ETL's regions (``--regions``): cut from the full-size images with the store's own boxes,
one decode per image, absent where there is no box, and reruns as for every table."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from feature_store import regions as geometry
from feature_store.camera import box_corners
from feature_store.catalog import connect, query
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.embedding.decode import decode_reduced, image_sha256
from pipelines.synthetic.cameras import camera_spec
from pipelines.synthetic.render import project_to_image
from pipelines.synthetic.world import simulate_segment
from pipelines.synthetic.writer import read_truth, segment_seed, write_world
from pipelines.waymo.reader import read_frames
from pipelines.waymo.records import camera_images
from pipelines.waymo.sources import list_sources
from tests.pipelines.conftest import store_files

# Seed 3's training tar: a light_change segment without a lead and a stop_and_go one with it;
# FRONT at the camera world's 480 px, so crops come from more pixels than the 224 px preview.
CAMERA_WORLD = dict(tars=2, segments_per_tar=2, frames=30, seed=3, image_width=480,
                    cameras="FRONT")  # fmt: skip
REGIONS = list(geometry.REGIONS)  # lead, ahead, next_left, next_right


def config(world: Path, store: Path, **kw) -> ETLConfig:
    return ETLConfig(input=[str(world / "*.tar")], store=str(store), cameras="none", **kw)


def rows(store: Path, sql: str) -> list[tuple]:
    return connect(str(store)).execute(sql).fetchall()


REGION_ROWS = "SELECT * FROM regions ORDER BY segment, frame_index, region"
IMAGE_ROWS = "SELECT * FROM images ORDER BY segment, frame_index, camera"


@pytest.fixture(scope="module")
def camera_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("camera_world")
    write_world(out, splits=("training",), **CAMERA_WORLD)
    return out


@pytest.fixture(scope="module")
def regions_store(camera_world, tmp_path_factory):
    """The camera world with regions, and how often each image's bytes were decoded."""
    store = tmp_path_factory.mktemp("regions_store")
    decodes: Counter[str] = Counter()

    def counted(data, *args, **kwargs):
        decodes[image_sha256(data)] += 1
        return decode_reduced(data, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("pipelines.previews.decode_reduced", counted)
        summary = etl.run(config(camera_world, store, regions=REGIONS))
    assert summary.complete
    return store, decodes


def front_jpegs(world: Path) -> dict[tuple[str, int], bytes]:
    """(segment, timestamp) -> the FRONT JPEG of every frame of the world's tars."""
    out = {}
    for source in list_sources(str(world / "*.tar")):
        for _, frame in read_frames(source):
            for camera, jpeg in camera_images(frame):
                if camera == "FRONT":
                    out[(frame.context.name, frame.timestamp_micros)] = jpeg
    return out


@pytest.mark.slow
def test_regions_are_the_stores_boxes_cut_from_the_full_size_image(regions_store, camera_world):
    store, decodes = regions_store
    con = connect(str(store))
    jpegs = front_jpegs(camera_world)
    assert decodes == Counter(image_sha256(j) for j in jpegs.values())  # one decode each
    got = con.execute(
        "SELECT segment, timestamp_micros, frame_index, region, image_sha256, x0, y0, x1, y1, "
        "width, height, jpeg FROM regions ORDER BY segment, frame_index, region"
    ).fetchall()
    assert {r[3] for r in got} == set(REGIONS)
    for seg in {r[0] for r in got}:
        where = f"WHERE segment = '{seg}'"
        frames = query(str(store), f"SELECT * FROM frames {where} ORDER BY frame_index")
        boxes = query(str(store), f"SELECT * FROM camera_boxes {where}")
        cals = query(str(store), f"SELECT * FROM calibrations {where}")
        want = geometry.region_boxes(
            "FRONT", tuple(REGIONS), frames.to_pydict(), boxes.to_pydict(), cals.to_pydict()
        )
        mine = [r for r in got if r[0] == seg]
        for region in REGIONS:
            kept = {r[2]: r for r in mine if r[3] == region}
            has_box = ~np.isnan(want[region][:, 0])
            assert set(kept) == set(np.flatnonzero(has_box)), (seg, region)
            for f, r in kept.items():
                assert list(r[5:9]) == want[region][f].tolist()
                size = geometry.REGIONS[region]
                assert (r[9], r[10]) == (size.width_px, size.height_px)
                crop = cv2.imdecode(np.frombuffer(r[11], np.uint8), cv2.IMREAD_COLOR)
                assert crop.shape == (size.height_px, size.width_px, 3)
                full = cv2.imdecode(np.frombuffer(jpegs[(seg, r[1])], np.uint8), 1)
                assert image_sha256(jpegs[(seg, r[1])]) == r[4]
                x0, y0, x1, y1 = r[5:9]
                ref = cv2.resize(full[y0:y1, x0:x1], crop.shape[1::-1],
                                 interpolation=cv2.INTER_LINEAR)  # fmt: skip
                assert np.abs(crop.astype(int) - ref).mean() < 6, "not the full image's pixels"


@pytest.mark.slow
def test_frames_without_a_front_car_have_no_lead_crop_and_every_frame_its_bands(
    regions_store, camera_world
):
    store, _ = regions_store
    lead = dict(rows(store, "SELECT segment, count(*) FROM regions WHERE region = 'lead' "
                            "GROUP BY 1"))  # fmt: skip
    truth = read_truth(camera_world).to_pydict()
    scenario = dict(zip(truth["segment"], truth["scenario"], strict=True))
    no_front = rows(store, "SELECT segment FROM frames GROUP BY 1 HAVING max(front_id) = ''")
    assert no_front, "the world should have a segment without a front car"
    for (seg,) in no_front:
        assert seg not in lead, seg
    followed = [s for s, name in scenario.items() if name == "stop_and_go"]
    assert followed and all(lead.get(s, 0) >= 25 for s in followed), lead
    unmatched = rows(store, "SELECT count(*) FROM regions r JOIN frames f USING (segment, "
                            "frame_index) WHERE r.region = 'lead' AND f.front_id = ''")  # fmt: skip
    assert unmatched == [(0,)]
    bands = rows(store, "SELECT region, count(*) FROM regions WHERE region <> 'lead' GROUP BY 1")
    n_frames = rows(store, "SELECT count(*) FROM frames")[0][0]
    assert sorted(bands) == [(r, n_frames) for r in sorted(REGIONS) if r != "lead"]


@pytest.mark.slow
def test_previews_are_the_same_with_regions_and_reruns_add_and_remove_them(
    regions_store, camera_world, tmp_path
):
    reference, _ = regions_store
    store = tmp_path / "store"
    etl.run(config(camera_world, store))
    assert rows(store, "SELECT count(*) FROM regions") == [(0,)]
    assert rows(store, IMAGE_ROWS) == rows(reference, IMAGE_ROWS)  # one decode, same bytes
    summary = etl.run(config(camera_world, store, regions=[*reversed(REGIONS), "lead"]))
    assert len(summary.plan.to_process) == 4  # regions decide the store: the segments redone
    assert rows(store, REGION_ROWS) == rows(reference, REGION_ROWS)
    before = store_files(store)
    again = etl.run(config(camera_world, store, regions=REGIONS))
    assert again.plan.nothing_to_do and store_files(store) == before
    etl.run(config(camera_world, store, regions="none"))
    assert rows(store, "SELECT count(*) FROM regions") == [(0,)]
    assert not [p for p in store_files(store) if p.startswith("regions/")]


@pytest.mark.slow
def test_a_killed_run_with_regions_resumes_to_the_same_store(regions_store, camera_world, tmp_path):
    reference, _ = regions_store
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "drivecast", "etl", "--input", str(camera_world / "*.tar"),
           "--store", str(store), "--cameras", "none", "--regions", ",".join(REGIONS)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (store / "regions").is_dir() and any((store / "regions").rglob("*.parquet")):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cfg = config(camera_world, store, regions=REGIONS)
    done_before = len(etl.plan(cfg).done)
    assert done_before < 4, "the run finished before it could be killed"
    summary = etl.run(cfg)
    assert summary.complete and len(summary.plan.to_process) == 4 - done_before
    assert rows(store, REGION_ROWS) == rows(reference, REGION_ROWS)
    assert rows(store, IMAGE_ROWS) == rows(reference, IMAGE_ROWS)
    assert not [p for p in store_files(store) if ".tmp-" in p]


def test_the_regions_flag_reaches_the_config_and_a_wrong_one_is_one_line(tmp_path, capsys):
    from drivecast.cli import build_parser, main
    from pipelines.etl_cli import config_from_args

    def parsed(*flags: str) -> ETLConfig:
        return config_from_args(build_parser("etl").parse_args(["etl", "--input", "x", *flags]))

    assert parsed().regions == []
    assert parsed("--regions", "ahead,lead").regions == ["lead", "ahead"]
    assert parsed("--regions", "none").regions == []
    assert parsed().features_hash() != parsed("--regions", "lead").features_hash()
    args = ["etl", "--input", str(tmp_path / "x.tar"), "--store", str(tmp_path / "s"),
            "--regions", "lead,lanes"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "regions" in err[0], err


def simulated(world: dict, tar_index: int, index: int):
    """A segment of a written world simulated again (the writer's seeding): its truth."""
    sim_seed, _ = segment_seed(world["seed"], "training", tar_index, index).spawn(2)
    return simulate_segment(sim_seed, world["frames"])


@pytest.mark.slow
def test_the_stored_crops_hold_the_truths_lead_car_and_lights(regions_store):
    """With the store's own inputs (noisy labels, the path curvature estimated from poses):
    the renderer's projection of the lead car's box lies in its lead crop wherever the
    corrected detector found the truth's lead, and each signal head 60-160 m out near the path
    lies in the ahead band."""
    store, _ = regions_store
    spec = camera_spec("FRONT", CAMERA_WORLD["image_width"])
    boxes = {
        (seg, f, region): (x0, y0, x1, y1)
        for seg, f, region, x0, y0, x1, y1 in rows(
            store, "SELECT segment, frame_index, region, x0, y0, x1, y1 FROM regions"
        )
    }
    covered, heads = [], 0
    for tar_index in range(CAMERA_WORLD["tars"]):
        for index in range(CAMERA_WORLD["segments_per_tar"]):
            seg = simulated(CAMERA_WORLD, tar_index, index)
            name = seg.context_name
            front = rows(store, f"SELECT front_id, path_curvature_per_m FROM frames WHERE "
                                f"segment = '{name}' ORDER BY frame_index")  # fmt: skip
            assert len(front) == len(seg.frames)
            for f, frame in enumerate(seg.frames):
                lead = seg.truth.lead_id[f]
                if lead and front[f][0] == lead:
                    car = next(a for a in frame.actors if a.id == lead)
                    corners = box_corners(car.center[None],
                                          [[car.length_m, car.width_m, car.height_m]],
                                          np.array([car.heading_rad]))[0]  # fmt: skip
                    uv, _ = project_to_image(spec, frame.ego_pose, corners)
                    lo = np.clip(uv.min(axis=0), 0, [spec.width, spec.height])
                    hi = np.clip(uv.max(axis=0), 0, [spec.width, spec.height])
                    x0, y0, x1, y1 = boxes[(name, f, "lead")]
                    inter = np.clip(np.minimum(hi, [x1, y1]) - np.maximum(lo, [x0, y0]), 0, None)
                    covered.append(inter.prod() / (hi - lo).prod())
                inv = np.linalg.inv(frame.ego_pose)
                band = geometry.AHEAD.band
                for light in frame.lights:
                    x, y, _ = (inv @ np.r_[light.position, 1.0])[:3]
                    off = abs(y - 0.5 * front[f][1] * x * x)
                    if not (band.s_m[0] <= x <= band.s_m[1] and off <= band.d_m[1] - 1.0):
                        continue
                    uv, _ = project_to_image(spec, frame.ego_pose, light.position[None])
                    u, v = uv[0]
                    x0, y0, x1, y1 = boxes[(name, f, "ahead")]
                    assert x0 <= u <= x1 and y0 <= v <= y1, (name, f, x)
                    heads += 1
    # The labels' noise (their centres off by up to a few pixels here) can put a sliver of
    # the car beyond the 15 % padding: nearly every box is wholly in, none is mostly out.
    covered = np.array(covered)
    assert len(covered) >= 40 and heads >= 20, (len(covered), heads)
    assert covered.min() >= 0.9 and np.mean(covered == 1.0) >= 0.9, covered


@pytest.mark.slow
def test_an_embedded_front_gets_the_same_regions_and_previews(
    regions_store, camera_world, tmp_path
):
    """FRONT embedded: the embedding stage makes its previews, the segment stage still cuts
    its regions (a second decode of the image, the embedding's reduced one aside)."""
    reference, _ = regions_store
    store = tmp_path / "store"
    embed = dict(cameras="FRONT", embedding_model="resnet18", weights="random", batch_size=8)
    cfg = ETLConfig(input=[str(camera_world / "*.tar")], store=str(store), regions=REGIONS,
                    **embed)  # fmt: skip
    assert etl.run(cfg).complete
    assert rows(store, REGION_ROWS) == rows(reference, REGION_ROWS)
    assert rows(store, IMAGE_ROWS) == rows(reference, IMAGE_ROWS)
    whole = "SELECT count(*) FROM embeddings WHERE camera = 'FRONT'"
    assert rows(store, whole) == [(4 * CAMERA_WORLD["frames"],)]
    # With an embedding model the crops are embedded too (tests/pipelines/test_region_embed.py).
    crops = "SELECT count(*) FROM embeddings WHERE camera LIKE 'FRONT.%'"
    assert rows(store, crops) == rows(store, "SELECT count(*) FROM regions")


def test_an_image_that_does_not_decode_costs_only_its_own_regions(camera_world, inputs, tmp_path):
    (name, data), *_ = inputs.members(camera_world / "training_0000.tar")
    frames = inputs.frames(data)
    jpeg = frames[3].images[0].image
    frames[3].images[0].image = jpeg[: len(jpeg) // 2]  # truncated: no end-of-image marker
    source = inputs.segment_file(tmp_path / "in", frames[0].context.name, frames)
    store = tmp_path / "store"
    summary = etl.run(ETLConfig(input=[str(source)], store=str(store), cameras="none",
                                regions=REGIONS))  # fmt: skip
    assert summary.complete
    letters = rows(store, "SELECT record_index, stage FROM dead_letters")
    assert letters == [(3, "images")]
    assert rows(store, "SELECT status FROM ledger") == [("partial",)]
    kept = rows(store, "SELECT DISTINCT frame_index FROM regions WHERE region = 'ahead' ORDER BY 1")
    assert [f for (f,) in kept] == [f for f in range(len(frames)) if f != 3]
    assert rows(store, "SELECT count(*) FROM images WHERE frame_index = 3") == [(0,)]
