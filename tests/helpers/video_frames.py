"""Decoding videos in tests (tests/helpers is on pytest's pythonpath)."""

from __future__ import annotations

import cv2
import numpy as np


def decode(path) -> list[np.ndarray]:
    """Every frame of the video at ``path`` as OpenCV decodes it (BGR)."""
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.append(frame)
    cap.release()
    return out
