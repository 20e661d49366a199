"""Re-derive features from the store alone: no second pass over the tars.

``objects`` keeps every label and ``frames`` the car's pose, velocity and yaw rate, so the
``SegmentInputs`` of any segment can be rebuilt from the store and fed to the same pure feature
functions with other parameters (another detection tolerance, a new feature).
"""

from __future__ import annotations

import duckdb
import numpy as np

from feature_store.features import FeatureParams, SegmentInputs, segment_features


def segment_inputs(con: duckdb.DuckDBPyConnection, segment: str) -> SegmentInputs:
    """The inputs of ``segment`` as the ETL computed them, from the ``frames`` and ``objects``
    views of a catalog connection (feature_store.catalog.connect)."""
    frames = con.execute(
        "SELECT timestamp_micros, pose, vx, vy, vz, yaw_rate_rps FROM frames "
        "WHERE segment = ? ORDER BY frame_index",
        [segment],
    ).fetchnumpy()
    if len(frames["timestamp_micros"]) == 0:
        raise KeyError(f"segment {segment!r} is not in the store")
    labels = con.execute(
        """
        SELECT frame_index, object_id, enum_code(type) AS type, center_x_m, center_y_m, center_z_m,
               length_m, width_m, height_m, heading_rad, speed_x_mps, speed_y_mps, speed_z_mps,
               accel_x_mps2, accel_y_mps2, accel_z_mps2
        FROM objects WHERE segment = ? ORDER BY frame_index, object_id
        """,
        [segment],
    ).fetchnumpy()

    def stack(*names: str) -> np.ndarray:
        return np.stack([np.asarray(labels[n], dtype=float) for n in names], axis=1)

    pose = np.stack([np.asarray(p, dtype=float) for p in frames["pose"]]).reshape(-1, 4, 4)
    return SegmentInputs(
        timestamp_micros=np.asarray(frames["timestamp_micros"], dtype=np.int64),
        pose=pose,
        velocity_global=np.stack([frames["vx"], frames["vy"], frames["vz"]], axis=1),
        label_frame=np.asarray(labels["frame_index"], dtype=np.int64),
        label_id=np.asarray(labels["object_id"], dtype=object),
        label_type=np.asarray(labels["type"], dtype=np.int64),
        box_center=stack("center_x_m", "center_y_m", "center_z_m"),
        box_size=stack("length_m", "width_m", "height_m"),
        box_heading=np.asarray(labels["heading_rad"], dtype=float),
        label_speed=stack("speed_x_mps", "speed_y_mps", "speed_z_mps"),
        label_accel=stack("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"),
        yaw_rate=np.asarray(frames["yaw_rate_rps"], dtype=float),
    )


def rederive(
    con: duckdb.DuckDBPyConnection, segment: str, params: FeatureParams
) -> dict[str, np.ndarray]:
    """Every frames column of ``segment`` recomputed from the store with ``params``."""
    return segment_features(segment_inputs(con, segment), params)
