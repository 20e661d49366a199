"""The Waymo car: its size, where it starts on the road, and its pose."""

from __future__ import annotations

import math

import numpy as np

EGO_START_S_M = 200.0
# The Waymo car (a Chrysler Pacifica): box size, and its centre ahead of the vehicle-frame
# origin, which Waymo puts on the ground under the rear axle.
EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M = 5.2, 2.0, 1.8
EGO_CENTER_AHEAD_M = 1.6
EGO_ID = "__ego__"


def ego_pose(center_xy: np.ndarray, heading_rad: float) -> np.ndarray:
    """The 4x4 vehicle-to-global transform of the Waymo car whose box centre is at
    ``center_xy`` (global, m) with yaw ``heading_rad``; the origin is under the rear axle."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[0, 3] = center_xy[0] - EGO_CENTER_AHEAD_M * c
    pose[1, 3] = center_xy[1] - EGO_CENTER_AHEAD_M * s
    return pose
