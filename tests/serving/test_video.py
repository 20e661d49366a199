"""Video files (serving/video.py): H.264 MP4 and VP8 WebM that OpenCV decodes, atomically."""

from __future__ import annotations

import subprocess

import cv2
import imageio_ffmpeg
import numpy as np
import pytest
from video_frames import decode

from serving.video import VideoError, VideoWriter, contact_sheet, write_png

SIZE = (160, 96)


def frames(n: int) -> list[np.ndarray]:
    out = []
    for k in range(n):
        f = np.full((SIZE[1], SIZE[0], 3), 40, np.uint8)
        cv2.rectangle(f, (10 + 5 * k, 20), (40 + 5 * k, 60), (0, 200, 0), -1)
        out.append(f)
    return out


@pytest.mark.parametrize("ext", [".mp4", ".webm"])
def test_written_video_decodes_frame_for_frame(tmp_path, ext):
    path = tmp_path / f"v{ext}"
    src = frames(15)
    with VideoWriter(path, SIZE, fps=10) as video:
        for f in src:
            video.write(f)
    got = decode(path)
    assert len(got) == 15 and got[0].shape == (SIZE[1], SIZE[0], 3)
    for a, b in zip(src, got, strict=True):  # lossy, but the moving box is where it was
        assert np.abs(a.astype(int) - b.astype(int)).mean() < 6
    assert cv2.VideoCapture(str(path)).get(cv2.CAP_PROP_FPS) == pytest.approx(10)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_mp4_is_h264_for_browsers(tmp_path):
    path = tmp_path / "v.mp4"
    with VideoWriter(path, SIZE) as video:
        for f in frames(3):
            video.write(f)
    # ffmpeg -i prints the streams: H.264 in yuv420p is what every browser decodes.
    probe = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
        capture_output=True,
        text=True,
    )
    assert "Video: h264" in probe.stderr and "yuv420p" in probe.stderr, probe.stderr
    # +faststart: the index (moov) comes before the data (mdat), so playback starts at once.
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")


def test_webm_is_vp8_written_without_a_word_on_stderr(tmp_path, capfd):
    """Issue 20, item 15: OpenCV's writer printed FFmpeg's ``tag 0x30385056/'VP80' is not
    supported`` on every valid WebM it wrote."""
    path = tmp_path / "v.webm"
    with VideoWriter(path, SIZE) as video:
        for f in frames(3):
            video.write(f)
    assert capfd.readouterr().err == ""
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"VP80"


def test_a_failed_write_leaves_no_file(tmp_path):
    path = tmp_path / "v.webm"
    with pytest.raises(ValueError, match="not"):
        with VideoWriter(path, SIZE) as video:
            video.write(frames(1)[0])
            video.write(np.zeros((10, 10, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "path, size, match", [("v.avi", SIZE, "mp4 or .webm"), ("v.mp4", (161, 96), "even")]
)
def test_bad_requests_are_refused(tmp_path, path, size, match):
    with pytest.raises(VideoError, match=match):
        VideoWriter(tmp_path / path, size)


def test_contact_sheet_and_png(tmp_path):
    src = frames(5)
    sheet = contact_sheet(src, columns=2, scale=0.5)
    assert sheet.shape == (3 * 48, 2 * 80, 3)
    assert (sheet[2 * 48 :, 80:] == 255).all()  # the missing sixth is white
    write_png(tmp_path / "s.png", sheet)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "s.png")), sheet)
