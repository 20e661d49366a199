"""Camera rig of the synthetic world: the five Waymo perception cameras.

Waymo's camera frame has x along the optical axis (forward), y left, z up, like the vehicle
frame; a point (x, y, z) in the camera frame projects to pixel
``u = c_u - f_u * y / x``, ``v = c_v - f_v * z / x`` (no distortion here). The extrinsic maps the
camera frame to the vehicle frame. Full-resolution sizes are the real ones (FRONT, FRONT_LEFT,
FRONT_RIGHT 1920x1280; SIDE_LEFT, SIDE_RIGHT 1920x886); images are rendered scaled to a chosen
width with the intrinsics scaled to match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from feature_store.schema import CAMERAS
from pipelines.waymo.protos.drivecast_waymo_pb2 import CameraName

# Camera names and their enum values (CameraName.Name in the proto), in enum order.
CAMERA_IDS: dict[str, int] = {name: CameraName.Name.Value(name) for name in CAMERAS}
CAMERA_NAMES: dict[int, str] = {v: k for k, v in CAMERA_IDS.items()}

FULL_WIDTH = 1920
FULL_HEIGHT = {
    "FRONT": 1280,
    "FRONT_LEFT": 1280,
    "FRONT_RIGHT": 1280,
    "SIDE_LEFT": 886,
    "SIDE_RIGHT": 886,
}
# Yaw of each camera's optical axis from the vehicle's +x axis (radians, left positive).
CAMERA_YAW_RAD = {
    "FRONT": 0.0,
    "FRONT_LEFT": math.radians(45.0),
    "FRONT_RIGHT": math.radians(-45.0),
    "SIDE_LEFT": math.radians(90.0),
    "SIDE_RIGHT": math.radians(-90.0),
}
# Mounting position in the vehicle frame (metres); the roof rig of a Waymo car is ~2.1 m up.
CAMERA_POSITION_M = {
    "FRONT": (1.5, 0.0, 2.1),
    "FRONT_LEFT": (1.5, 0.1, 2.1),
    "FRONT_RIGHT": (1.5, -0.1, 2.1),
    "SIDE_LEFT": (1.2, 0.2, 2.1),
    "SIDE_RIGHT": (1.2, -0.2, 2.1),
}
FOCAL_FULL_PX = 2055.0  # close to the real cameras' focal length at 1920 px width


@dataclass(frozen=True)
class CameraSpec:
    """One camera at a rendered size: pinhole intrinsics and camera-to-vehicle extrinsic."""

    name: str
    width: int
    height: int
    f_u: float
    f_v: float
    c_u: float
    c_v: float
    extrinsic: np.ndarray  # (4, 4) camera frame -> vehicle frame

    @property
    def camera_id(self) -> int:
        return CAMERA_IDS[self.name]

    @property
    def intrinsic(self) -> list[float]:
        """Waymo's 9 intrinsics: f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 (no distortion)."""
        return [self.f_u, self.f_v, self.c_u, self.c_v, 0.0, 0.0, 0.0, 0.0, 0.0]


def camera_spec(name: str, width: int) -> CameraSpec:
    """The camera ``name`` rendered ``width`` pixels wide, keeping the real aspect ratio."""
    scale = width / FULL_WIDTH
    height = int(round(FULL_HEIGHT[name] * scale))
    yaw = CAMERA_YAW_RAD[name]
    c, s = math.cos(yaw), math.sin(yaw)
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    extrinsic[:3, 3] = CAMERA_POSITION_M[name]
    f = FOCAL_FULL_PX * scale
    return CameraSpec(name, width, height, f, f, width / 2.0, height / 2.0, extrinsic)


def camera_rig(width: int, cameras: str = "all") -> list[CameraSpec]:
    """The rig for ``cameras`` = "all" (the five, in enum order) or "FRONT"."""
    if cameras == "all":
        names = list(CAMERA_NAMES.values())
    elif cameras in CAMERA_IDS:
        names = [cameras]
    else:
        raise ValueError(f"cameras must be 'all' or one of {sorted(CAMERA_IDS)}, got {cameras!r}")
    return [camera_spec(n, width) for n in names]
