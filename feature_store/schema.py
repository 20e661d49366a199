"""The one schema module: every table's columns, Arrow types, units, frames and descriptions.

The Parquet writer (store.py), the DuckDB views (catalog.py), the dataset builder and the API
models all derive from these declarations; no column name is typed anywhere else by hand.

Frames of reference (docs/waymo-format.md): *global* is the dataset's fixed world frame;
*vehicle* is the car's own frame at that frame's timestamp (x forward, y left, z up). A column
whose quantity has a frame says so in ``frame`` and, where it is not the paper's name, in its
name (``_long`` / ``_lat`` are vehicle-frame x / y).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa

GLOBAL, VEHICLE = "global", "vehicle"


@dataclass(frozen=True)
class Column:
    """One column: its Arrow type, unit, frame of reference and meaning."""

    name: str
    type: pa.DataType
    description: str
    unit: str = ""
    frame: str = ""  # GLOBAL | VEHICLE | "" (no frame)
    nullable: bool = False
    # Names of the integer codes 0, 1, ... of an enumerated column: files keep the codes, SQL
    # views show the names (an ENUM), so queries can say ``type = 'CYCLIST'``.
    enum: tuple[str, ...] = ()
    # (lowest, highest) value a physical quantity can take, inclusive and in ``unit``: declared
    # for every column a serving request carries (the server refuses a value outside, 422).
    bounds: tuple[float, float] | None = None

    def field(self) -> pa.Field:
        meta = {"description": self.description, "unit": self.unit, "frame": self.frame}
        return pa.field(self.name, self.type, nullable=self.nullable, metadata=meta)


@dataclass(frozen=True)
class Table:
    """A store table: columns, key, and the hive partition columns of its directory layout.

    Partition columns are part of the path (``split=training/``), not of the file; they are
    declared here so that views and writers agree on them.
    """

    name: str
    description: str
    columns: tuple[Column, ...]
    key: tuple[str, ...]
    partition_by: tuple[str, ...] = ()

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(f"table {self.name!r} has no column {name!r}")

    def file_columns(self) -> tuple[Column, ...]:
        """The columns stored inside each Parquet file (partition columns are in the path)."""
        return tuple(c for c in self.columns if c.name not in self.partition_by)

    def arrow_schema(self, extra_metadata: dict[str, str] | None = None) -> pa.Schema:
        """The Parquet schema of one file of this table (partition columns excluded)."""
        meta = {"table": self.name, "key": json.dumps(list(self.key))}
        meta.update(extra_metadata or {})
        return pa.schema([c.field() for c in self.file_columns()], metadata=meta)


def _f64(name: str, description: str, unit: str = "", frame: str = "", bounds=None) -> Column:
    return Column(name, pa.float64(), description, unit, frame, bounds=bounds)


def _vec(
    prefix: str, what: str, unit: str, frame: str, axes: str = "xyz", bounds=None
) -> tuple[Column, ...]:
    return tuple(_f64(f"{prefix}{a}", f"{what}, {a} component", unit, frame, bounds) for a in axes)


# Physical bounds of the quantities a request carries: wide enough for any road vehicle's log
# and every feature the ETL derives from one, narrow enough to refuse what no sensor reports
# (1e308 m/s, a flag of 2). A speed beyond 150 m/s (540 km/h) is no road vehicle's; a
# difference of two speeds is at most twice that. Accelerations are velocity differences over
# ~0.1 s (feature_store.kinematics), so noisy: 200 m/s^2 (20 g) is far beyond braking, a kerb or
# a label's metadata noise, twice that for a difference of two. The paper's ``af*`` differences
# a relative velocity that jumps at every change of front car (docs/PAPER.md): the whole
# relative-speed range within 0.06 s. Distances: labels reach ~80 m, the corridor less.
# Timestamps: the epoch to 2**53 us (the year 2255), so differences cannot overflow int64 and
# float64 holds each exactly; a real segment is ~1.5e15 us, beyond this a value is corrupt.
MAX_TIMESTAMP_MICROS = 2**53
SPEED_MPS = (-150.0, 150.0)
REL_SPEED_MPS = (-300.0, 300.0)
ACCEL_MPS2 = (-200.0, 200.0)
REL_ACCEL_MPS2 = (-400.0, 400.0)
JUMP_ACCEL_MPS2 = (-10_000.0, 10_000.0)
DISTANCE_M = (-500.0, 500.0)
GAP_M = (-50.0, 500.0)  # the corridor's distance less the car's front offset
# Yaw rate: Velocity.w_z, else a pose difference (at most pi over a 0.1 s step, 31 rad/s).
YAW_RATE_RPS = (-50.0, 50.0)
CURVATURE_PER_M = (-1.0, 1.0)  # feature_store.kinematics clamps it to 0.1
FLAG = (0.0, 1.0)  # booleans: true, false, 0 or 1
LABEL_COUNT = (0.0, 10_000.0)


STRING, INT64, INT32, BOOL = pa.string(), pa.int64(), pa.int32(), pa.bool_()
# Label.Type of the Waymo format (docs/waymo-format.md), without the TYPE_ prefix, by code.
LABEL_TYPES = ("UNKNOWN", "VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")
# The cameras: CameraName.Name of the Waymo format without UNKNOWN, in the enum's order, the
# names the ``camera`` columns hold. Typed here because the store imports no pipeline;
# tests/pipelines/waymo/test_proto.py checks them against the proto's enum.
CAMERAS = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT")
# A Motion dataset traffic signal's lane state (TrafficSignalLaneState.State without the
# LANE_STATE_ prefix), by code; tests/pipelines/waymo/test_proto.py checks them against the
# proto's enum.
SIGNAL_STATES = (
    "UNKNOWN", "ARROW_STOP", "ARROW_CAUTION", "ARROW_GO", "STOP", "CAUTION", "GO",
    "FLASHING_STOP", "FLASHING_CAUTION",
)  # fmt: skip

SEGMENT = Column("segment", STRING, "the segment's context name")
TIMESTAMP = Column(
    "timestamp_micros", INT64, "frame timestamp", "us", bounds=(0, MAX_TIMESTAMP_MICROS - 1)
)
FRAME_INDEX = Column("frame_index", INT32, "0-based position of the frame in time order")
SPLIT = Column("split", STRING, "training | validation | testing | unknown (from the tar name)")
CAMERA = Column("camera", STRING, "camera name as in the CameraName enum, e.g. FRONT")
SOURCE = Column("source", STRING, "the file (and tar member) the record came from")
IMAGE_SHA256 = Column("image_sha256", STRING, "sha256 of the camera JPEG's bytes (hex)")
LABEL_TYPE = Column(
    "type",
    INT32,
    "Label.Type: 0 unknown, 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist (names in SQL)",
    enum=LABEL_TYPES,
)
MODEL_ID = Column(
    "model_id", STRING, "embedding model, weights and preprocessing; vectors never mix across ids"
)


def _flag(name: str, description: str) -> Column:
    return Column(name, BOOL, description, bounds=FLAG)


FRAMES = Table(
    name="frames",
    description=(
        "one row per frame: the car's motion in both frames, the paper's 12 features and "
        "targets under the paper's names, and the corrected (vehicle-frame) quantities"
    ),
    key=("segment", "timestamp_micros"),
    partition_by=("split",),
    columns=(
        SEGMENT,
        TIMESTAMP,
        FRAME_INDEX,
        SPLIT,
        SOURCE,
        Column("time_of_day", STRING, "Context.stats.time_of_day (Day, Night, Dawn/Dusk)"),
        Column("weather", STRING, "Context.stats.weather"),
        Column("location", STRING, "Context.stats.location"),
        Column("pose", pa.list_(pa.float64(), 16), "Frame.pose, vehicle to global, row-major"),
        _f64("position_x_m", "car position x (pose translation)", "m", GLOBAL),
        _f64("position_y_m", "car position y (pose translation)", "m", GLOBAL),
        _f64("position_z_m", "car position z (pose translation)", "m", GLOBAL),
        _f64("yaw_rad", "car heading (yaw of the pose)", "rad", GLOBAL),
        Column("num_images", INT32, "camera images in the frame"),
        # time handling (feature_store.kinematics)
        _f64("dt_s", "time since the previous frame (0 at frame 0)", "s"),
        _flag("duplicate_timestamp", "same timestamp as the previous frame"),
        _flag("time_gap", "more than 1.5 nominal frame periods since the previous frame"),
        _flag("run_start", "first frame of an evenly sampled run (frame 0 or after a break)"),
        Column("run_index", INT32, "index of the evenly sampled run; windows never cross runs"),
        # own motion
        *_vec(
            "v",
            "own velocity (FRONT camera Velocity; the paper's vx vy vz)",
            "m/s",
            GLOBAL,
            bounds=SPEED_MPS,
        ),
        *_vec(
            "a",
            "own acceleration by velocity difference (the paper's targets)",
            "m/s^2",
            GLOBAL,
            bounds=ACCEL_MPS2,
        ),
        _f64("speed_long_mps", "own velocity along the car's heading", "m/s", VEHICLE, SPEED_MPS),
        _f64("speed_lat_mps", "own velocity to the car's left", "m/s", VEHICLE, SPEED_MPS),
        _f64(
            "accel_long_mps2",
            "own acceleration along the car's heading",
            "m/s^2",
            VEHICLE,
            ACCEL_MPS2,
        ),
        _f64("accel_lat_mps2", "own acceleration to the car's left", "m/s^2", VEHICLE, ACCEL_MPS2),
        _f64(
            "yaw_rate_rps", "yaw rate (Velocity.w_z, else from poses)", "rad/s", bounds=YAW_RATE_RPS
        ),
        _f64(
            "path_curvature_per_m",
            "curvature of the car's path, left positive",
            "1/m",
            bounds=CURVATURE_PER_M,
        ),
        # the paper's front car (straight ray, its mixed frames kept on purpose)
        _f64("dx", "paper: front box centre x", "m", VEHICLE, DISTANCE_M),
        _f64("dy", "paper: front box centre y", "m", VEHICLE, DISTANCE_M),
        *_vec(
            "vf",
            "paper: front car velocity minus own velocity",
            "m/s",
            GLOBAL,
            bounds=REL_SPEED_MPS,
        ),
        *_vec(
            "af",
            "paper: finite difference of the relative velocity",
            "m/s^2",
            GLOBAL,
            bounds=JUMP_ACCEL_MPS2,
        ),
        Column("num_v_labels", INT32, "paper: vehicle labels in the frame", bounds=LABEL_COUNT),
        _flag("paper_front_found", "paper: the straight ray hit a vehicle"),
        Column("paper_front_id", STRING, "paper: Label.id of the front car, empty when none"),
        # the corrected front car (corridor along the car's path)
        _flag("front_found", "corrected: the path corridor hit a vehicle"),
        Column("front_id", STRING, "corrected: Label.id of the front car, empty when none"),
        _f64("front_dx_m", "corrected: front box centre x", "m", VEHICLE, DISTANCE_M),
        _f64("front_dy_m", "corrected: front box centre y", "m", VEHICLE, DISTANCE_M),
        _f64(
            "front_gap_m",
            "corrected: path distance to the front car's footprint",
            "m",
            bounds=GAP_M,
        ),
        _f64(
            "front_speed_long_mps",
            "corrected: front car speed along own heading",
            "m/s",
            VEHICLE,
            SPEED_MPS,
        ),
        _f64(
            "front_speed_lat_mps",
            "corrected: front car speed to own left",
            "m/s",
            VEHICLE,
            SPEED_MPS,
        ),
        _f64(
            "front_rel_speed_long_mps",
            "corrected: front minus own speed, forward",
            "m/s",
            VEHICLE,
            REL_SPEED_MPS,
        ),
        _f64(
            "front_rel_speed_lat_mps",
            "corrected: front minus own speed, left",
            "m/s",
            VEHICLE,
            REL_SPEED_MPS,
        ),
        _f64(
            "front_accel_long_mps2",
            "corrected: front car acceleration, forward",
            "m/s^2",
            VEHICLE,
            ACCEL_MPS2,
        ),
        _f64(
            "front_accel_lat_mps2",
            "corrected: front car acceleration, left",
            "m/s^2",
            VEHICLE,
            ACCEL_MPS2,
        ),
        _f64(
            "front_rel_accel_long_mps2",
            "corrected: front minus own acceleration, forward",
            "m/s^2",
            VEHICLE,
            REL_ACCEL_MPS2,
        ),
        # the traffic signal ahead on the car's lane (feature_store/signals.py): data only in
        # the Motion dataset's maps, NULL for perception (v1, v2) segments
        Column(
            "signal_ahead_state",
            INT32,
            "the first controlled stop point on the car's lane ahead (150 m): 0 go (GO, "
            "ARROW_GO, or none within range), 1 caution, 2 stop (arrows and flashing lights as "
            "their kind); NULL when its state is UNKNOWN or the segment has no map; the state "
            "by name is the signals table's",
            nullable=True,
            bounds=(0.0, 2.0),
        ),
        Column(
            "signal_ahead_dist_m",
            pa.float64(),
            "distance along the lanes from the car's position to that stop point; 150 (the "
            "range) when none is within it; NULL when the segment has no map",
            "m",
            nullable=True,
            bounds=(0.0, 150.0),
        ),
    ),
)

OBJECTS = Table(
    name="objects",
    description="every laser label of every frame, as Waymo gives it (boxes in the vehicle frame)",
    key=("segment", "timestamp_micros", "object_id"),
    partition_by=("split",),
    columns=(
        SEGMENT,
        TIMESTAMP,
        FRAME_INDEX,
        SPLIT,
        Column("object_id", STRING, "label id, stable across the frames of a segment"),
        LABEL_TYPE,
        _f64("center_x_m", "box centre x", "m", VEHICLE),
        _f64("center_y_m", "box centre y", "m", VEHICLE),
        _f64("center_z_m", "box centre z", "m", VEHICLE),
        _f64("length_m", "box extent along its own x", "m"),
        _f64("width_m", "box extent along its own y", "m"),
        _f64("height_m", "box extent along z", "m"),
        _f64("heading_rad", "rotation of +x to the box front, in [-pi, pi)", "rad", VEHICLE),
        _f64("speed_x_mps", "metadata speed x", "m/s", VEHICLE),
        _f64("speed_y_mps", "metadata speed y", "m/s", VEHICLE),
        _f64("speed_z_mps", "metadata speed z", "m/s", VEHICLE),
        _f64("accel_x_mps2", "metadata acceleration x", "m/s^2", VEHICLE),
        _f64("accel_y_mps2", "metadata acceleration y", "m/s^2", VEHICLE),
        _f64("accel_z_mps2", "metadata acceleration z", "m/s^2", VEHICLE),
        Column(
            "num_lidar_points_in_box",
            INT32,
            "lidar points inside the box; NULL where the layout has no lidar (Motion dataset "
            "scenarios: their tracks are not lidar labels, and 0 would say the box held none)",
            nullable=True,
        ),
    ),
)

SIGNALS = Table(
    name="signals",
    description=(
        "one row per controlled lane per step of a Motion dataset scenario "
        "(Scenario.dynamic_map_states): the signal's state and its stop point"
    ),
    key=("segment", "timestamp_micros", "lane_id"),
    partition_by=("split",),
    columns=(
        SEGMENT,
        TIMESTAMP,
        SPLIT,
        Column("lane_id", INT64, "the controlled lane's map feature id"),
        Column("state", INT32, "the signal's state for that lane", enum=SIGNAL_STATES),
        _f64("stop_point_x_m", "where a car of that lane stops, x", "m", GLOBAL),
        _f64("stop_point_y_m", "where a car of that lane stops, y", "m", GLOBAL),
        _f64("stop_point_z_m", "where a car of that lane stops, z", "m", GLOBAL),
    ),
)

IMAGES = Table(
    name="images",
    description="downscaled JPEG previews of every camera image (for the CNN baseline and videos)",
    key=("segment", "timestamp_micros", "camera"),
    partition_by=("split", "camera"),
    columns=(
        SEGMENT,
        TIMESTAMP,
        FRAME_INDEX,
        SPLIT,
        CAMERA,
        IMAGE_SHA256,
        Column("width", INT32, "original image width", "px"),
        Column("height", INT32, "original image height", "px"),
        Column("preview_width", INT32, "preview width", "px"),
        Column("preview_height", INT32, "preview height", "px"),
        Column("preview_jpeg", pa.binary(), "the downscaled JPEG"),
    ),
)

CALIBRATIONS = Table(
    name="calibrations",
    description=(
        "one row per camera per segment: Waymo's CameraCalibration (feature_store/camera.py "
        "projects with it: u = -y/x, v = -z/x in the camera frame, then distortion, f and c)"
    ),
    key=("segment", "camera"),
    partition_by=("split",),
    columns=(
        SEGMENT,
        SPLIT,
        CAMERA,
        _f64("f_u", "focal length along image x", "px"),
        _f64("f_v", "focal length along image y", "px"),
        _f64("c_u", "principal point, image x", "px"),
        _f64("c_v", "principal point, image y", "px"),
        _f64("k1", "radial distortion, r^2 coefficient"),
        _f64("k2", "radial distortion, r^4 coefficient"),
        _f64("p1", "tangential distortion p1"),
        _f64("p2", "tangential distortion p2"),
        _f64("k3", "radial distortion, r^6 coefficient"),
        Column(
            "extrinsic",
            pa.list_(pa.float64(), 16),
            "camera frame (x forward, y left, z up) to vehicle frame, 4x4 row-major",
            "m",
            VEHICLE,
        ),
        Column("width", INT32, "full image width", "px"),
        Column("height", INT32, "full image height", "px"),
    ),
)

_BOX_EDGES = (("x0", "left", "x"), ("y0", "top", "y"), ("x1", "right", "x"), ("y1", "bottom", "y"))

CAMERA_BOXES = Table(
    name="camera_boxes",
    description=(
        "every laser label projected into every camera it is visible in: the clipped bounds of "
        "its 8 projected box corners, in full-image and in preview pixels (x right, y down)"
    ),
    key=("segment", "timestamp_micros", "camera", "label_id"),
    partition_by=("split",),
    columns=(
        SEGMENT,
        TIMESTAMP,
        FRAME_INDEX,
        SPLIT,
        CAMERA,
        Column("label_id", STRING, "laser label id (objects.object_id)"),
        LABEL_TYPE,
        *(
            _f64(name, f"box {edge} edge, image {axis}, full image, in [0, {dim}]", "px")
            for name, edge, axis in _BOX_EDGES
            for dim in ["width" if axis == "x" else "height"]
        ),
        *(
            _f64(
                f"preview_{name}",
                f"box {edge} edge, image {axis}, in the pixels of the images table's preview "
                "(--preview-width wide); computed from that width also when no preview is "
                "stored (--no-previews)",
                "px",
            )
            for name, edge, axis in _BOX_EDGES
        ),
    ),
)

REGIONS = Table(
    name="regions",
    description=(
        "regions of interest of camera images (lead car, lane ahead at the horizon) cut at full "
        "resolution and resized to a fixed size, as JPEGs; feature_store/regions.py defines "
        "them. A frame without a region's box (no front car in the camera) has no row for it"
    ),
    key=("segment", "timestamp_micros", "camera", "region"),
    partition_by=("split", "camera"),
    columns=(
        SEGMENT,
        TIMESTAMP,
        FRAME_INDEX,
        SPLIT,
        CAMERA,
        Column("region", STRING, "lead | ahead (feature_store/regions.py)"),
        IMAGE_SHA256,
        *(
            Column(name, INT32, f"crop box {edge} edge, image {axis}, full-image pixels", "px")
            for name, edge, axis in _BOX_EDGES
        ),
        Column("width", INT32, "crop width (the region's fixed size)", "px"),
        Column("height", INT32, "crop height (the region's fixed size)", "px"),
        Column("jpeg", pa.binary(), "the crop, resized to width x height, as a JPEG"),
    ),
)

EMBEDDINGS = Table(
    name="embeddings",
    description="penultimate-layer CNN features of each camera image, one row per image per model",
    key=("segment", "timestamp_micros", "camera", "model_id"),
    partition_by=("model_id", "camera"),
    columns=(
        SEGMENT,
        TIMESTAMP,
        MODEL_ID,
        CAMERA,
        IMAGE_SHA256,
        Column("embedding", pa.list_(pa.float32()), "feature vector (model-specific length)"),
    ),
)

PREDICTIONS = Table(
    name="predictions",
    description=(
        "every evaluated model version's predictions: one row per window, horizon and target "
        "(drivecast train and drivecast evaluate write one file per model version and dataset)"
    ),
    key=("dataset_id", "model", "version", "segment", "timestamp_micros", "horizon", "target"),
    partition_by=("dataset_id", "model"),
    columns=(
        Column("dataset_id", STRING, "the built dataset whose test windows were predicted"),
        Column("model", STRING, "registered model name, e.g. lstm_12"),
        Column("version", STRING, "registered model version, e.g. v0003"),
        SEGMENT,
        Column("timestamp_micros", INT64, "timestamp of the window's last observed frame", "us"),
        Column("frame_index", INT32, "frame_index of the window's last observed frame"),
        Column("horizon", INT32, "frames after the last observed one: 1 .. the recipe's future"),
        Column("target", STRING, "the predicted frames column, e.g. accel_long_mps2"),
        _f64("predicted", "the model's prediction of the target, in the target's frame", "m/s^2"),
        # Not "true": an SQL keyword, so every query would have to quote it.
        _f64("actual", "the target's value in the dataset (smoothed as the recipe says)", "m/s^2"),
    ),
)

ROLLOUTS = Table(
    name="rollouts",
    description=(
        "closed-loop replays (drivecast simulate): one row per model version, event and step; "
        "the leader as logged, the follower driven by the model along its logged path"
    ),
    key=("dataset_id", "model", "version", "event", "step"),
    partition_by=("dataset_id", "model"),
    columns=(
        Column("model", STRING, "registered model name, e.g. lstm_12"),
        Column("version", STRING, "registered model version, e.g. v0003"),
        Column("dataset_id", STRING, "the dataset whose test segments the events come from"),
        Column("event", INT32, "the event's number in the run (0-based, in segment order)"),
        SEGMENT,
        Column("step", INT32, "steps since the follower's start (0: the logged start state)"),
        TIMESTAMP,
        _f64("position_m", "simulated follower's arc length along its logged path, from the "
             "event's first frame", "m"),
        _f64("speed_mps", "simulated follower's longitudinal speed", "m/s", VEHICLE),
        _f64("accel_mps2", "simulated follower's applied longitudinal acceleration",
             "m/s^2", VEHICLE),
        _f64("gap_m", "simulated bumper-to-bumper gap to the logged leader, along the path",
             "m"),
        _f64("logged_position_m", "the log's follower: arc length along its path (the "
             "integral of its logged speed)", "m"),
        _f64("logged_speed_mps", "the log's follower: speed_long_mps", "m/s", VEHICLE),
        _f64("logged_accel_mps2", "the log's follower: accel_long_mps2", "m/s^2", VEHICLE),
        _f64("logged_gap_m", "the log's bumper-to-bumper gap: front_gap_m minus the ego's "
             "front offset", "m"),
    ),
)  # fmt: skip

RUNS = Table(
    name="runs",
    description=(
        "one row per retraining cycle (drivecast retrain, drivecast schedule): what arrived, "
        "what was trained, how it scored on the frozen benchmark, and what was decided"
    ),
    key=("run_id",),
    columns=(
        Column("run_id", STRING, "the cycle's id: its UTC start time and a random suffix"),
        Column("trigger", STRING, "manual (drivecast retrain) | schedule | new_data"),
        Column("started_at", STRING, "UTC start of the cycle (ISO 8601)"),
        Column(
            "ended_at",
            STRING,
            "UTC end of the cycle; null while running or interrupted",
            nullable=True,
        ),  # fmt: skip
        Column("seconds", pa.float64(), "wall time of the cycle", "s", nullable=True),
        Column("segments_added", INT64, "segments the cycle's ETL wrote into the store"),
        Column("frames_added", INT64, "frames the cycle's ETL wrote into the store"),
        Column("embeddings_added", INT64, "image embeddings the cycle's ETL wrote"),
        Column("dataset_id", STRING, "the dataset the challengers trained on (empty: none)"),
        Column(
            "challengers",
            STRING,
            "the challenger versions, NAME:VERSION, comma-separated (empty: none trained)",
        ),
        Column("champion_before", STRING, "NAME:VERSION of the champion at the start (or empty)"),
        Column("champion_after", STRING, "NAME:VERSION of the champion at the end (or empty)"),
        Column(
            "champion_mae_mps2",
            pa.float64(),
            "the champion's benchmark MAE, mean over targets and horizons",
            "m/s^2",
            nullable=True,
        ),  # fmt: skip
        Column(
            "best_mae_mps2",
            pa.float64(),
            "the best challenger's benchmark MAE, mean over targets and horizons",
            "m/s^2",
            nullable=True,
        ),  # fmt: skip
        Column("decision", STRING, "promoted | rejected | skipped (empty when the cycle failed)"),
        Column("reason", STRING, "why: every gate check of every challenger, in words"),
        Column(
            "status",
            STRING,
            "ok | skipped | failed | running (a cycle in progress; one left running was killed, "
            "and the next cycle marks it failed)",
        ),  # fmt: skip
        Column("error", STRING, "why the cycle failed (empty unless failed)"),
        Column(
            "metrics_json",
            STRING,
            "JSON: each model's benchmark and new-segment MAEs with 95 % segment-bootstrap "
            "intervals, paired differences to the champion, slices, the benchmark's segments",
        ),  # fmt: skip
        Column("steps_json", STRING, "JSON: seconds per step (etl, check, dataset, ...)"),
        Column("config_json", STRING, "JSON: the resolved cycle config"),
        Column("code_version", STRING, "drivecast version and training code hash"),
    ),
)

LEDGER = Table(
    name="ledger",
    description="one row per segment processed: what was done, with which code and config",
    key=("segment",),
    columns=(
        SEGMENT,
        SPLIT,
        SOURCE,
        Column(
            "source_fingerprint",
            STRING,
            "what was read: file or member name, offset, size (bytes), file mtime (ns); a "
            "source that no longer matches is processed again",
        ),
        Column(
            "other_sources",
            pa.list_(STRING),
            "fingerprints of other sources of the same segment, not read (exact copies, or "
            "conflicting sources with fewer frames: dead_letters names them)",
        ),
        Column(
            "files",
            pa.list_(STRING),
            "the segment's table files, relative to the store; one missing makes the segment "
            "pending again",
        ),
        Column(
            "status",
            STRING,
            "ok | partial (frames written, some records dead-lettered) | failed (no frame); "
            "done only while every file in files is present: an embedded camera's images file "
            "is written by the embedding stage, whose dead letters are its unit's",
        ),
        Column("n_records", INT64, "records read"),
        Column("n_frames", INT64, "frames written"),
        Column("n_objects", INT64, "labels written"),
        Column(
            "n_images",
            INT64,
            "camera images of the frames written, to be previewed (by this stage, or for an "
            "embedded camera by the embedding stage)",
        ),
        Column("n_dead_letters", INT64, "records rejected"),
        Column("code_version", STRING, "drivecast version and feature code hash"),
        Column("config_hash", STRING, "hash of the resolved ETL config"),
        Column("config_json", STRING, "the resolved ETL config"),
        Column("error", STRING, "why the segment failed (empty when ok)"),
        Column("finished_at", STRING, "UTC time the segment's files were committed (ISO 8601)"),
    ),
)

DEAD_LETTERS = Table(
    name="dead_letters",
    description="records rejected by the ETL, with where they came from and why",
    key=("source", "record_index"),
    columns=(
        SOURCE,
        Column("record_index", INT64, "0-based index of the record in its file (-1: whole file)"),
        Column("segment", STRING, "the segment's context name, when known", nullable=True),
        Column(
            "stage",
            STRING,
            "list (an input that is not a readable tar, a truncated member) | read | parse "
            "(not a Frame, a non-finite value, another segment's frame) | segment | images "
            "(an image that does not decode) | calibration (a camera calibration that cannot "
            "be used: that camera has no boxes) | embed (an image with a preview that cannot "
            "be embedded) | conflict (a source of a segment already read from another source)",
        ),
        Column("reason", STRING, "what was wrong"),
    ),
)
