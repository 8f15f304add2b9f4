"""The simulator's configuration: one frozen dataclass per part of the rig, :class:`SessionConfig` over them, and
:class:`SessionInfo`, what a simulation wrote (see :mod:`replay.simulate` for the scene they describe)."""

# ruff: noqa: N815  (unit suffixes: force_N, torque_Nm, as in docs/interfaces.md)
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from replay.errors import ReplayError
from virdo_est.errors import ConfigError
from virdo_est.render import CameraIntrinsics, DepthNoiseConfig

F64 = npt.NDArray[np.float64]
LogFormat = Literal["mcap", "ros1", "ros2"]
FORMATS: tuple[str, ...] = ("mcap", "ros1", "ros2")
GRAVITY = 9.80665

CAL_POSES: tuple[tuple[float, float], ...] = (
    (90.0, 0.0),
    (-90.0, 0.0),
    (180.0, 0.0),
    (0.0, 35.0),
    (0.0, -35.0),
    (90.0, 35.0),
    (-90.0, -35.0),
    (45.0, 20.0),
)
"""F/T calibration orientations: (roll about the sensor z = tool axis, then pitch about sensor y), degrees."""


class SimulationError(ReplayError):
    """The simulator cannot build or write the session (bad option, output exists, no load patch)."""



@dataclass(frozen=True)
class CameraConfig:
    """The static depth camera."""

    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    focal_px: float = 615.0
    """Focal length (fx = fy), pixels; principal point at the image centre."""
    rate_hz: float = 30.0
    """Frame rate, Hz."""
    encoding: Literal["16UC1", "32FC1"] = "16UC1"
    """``16UC1``: uint16 millimetres, 0 = invalid; ``32FC1``: float32 metres, NaN = invalid."""
    transport: Literal["raw", "compressedDepth"] = "raw"
    """``raw``: ``sensor_msgs/Image`` on the depth topic; ``compressedDepth``: ``sensor_msgs/CompressedImage`` on
    ``<depth topic>/compressedDepth`` as ``compressed_depth_image_transport`` publishes it (format
    ``"<encoding>; compressedDepth png"``; a 12-byte header, then a 16-bit PNG of the millimetres, or for 32FC1 of
    the inverse depth quantised with its defaults: depth_max 10 m, quantisation 100)."""
    eye_m: tuple[float, float, float] | None = None
    """Optical centre in the world frame, metres; None: framed automatically (see ``view_direction``)."""
    target_m: tuple[float, float, float] | None = None
    """Point the optical axis goes through, world frame, metres; None: the tool at 65 % of its length."""
    view_direction: tuple[float, float, float] = (0.26, -0.64, 0.71)
    """Automatic framing: direction from the target to the camera (world frame, normalised)."""
    distance_per_length: float = 1.35
    """Automatic framing: camera distance = this × tool length (at least ``min_distance_m``)."""
    min_distance_m: float = 0.35
    """Automatic framing: nearest camera distance, metres."""
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    """Depth noise and dropout model."""
    latency_ms: float = 8.0
    """Log time minus header stamp of each image, milliseconds."""

    def intrinsics(self) -> CameraIntrinsics:
        """The pinhole intrinsics (principal point at ((W-1)/2, (H-1)/2))."""
        return CameraIntrinsics.d435_like(width=self.width, height=self.height, focal_px=self.focal_px)


@dataclass(frozen=True)
class FTConfig:
    """The wrist force/torque sensor."""

    rate_hz: float = 500.0
    """Sample rate, Hz."""
    bias_force_N: tuple[float, float, float] = (1.3, -0.7, 2.1)
    """Constant force offset, sensor frame, N."""
    bias_torque_Nm: tuple[float, float, float] = (0.04, -0.025, 0.015)
    """Constant torque offset, sensor frame, N·m."""
    noise_force_N: float = 0.05
    """White noise sigma per force component, N."""
    noise_torque_Nm: float = 0.002
    """White noise sigma per torque component, N·m."""
    latency_ms: float = 1.0
    """Log time minus header stamp, milliseconds."""


@dataclass(frozen=True)
class RigConfig:
    """Where the robot, sensor, tool and gripper are (world frame z up, metres, degrees)."""

    tool_position_m: tuple[float, float, float] = (0.33, 0.0, 0.24)
    """Origin of the tool frame (the handle's end) in the world."""
    tool_pitch_deg: float = 10.0
    """Rotation of the tool about world y; positive tips the blade down."""
    tool_yaw_deg: float = 0.0
    """Rotation of the tool about world z (applied after the pitch)."""
    base_position_m: tuple[float, float, float] = (0.05, -0.02, 0.0)
    """Robot base origin in the world."""
    base_yaw_deg: float = 15.0
    """Robot base rotation about world z."""
    sensor_offset_m: float = 0.035
    """Distance flange → sensor origin along the flange z axis."""
    sensor_yaw_deg: float = 30.0
    """Rotation of the sensor about the flange z axis."""
    sensor_roll_deg: float = 0.0
    """Rotation of the F/T sensor's frame about the tool axis (sensor z = tool x) against the tool: 0 puts sensor y
    along tool y and sensor x along tool −z; 90 turns the sensor's x and y axes a quarter turn about the tool axis
    (``T_sensor0_sensor = Rz(roll)``), so the wrench's x/y components are those of the tool frame turned by it."""
    grip_offset_m: float = 0.055
    """Distance sensor origin → tool origin (handle end) along the sensor z axis."""
    tf_rate_hz: float = 50.0
    """Rate of the dynamic ``base → flange`` transform on ``/tf``, Hz."""
    ft_calibration_poses: int = 0
    """Wrist orientations visited (unloaded, held still) before the first depth frame, for F/T bias + payload
    calibration (0 = none, at most 8; with the home pose that makes up to 9 static orientations)."""
    ft_calibration_hold_s: float = 1.0
    """How long each calibration orientation is held, seconds."""
    ft_calibration_move_s: float = 0.5
    """Time to move between calibration orientations, seconds."""
    gripper: bool = True
    """Render the gripper (palm and two fingers clamping the handle: over the fixture box's stretch of the tool)."""
    table: bool = True
    """Render the table top (z = 0)."""


@dataclass(frozen=True)
class LoadConfig:
    """The moving contact load (tool frame)."""

    max_deflection_frac: float = 0.06
    """Peak load is sized so the largest surface deflection of the session is this × tool length."""
    peak_force_N: float | None = None
    """Explicit peak load magnitude, N (overrides ``max_deflection_frac``)."""
    direction: tuple[float, float, float] = (0.15, 0.0, 1.0)
    """Load direction in the tool frame (normalised): mostly +z, pushing the blade up from below."""
    stations: int = 6
    """Load patches along the path (each costs 3 back-substitutions)."""
    patch_radius_m: float = 0.006
    """Radius of each contact patch in the tool x–y plane, metres."""
    path_start_frac: float = 0.15
    """Path start, as a fraction along x of the tool's load region."""
    path_end_frac: float = 0.95
    """Path end (near the tip), as a fraction along x of the load region."""
    lateral_amplitude_m: float = 0.008
    """Sideways (tool y) excursion of the path, metres (half a sine period)."""
    static_frac: float = 0.2
    """Fraction of the session at the start with no load (and at least ``min_static_frames`` frames)."""
    min_static_frames: int = 3
    """Smallest number of unloaded frames at the start."""
    ramp_frac: float = 0.2
    """Fraction of the session over which the load ramps up at the first station."""
    move_frac: float = 0.4
    """Fraction over which the loaded contact moves along the path."""
    release_frac: float = 0.15
    """Fraction over which the load ramps down at the last station (unloaded after)."""
    static_s: float | None = None
    """Unloaded time at the start, seconds (overrides ``static_frac``; ``min_static_frames`` still holds)."""
    ramp_s: float | None = None
    """Duration of the load's ramp up at the first station, seconds (overrides ``ramp_frac``): e.g. 1.2 s for a
    gentle ramp that a rest detector must not take for rest."""
    spec_loads: tuple[int, ...] | None = None
    """A user's tool (``SessionConfig.mesh_file`` / ``dataset``): the load cases the contact visits, in order, as
    indices of the spec's ``[[load]]`` tables (= the dataset's BC numbers). None: the training loads of the
    largest group of loads within 30° of one direction, ordered by distance from the fixture (a contact moving
    out along the tool). Each station is loaded with its case's force (direction and magnitude; scaled to
    ``peak_force_N`` when that is set), and between two stations the load is shared linearly between their
    patches (itself an exact linear FEM load case); ``max_deflection_frac``, ``direction``, ``stations``,
    ``patch_radius_m`` and the path fractions apply to built-in tools only."""


@dataclass(frozen=True)
class TopicConfig:
    """Topic names (what a RealSense + wrist F/T rig records)."""

    depth: str = "/camera/depth/image_rect_raw"
    camera_info: str = "/camera/depth/camera_info"
    wrench: str = "/ft_sensor/wrench"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    joint_states: str = "/joint_states"
    """Extra topic (only with ``RobustnessConfig.extra_topics``)."""
    color: str = "/camera/color/image_raw"
    """Extra topic: a small rgb8 image at 5 Hz (only with ``extra_topics``)."""
    status: str = "/robot/status"
    """Extra topic: ``std_msgs/String`` at 1 Hz (only with ``extra_topics``)."""


@dataclass(frozen=True)
class FrameNames:
    """TF frame names."""

    world: str = "world"
    base: str = "base"
    flange: str = "flange"
    ft_sensor: str = "ft_sensor"
    tool: str = "tool"
    camera_link: str = "camera_link"
    camera_optical: str = "camera_depth_optical_frame"


@dataclass(frozen=True)
class RobustnessConfig:
    """Perturbations for robustness tests."""

    drop_depth_fraction: float = 0.0
    """Fraction of depth frames (image and camera info) left out of the log, chosen at random."""
    jitter_ms: float = 0.0
    """Uniform ±jitter added to header stamps and log times of depth, camera info and wrench, ms."""
    extra_topics: bool = False
    """Also write unrelated topics (joint states, a small colour image, a status string)."""


@dataclass(frozen=True)
class SessionConfig:
    """Everything :func:`simulate_session` needs (defaults: a 20-frame spatula session as MCAP)."""

    object: str = "spatula"
    """Built-in tool name (``virdo_est.dataset.tools.BUILTIN_TOOLS``); with ``dataset``, the dataset's object
    (not used with ``mesh_file``: the spec names the tool)."""
    mesh_file: str | None = None
    """A user's tool: its surface mesh (STL/OBJ/PLY, metres, the tool frame = the mesh frame; with ``spec_file``),
    tet-meshed at ``mesh_size_m`` (the spec's ``[mesh]`` size is for the dataset) and solved with linear FEM as the
    built-in tools are (a spec's nonlinear ``[solver]`` is not used here)."""
    spec_file: str | None = None
    """A user's tool: its TOML spec (material, ``[fixture]`` box = where the gripper holds it, ``[[load]]`` cases;
    the format of ``virdo-est dataset make --mesh --spec``, :mod:`virdo_est.dataset.spec`)."""
    dataset: str | None = None
    """A dataset directory (``virdo-est dataset make``): the tool ``object`` as the dataset has it (its FEM mesh
    ``<object>/fem_mesh.npz``, material and fixture box from the manifest, load cases from its BC files), built-in
    or not; ``mesh_size_m`` does not apply (the dataset's mesh is used)."""
    frames: int = 20
    """Depth frames simulated (written or dropped)."""
    seed: int = 0
    """Seed of every random stream."""
    format: LogFormat = "mcap"
    """``mcap`` (ROS 2 MCAP file), ``ros1`` (``.bag``) or ``ros2`` (rosbag2 folder)."""
    ros2_storage: Literal["sqlite3", "mcap"] = "sqlite3"
    """Storage plugin of the ``ros2`` folder format."""
    truth_surface_samples: int = 4000
    """Points per frame spread over the true deformed surface in the sidecar (``surface_points_m``)."""
    mesh_size_m: float = 0.0045
    """FEM element size, metres (the dataset uses 3 mm; 4.5 mm is within ~1 % in deflection and 3× faster)."""
    material: str | None = None
    """Override the tool's default material (``virdo_est.dataset.tools.MATERIALS`` key)."""
    start_time_ns: int = 1_760_000_000_000_000_000
    """Log time of the first depth frame, ns."""
    overwrite: bool = False
    """Replace an existing output (else it is an error)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    ft: FTConfig = field(default_factory=FTConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    topics: TopicConfig = field(default_factory=TopicConfig)
    frame_names: FrameNames = field(default_factory=FrameNames)
    robustness: RobustnessConfig = field(default_factory=RobustnessConfig)

    @property
    def user_tool(self) -> bool:
        """The tool comes from a user's mesh + spec or from a dataset (not a built-in recipe)."""
        return self.mesh_file is not None or self.spec_file is not None or self.dataset is not None

    def validate(self) -> None:
        """Raise :class:`~virdo_est.errors.ConfigError` naming the first bad field."""
        if (self.mesh_file is None) != (self.spec_file is None):
            raise ConfigError("a user's tool needs both mesh_file (--mesh) and spec_file (--spec)")
        if self.dataset is not None and self.mesh_file is not None:
            raise ConfigError("give either a dataset (--dataset) or a mesh and spec (--mesh/--spec), not both")
        if self.format not in FORMATS:
            raise ConfigError(f"format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if self.ros2_storage not in ("sqlite3", "mcap"):
            raise ConfigError(f"ros2_storage must be 'sqlite3' or 'mcap', got {self.ros2_storage!r}")
        if not isinstance(self.frames, int) or self.frames < 2:
            raise ConfigError(f"frames must be an integer >= 2, got {self.frames!r}")
        if not 0.0005 <= self.mesh_size_m <= 0.05:
            raise ConfigError(f"mesh_size_m must be between 0.5 mm and 50 mm, got {self.mesh_size_m}")
        if self.camera.encoding not in ("16UC1", "32FC1"):
            raise ConfigError(f"camera.encoding must be '16UC1' or '32FC1', got {self.camera.encoding!r}")
        if self.camera.transport not in ("raw", "compressedDepth"):
            raise ConfigError(f"camera.transport must be 'raw' or 'compressedDepth', got {self.camera.transport!r}")
        for name, v in (
            ("camera.rate_hz", self.camera.rate_hz),
            ("ft.rate_hz", self.ft.rate_hz),
            ("rig.tf_rate_hz", self.rig.tf_rate_hz),
        ):
            if not (np.isfinite(v) and 0.1 <= v <= 10_000):
                raise ConfigError(f"{name} must be between 0.1 and 10000 Hz, got {v}")
        cam = self.camera
        if np.linalg.norm(cam.view_direction) == 0 or not cam.distance_per_length > 0 or not cam.min_distance_m > 0:
            raise ConfigError("camera.view_direction must be non-zero and the framing distances positive")
        if cam.width <= 0 or cam.height <= 0 or not cam.focal_px > 0:
            raise ConfigError(
                f"camera size and focal length must be positive, got {cam.width}x{cam.height}, f={cam.focal_px}"
            )
        rig = self.rig
        if not (isinstance(rig.ft_calibration_poses, int) and 0 <= rig.ft_calibration_poses <= len(CAL_POSES)):
            raise ConfigError(
                f"rig.ft_calibration_poses must be an integer in 0..{len(CAL_POSES)}, got {rig.ft_calibration_poses!r}"
            )
        if not (rig.ft_calibration_hold_s > 0 and rig.ft_calibration_move_s > 0):
            raise ConfigError("rig.ft_calibration_hold_s and rig.ft_calibration_move_s must be positive")
        if not 0.0 <= self.robustness.drop_depth_fraction < 1.0:
            raise ConfigError(
                f"robustness.drop_depth_fraction must be in [0, 1), got {self.robustness.drop_depth_fraction}"
            )
        if not 0.0 <= self.robustness.jitter_ms <= 100.0:
            raise ConfigError(f"robustness.jitter_ms must be in [0, 100], got {self.robustness.jitter_ms}")
        ld = self.load
        fr = (ld.static_frac, ld.ramp_frac, ld.move_frac, ld.release_frac)
        if any(f < 0 for f in fr) or sum(fr) > 1.0 + 1e-9 or ld.ramp_frac <= 0 or ld.release_frac <= 0:
            raise ConfigError(
                "load phase fractions must be >= 0 with ramp and release > 0 and sum <= 1, "
                f"got static={ld.static_frac} ramp={ld.ramp_frac} move={ld.move_frac} "
                f"release={ld.release_frac}"
            )
        if not isinstance(self.truth_surface_samples, int) or self.truth_surface_samples < 0:
            raise ConfigError(f"truth_surface_samples must be an integer >= 0, got {self.truth_surface_samples!r}")
        if ld.stations < 1:
            raise ConfigError(f"load.stations must be >= 1, got {ld.stations}")
        if ld.peak_force_N is not None and not (np.isfinite(ld.peak_force_N) and ld.peak_force_N >= 0):
            raise ConfigError(f"load.peak_force_N must be a finite force >= 0, got {ld.peak_force_N}")
        for key, secs in (("load.static_s", ld.static_s), ("load.ramp_s", ld.ramp_s)):
            if secs is not None and not (np.isfinite(secs) and secs >= 0 and (key == "load.static_s" or secs > 0)):
                raise ConfigError(f"{key} must be a finite number of seconds (ramp > 0, static >= 0), got {secs}")
        if ld.spec_loads is not None and (
            not ld.spec_loads or any(isinstance(k, bool) or not isinstance(k, int) or k < 0 for k in ld.spec_loads)
        ):
            raise ConfigError(f"load.spec_loads must be a non-empty list of load indices >= 0, got {ld.spec_loads!r}")
        if ld.spec_loads is not None and not self.user_tool:
            raise ConfigError("load.spec_loads (--loads) needs a user's tool (--mesh/--spec or --dataset)")
        if not np.isfinite(rig.sensor_roll_deg):
            raise ConfigError(f"rig.sensor_roll_deg must be finite, got {rig.sensor_roll_deg}")
        if not 0.0 <= ld.max_deflection_frac <= 0.3:
            raise ConfigError(f"load.max_deflection_frac must be in [0, 0.3], got {ld.max_deflection_frac}")
        if np.linalg.norm(ld.direction) == 0:
            raise ConfigError("load.direction must be a non-zero vector")
        topics = [
            v
            for k, v in asdict(self.topics).items()
            if self.robustness.extra_topics or k not in ("joint_states", "color", "status")
        ]
        for t in topics:
            if not isinstance(t, str) or not t.startswith("/") or " " in t:
                raise ConfigError(f"topic names must start with '/' and hold no spaces, got {t!r}")
        if len(set(topics)) != len(topics):
            raise ConfigError(f"topic names must be distinct, got {topics}")


@dataclass(frozen=True)
class SessionInfo:
    """What :func:`simulate_session` wrote."""

    log_path: Path
    """The log: a ``.mcap`` file, a ``.bag`` file or a rosbag2 folder."""
    truth_path: Path
    """The ground-truth ``.npz`` sidecar."""
    format: str
    object: str
    frames: int
    """Depth frames simulated."""
    depth_frames_written: int
    message_counts: dict[str, int]
    """Messages per topic."""
    start_ns: int
    """Log time of the first message."""
    end_ns: int
    """Log time of the last message."""
    peak_force_N: float
    max_deflection_m: float
    """Largest surface deflection of the session, metres."""
    wall_s: float
    timings_s: dict[str, float]
    """Wall time per stage: mesh, fem, render, noise, write."""

    @property
    def duration_s(self) -> float:
        """Recording duration (first to last message), seconds."""
        return (self.end_ns - self.start_ns) / 1e9

