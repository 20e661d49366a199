"""``drivecast visualize``: the paper's video of a segment, from a store the ETL wrote."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from video_frames import decode

from drivecast.cli import main
from feature_store.catalog import connect
from pipelines import etl
from pipelines.config import ETLConfig
from pipelines.synthetic.writer import write_world
from serving import visualize as vz
from training.evaluate import Evaluation, write_predictions

N_FRAMES = 20


def green(px: np.ndarray) -> bool:
    b, g, r = (int(c) for c in px)
    return g > 140 and r < 110 and b < 110


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A one-camera store of two 20-frame segments (the ETL writes its camera tables)."""
    root = tmp_path_factory.mktemp("vis")
    write_world(root / "world", tars=1, segments_per_tar=1, frames=N_FRAMES, seed=5,
                image_width=320, cameras="FRONT")  # fmt: skip
    out = root / "store"
    etl.run(ETLConfig(input=[str(root / "world" / "*.tar")], store=str(out), cameras="none"))
    return out


@pytest.fixture(scope="module")
def segment(store):
    """The training segment, and a frame whose front car has a FRONT box."""
    with connect(str(store)) as con:
        (seg,) = con.execute(
            "SELECT segment FROM frames WHERE split = 'training' LIMIT 1"
        ).fetchone()
        row = con.execute(
            """SELECT f.frame_index, b.preview_x0, b.preview_y0, b.preview_x1, b.preview_y1,
                      i.preview_width
               FROM frames f
               JOIN camera_boxes b ON b.segment = f.segment AND b.frame_index = f.frame_index
                    AND b.label_id = f.front_id AND b.camera = 'FRONT'
               JOIN images i ON i.segment = f.segment AND i.frame_index = f.frame_index
               WHERE f.segment = ? AND f.front_found AND b.preview_x1 - b.preview_x0 > 8
               ORDER BY f.frame_index LIMIT 1""",
            [seg],
        ).fetchone()
    assert row is not None, "the test world has no front car with a box"
    return seg, row


@pytest.mark.slow
@pytest.mark.parametrize("ext", [".mp4", ".webm"])
def test_video_has_every_frame_and_the_front_cars_box(store, segment, tmp_path, capsys, ext):
    seg, (fi, x0, y0, x1, y1, pw) = segment
    out, png = tmp_path / f"v{ext}", tmp_path / "sheet.png"
    argv = ["visualize", "--segment", seg, "--store", str(store), "--out", str(out)]
    assert main(argv + (["--png", str(png)] if ext == ".mp4" else [])) == 0
    # The store's predictions view exists (empty: nothing evaluated on this store).
    assert "no predictions for this segment: true values only" in capsys.readouterr().err
    assert cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    decoded = decode(out)
    assert len(decoded) == N_FRAMES
    assert decoded[0].shape == (vz.SIZE[1], vz.SIZE[0], 3)
    # The corrected front car's box is drawn in green where camera_boxes puts it.
    s = vz.CAMERA_RECT[2] / pw
    frame = decoded[fi]
    left, top, right, bottom = (round(v * s) for v in (x0, y0, x1, y1))
    mid_x, mid_y = (left + right) // 2, (top + bottom) // 2
    for px in (frame[top, mid_x], frame[bottom, mid_x], frame[mid_y, left], frame[mid_y, right]):
        assert green(px), px
    inside = frame[top + 4 : bottom - 4, left + 4 : right - 4].reshape(-1, 3)
    assert not all(green(p) for p in inside)  # an outline, not a filled rectangle
    # The cursor moves with the frame: its column in the x-acceleration plot differs.
    assert not np.array_equal(decoded[0][:, 700:], decoded[-1][:, 700:])
    if ext == ".mp4":  # 12 of the frames, a third of their size, 4 a row
        assert cv2.imread(str(png)).shape == (3 * 240, 4 * 427, 3)


def _series(**kw) -> vz.SegmentSeries:
    n = 5
    jpeg = cv2.imencode(".jpg", np.full((149, 224, 3), 90, np.uint8))[1].tobytes()
    base = dict(
        segment="seg", camera="FRONT", frame_index=np.arange(n),
        timestamp_micros=np.arange(n) * 100_000, true={"x": np.zeros(n), "y": np.zeros(n)},
        target={"x": "accel_long_mps2", "y": "accel_lat_mps2"}, speed_mps=np.ones(n),
        gap_m=np.full(n, 20.0), front_id=["a"] * n, paper_front_id=["b"] * n,
        previews=[jpeg] * n, preview_size=(224, 149),
        boxes={(2, "a"): (20.0, 30.0, 60.0, 70.0), (2, "b"): (120.0, 30.0, 160.0, 70.0)},
        has_boxes=True,
    )  # fmt: skip
    return vz.SegmentSeries(**{**base, **kw})


def test_paper_pick_is_drawn_in_its_own_colour_when_it_differs():
    s = _series()
    static, axes = vz.background(s)
    frame = vz.render_frame(s, static, axes, 2)
    scale = vz.CAMERA_RECT[2] / 224
    assert tuple(frame[round(30 * scale), round(40 * scale)]) == vz.FRONT_BGR
    assert tuple(frame[round(30 * scale), round(140 * scale)]) == vz.PAPER_BGR
    same = _series(paper_front_id=["a"] * 5)
    frame = vz.render_frame(same, static, axes, 2)  # the plots do not depend on the picks
    assert tuple(frame[round(30 * scale), round(140 * scale)]) != vz.PAPER_BGR


def test_cursor_marks_the_current_frame():
    s = _series()
    static, axes = vz.background(s)
    x = axes["x"]
    for i in (0, 4):
        frame = vz.render_frame(s, static, axes, i)
        u, _ = x.px(i, 0.0)
        column = frame[round(x.top) + 5 : round(x.bottom) - 5, u]
        assert (np.abs(column.astype(int) - vz.CURSOR_BGR).sum(axis=1) < 60).mean() > 0.8


def _evaluate(store, seg, ts, windows):
    """Write each evaluation as ``drivecast evaluate`` does (training.evaluate: one file of
    the store's ``predictions`` table per model version). ``windows``: (model, version) ->
    (last observed frame, {target: [predicted at horizon 1, 2, ...]})."""
    for (model, version), (i, by_target) in windows.items():
        targets = list(by_target)
        pred = np.array([list(by_target.values())], np.float32).transpose(0, 2, 1)  # (1, P, K)
        ev = Evaluation(model=model, version=version, dataset_id="ds", target_names=targets,
                        pred=pred, true=np.zeros_like(pred), segment=np.array([seg], object),
                        timestamp_micros=np.array([ts[i]], np.int64),
                        frame_index=np.array([i], np.int32))  # fmt: skip
        write_predictions(str(store), ev)


@pytest.mark.slow
def test_predictions_of_horizon_1_are_drawn_at_the_frame_they_predict(store, segment, tmp_path):
    seg, _ = segment
    evaluated = tmp_path / "store"  # a copy: the module's store stays without predictions
    shutil.copytree(store, evaluated)
    with connect(str(evaluated)) as con:
        ts = con.execute(
            "SELECT timestamp_micros FROM frames WHERE segment = ? ORDER BY frame_index", [seg]
        ).fetchnumpy()["timestamp_micros"]
    x, y = "accel_long_mps2", "accel_lat_mps2"
    # (model, version) -> (last observed frame, target -> predicted at horizons 1, 2)
    _evaluate(evaluated, seg, ts, {("lstm", "1"): (9, {x: [0.5, 9.0], y: [-0.25, 7.0]}),
                                   ("lstm", "2"): (9, {x: [1.5]}),
                                   ("gru", "1"): (10, {x: [0.75]})})  # fmt: skip
    with connect(str(evaluated)) as con:
        s = vz.load_series(con, seg, model="lstm:1")
        assert s.model == "lstm:1" and s.notes == []
        assert np.flatnonzero(np.isfinite(s.predicted["x"])).tolist() == [10]
        assert s.predicted["x"][10] == 0.5 and s.predicted["y"][10] == -0.25
        assert vz.load_series(con, seg, model="lstm").model == "lstm:2"  # the newest version
        several = vz.load_series(con, seg)
        assert several.predicted is None and "several models (gru, lstm)" in several.notes[0]
        assert "no predictions of idm for" in vz.load_series(con, seg, model="idm").notes[0]
    static, axes = vz.background(s)
    frame = vz.render_frame(s, static, axes, 10)
    u, v = axes["x"].px(10, 0.5)
    assert np.abs(frame[v, u].astype(int) - vz.PRED_BGR).sum() < 60  # the predicted dot


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, message",
    [
        (["--segment", "nope", "--out", "x.mp4"], "segment 'nope' is not in the store"),
        (["--out", "x.gif"], "--out must end in .mp4 or .webm"),
        ([], "give --out FILE.mp4 and/or --png FILE.png"),
        (["--camera", "SIDE_LEFT", "--out", "x.mp4"], "no SIDE_LEFT images (cameras: FRONT)"),
        (["--model", "lstm:", "--out", "x.mp4"], "--model must be NAME or NAME:VERSION"),
    ],
)  # fmt: skip
def test_a_users_mistake_is_one_line_and_exit_2(store, segment, tmp_path, capsys, args, message):
    seg, _ = segment
    argv = ["visualize", "--segment", seg, "--store", str(store), *args]
    argv = [str(tmp_path / a) if a.startswith("x.") else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_a_missing_store_is_named(tmp_path, capsys):
    argv = ["visualize", "--segment", "s", "--store", str(tmp_path / "none"), "--out", "x.mp4"]
    assert main(argv) == 2
    assert "does not exist" in capsys.readouterr().err
