"""Synthetic recorded sessions with ground truth: a robot holds an elastic tool, a contact load deforms it.

:func:`simulate_session` writes one log (ROS 2 MCAP file, ROS 1 ``.bag`` or ROS 2 bag folder) and a
ground-truth sidecar ``.npz`` beside it, and returns a :class:`SessionInfo`.

The scene (world frame: z up, metres; the table top is the plane z = 0):

* A static robot holds a built-in tool (:mod:`virdo_est.dataset.tools`) by its handle in a two-finger gripper;
  or a user's tool (``SessionConfig.mesh_file`` + ``spec_file``, or ``dataset`` + ``object``) held where its
  spec's ``[fixture]`` box says (the fingers close on the surface inside that box and occlude it), loaded at its
  spec's load patches with their forces (``LoadConfig.spec_loads``).
  TF chain ``world → base → flange → ft_sensor → tool``; the ``tool`` frame is the tool's object (mesh)
  frame of docs/interfaces.md (handle along +x from x = 0). ``base → flange`` is on ``/tf`` (50 Hz by
  default), everything else on ``/tf_static`` (one message at the start; latched in ROS 1).
* A contact load pushes on the tool from below (tool −z side, force mostly along tool +z): it is zero for
  the first *static* stretch (unloaded frames for tare / object-pose calibration), ramps up, moves along
  the blade towards the tip, releases, and stays zero to the end. The tool deforms by linear P2 finite
  elements (:class:`virdo_est.dataset.fem.ElasticModel`, factorised once): the path is sampled by a few
  load *stations* (surface patches), each solved once for unit forces; at any time the load is split
  linearly between the two neighbouring stations, which is itself an exact linear FEM load case, so every
  frame's shape is exact for the load it reports (no approximation beyond linear elasticity). The
  pushing object itself is not rendered (only the tool, the gripper and the table are in the depth
  images). The tool's own weight is not applied to the FEM (the nominal shape is unsagged), but it is in
  the F/T reading.
* A depth camera is static in the world (``camera_link`` and ``camera_depth_optical_frame``, REP-103,
  optical z forward). Depth 640 × 480 at 30 Hz, rendered with open3d raycasting (:mod:`virdo_est.render`)
  with the table and the gripper (whose upper finger occludes part of the handle) in the scene, then
  depth-dependent noise and dropout at grazing angles, edges and speckle. Encoded ``16UC1`` millimetres
  (0 = invalid) or ``32FC1`` metres (NaN = invalid), as a raw ``sensor_msgs/Image`` or, with
  ``camera.transport = "compressedDepth"``, as image_transport's ``…/compressedDepth`` ``sensor_msgs/CompressedImage``
  (PNG; 32FC1 as quantised inverse depth). A ``sensor_msgs/CameraInfo`` (plumb_bob, D = 0) comes with every image.
* F/T at 500 Hz as ``geometry_msgs/WrenchStamped`` in ``ft_sensor``: the wrench the tool exerts on the
  sensor (docs/interfaces.md), i.e. ``bias + weight + contact + noise`` with the torque about the sensor
  origin; weight = mass × g at the centre of mass (mass = density × volume of the tet mesh; the gripper is
  massless). After removing bias and weight, the force part is ``f_contact`` and ``u = -R_tool_sensor @
  f_contact`` is the fixture reaction of the FEM.
* Optionally (``RigConfig.ft_calibration_poses``), before the first depth frame the unloaded wrist turns
  the sensor about its origin through up to 8 orientations, each held still (1 s by default), then comes
  home: F/T and TF are recorded through it (no depth), so ``virdo-est calibrate ft`` can separate the
  bias from the payload.

Log times are the header stamps plus a small fixed latency per sensor (depth 8 ms, F/T 1 ms, TF 0.5 ms),
so ``log_time_ns != header_stamp_ns`` on purpose. Options for robustness tests: depth encoding, topic-name
overrides, extra unrelated topics (``/joint_states``, a small colour image, a status string), dropping a
fraction of the depth frames, and uniform timestamp jitter (stamps and log times, per message, kept
monotonic per topic). Everything is deterministic by ``seed`` (independent random streams for depth noise,
F/T noise, jitter and drops).

Ground-truth sidecar (``truth_path_for(log)``: ``run.mcap`` / ``run.bag`` / folder ``run`` →
``run.truth.npz``; ``np.load(path, allow_pickle=False)``), N = number of simulated depth frames (written
or dropped), S = surface vertices, all float64 unless stated:

=============================  ===============  ===========================================================
key                            shape            meaning
=============================  ===============  ===========================================================
format, version                ()               ``"virdo-est-session-truth"``, 1
object, material               () str           tool name (built-in, or the spec's / dataset's name), material
frame_time_ns                  (N,) int64       true capture time of each depth frame (log clock)
frame_stamp_ns                 (N,) int64       ``header.stamp`` written for the frame (after jitter)
frame_log_time_ns              (N,) int64       log time the image was written at (after jitter)
frame_written                  (N,) bool        False for dropped frames (not in the log)
frame_static                   (N,) bool        in the initial unloaded static stretch
frame_loaded                   (N,) bool        contact force magnitude > 0
faces                          (F, 3) int32     surface triangles (outward), index the vertices below
nominal_vertices_m             (S, 3)           undeformed surface vertices, metres, tool frame
vertices_m                     (N, S, 3) f32    deformed surface vertices, metres, tool frame
deflection_m                   (N, S, 3) f32    ``vertices_m - nominal_vertices_m``
surface_points_m               (N, P, 3) f32    P points spread uniformly (by area) over the deformed surface,
                                                the same material points in every frame (use these, not the
                                                vertices, as the dense truth for Chamfer distances)
sample_face, sample_bary       (P,) i32, (P, 3) which face and barycentric coordinates each point has
tip_vertex                     () int64         index of the surface vertex farthest along +x
tip_deflection_m               (N, 3)           deflection of that vertex
max_deflection_m               (N,)             max over vertices of ``|deflection|``
contact_force_N                (N, 3)           total applied contact load, tool frame, N
contact_point_m                (N, 3)           its point of application (deformed patch centroid), tool frame
contact_point_nominal_m        (N, 3)           the same on the undeformed tool
contact_wrench_sensor          (N, 6)           [force N, torque N·m] the contact load exerts on the sensor,
                                                ft_sensor frame, torque about the sensor origin (= what a
                                                calibrated F/T reads)
reaction_N                     (N, 3)           u = fixture reaction = -contact_force_N, tool frame
fem_reaction_N                 (N, 3)           the FEM's own fixture reaction (from K u - f), tool frame
fem_reaction_moment_sensor_Nm  (N, 3)           FEM fixture reaction moment about the sensor origin, tool
                                                frame axes (nominal configuration)
station_points_m               (K, 3)           load-station patch centroids (nominal), tool frame
station_cases                  (K,) int64       a user's tool: the load case (spec ``[[load]]`` index / dataset
                                                BC) of each station; empty for a built-in tool
station_forces_N               (K, 3)           a user's tool: each station's force at full load, tool frame
                                                (empty for a built-in tool: one direction, ``contact_force_N``)
fixture_box_m                  (6,)             the tool's fixture box [xmin, ymin, zmin, xmax, ymax, zmax]
gripper_rendered               () bool          the gripper's palm and fingers are in the depth images
tool_source                    () str           ``builtin``, ``spec`` (mesh + spec files) or ``dataset``
ft_time_ns, ft_wrench          (M,), (M, 6)     every F/T sample's true time and the noiseless wrench
                                                (bias + weight + contact), sensor frame
ft_calibration_holds_ns        (P, 2) int64     [start, end) of each held calibration orientation (P may be 0)
ft_calibration_rotations       (P, 3, 3)        ``R_sensorhome_sensor`` of each held orientation
ft_bias_force_N / _torque_Nm   (3,)             F/T bias, sensor frame
ft_noise_force_N / _torque_Nm  ()               F/T noise sigma
mass_kg, com_m, com_sensor_m   (), (3,), (3,)   tool mass and centre of mass (tool frame, sensor frame)
gravity_world_m_s2             (3,)             (0, 0, -9.80665)
camera_K                       (3, 3)           intrinsics; camera_width, camera_height () int64
T_world_base, T_base_flange,   (4, 4) each      the TF chain (parent ← child: ``p_parent = T @ p_child``)
T_flange_sensor,
T_sensor_tool, T_world_tool,
T_world_camera_link,
T_camera_link_optical,
T_world_optical, T_optical_tool
frame_names                    (7,) str         world, base, flange, ft_sensor, tool, camera_link,
                                                camera_optical (as written in the log)
topics                         (T,) str         the topic names written, in the order depth, camera_info,
                                                wrench, tf, tf_static
depth_encoding                 () str           ``16UC1`` or ``32FC1``
depth_transport                () str           ``raw`` or ``compressedDepth``
seed, mesh_size_m, E_Pa, nu    ()               settings
=============================  ===============  ===========================================================
"""

# ruff: noqa: N815  (unit suffixes: force_N, torque_Nm, as in docs/interfaces.md)
from __future__ import annotations

import io
import os
import shutil
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from replay.errors import ReplayError
from virdo_est.errors import ConfigError
from virdo_est.files import atomic_write
from virdo_est.render import (
    CameraIntrinsics,
    DepthNoiseConfig,
    apply_depth_noise,
    encode_16uc1_mm,
    look_at,
    overlay,
    projected_roi,
    render_depth,
)

F64 = npt.NDArray[np.float64]
LogFormat = Literal["mcap", "ros1", "ros2"]
FORMATS: tuple[str, ...] = ("mcap", "ros1", "ros2")
GRAVITY = 9.80665

_CAL_POSES: tuple[tuple[float, float], ...] = (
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

__all__ = [
    "FORMATS",
    "CameraConfig",
    "FTConfig",
    "FrameNames",
    "LoadConfig",
    "RigConfig",
    "RobustnessConfig",
    "SessionConfig",
    "SessionInfo",
    "SimulationError",
    "TopicConfig",
    "find_truth",
    "simulate_session",
    "truth_path_for",
]


class SimulationError(ReplayError):
    """The simulator cannot build or write the session (bad option, output exists, no load patch)."""


# --- configuration ----------------------------------------------------------------------------------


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
        if not (isinstance(rig.ft_calibration_poses, int) and 0 <= rig.ft_calibration_poses <= len(_CAL_POSES)):
            raise ConfigError(
                f"rig.ft_calibration_poses must be an integer in 0..{len(_CAL_POSES)}, got {rig.ft_calibration_poses!r}"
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


def truth_path_for(log_path: str | os.PathLike[str]) -> Path:
    """The truth sidecar of a log: ``run.mcap`` / ``run.bag`` / folder ``run`` → ``run.truth.npz``."""
    p = Path(log_path)
    if p.suffix in (".mcap", ".bag", ".db3"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".truth.npz")


def _surface_samples(
    V: F64, faces: npt.NDArray[np.int32], n: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float32]]:
    """``n`` area-uniform samples on a triangle mesh: face indices (n,) and barycentric coordinates (n, 3)."""
    tri = V[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(faces), size=n, p=area / area.sum()).astype(np.int32)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1).astype(np.float32)
    return face, bary


def _surface_points(
    vertices: npt.NDArray[np.float32],
    faces: npt.NDArray[np.int32],
    face: npt.NDArray[np.int32],
    bary: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]:
    """(N, P, 3) points of the samples on each frame's surface (vertices (N, S, 3))."""
    corners = vertices[:, faces[face]]  # (N, P, 3 corners, 3)
    out: npt.NDArray[np.float32] = np.einsum("npcd,pc->npd", corners, bary).astype(np.float32)
    return out


def find_truth(log_path: str | os.PathLike[str]) -> Path | None:
    """The truth sidecar of a log if one exists (``run.truth.npz`` or ``run.mcap.truth.npz``), else None."""
    p = Path(log_path)
    for cand in (truth_path_for(p), p.with_name(p.name + ".truth.npz")):
        if cand.is_file():
            return cand
    return None


# --- geometry helpers --------------------------------------------------------------------------------


def _rot(axis: str, deg: float) -> F64:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _pose(R: F64, t: npt.ArrayLike) -> F64:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def _inv(T: F64) -> F64:
    R = T[:3, :3]
    return _pose(R.T, -R.T @ T[:3, 3])


def _apply(T: F64, p: F64) -> F64:
    out: F64 = p @ T[:3, :3].T + T[:3, 3]
    return out


def _quat_xyzw(R: F64) -> F64:
    from scipy.spatial.transform import Rotation

    q: F64 = Rotation.from_matrix(R).as_quat()  # scalar last (x, y, z, w)
    return q if q[3] >= 0 else -q


def _box_mesh(lo: npt.ArrayLike, hi: npt.ArrayLike) -> tuple[F64, npt.NDArray[np.int32]]:
    """An axis-aligned box as 8 vertices and 12 outward triangles."""
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    V = np.array(
        [[hi_[0] if i & 1 else lo_[0], hi_[1] if i & 2 else lo_[1], hi_[2] if i & 4 else lo_[2]] for i in range(8)]
    )
    F = np.array(
        [
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ],
        dtype=np.int32,
    )
    return V, F


def _merge(meshes: list[tuple[F64, npt.NDArray[np.int32]]]) -> tuple[F64, npt.NDArray[np.int32]]:
    Vs, Fs, off = [], [], 0
    for V, F in meshes:
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    return np.concatenate(Vs), np.concatenate(Fs).astype(np.int32)


# --- the physical scene ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rig:
    T_world_base: F64
    T_base_flange: F64
    T_flange_sensor: F64
    T_sensor_tool: F64
    T_world_tool: F64
    T_world_link: F64
    T_link_optical: F64
    T_world_optical: F64


def _make_rig(cfg: SessionConfig, tool_length_m: float, target_tool_m: F64 | None = None) -> _Rig:
    """The TF chain and the camera; ``target_tool_m`` (3,): the point the camera aims at, tool frame (None: 65 %
    along the tool axis from the origin, the built-in tools' framing)."""
    rig = cfg.rig
    R_wt = _rot("z", rig.tool_yaw_deg) @ _rot("y", rig.tool_pitch_deg)
    T_world_tool = _pose(R_wt, rig.tool_position_m)
    # tool x = sensor z (out of the flange), tool y = sensor y, tool z = -sensor x
    R_st = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    if rig.sensor_roll_deg:
        R_st = _rot("z", -rig.sensor_roll_deg) @ R_st  # the sensor's frame turned by +roll about its z axis
    T_sensor_tool = _pose(R_st, (0.0, 0.0, rig.grip_offset_m))
    T_world_sensor = T_world_tool @ _inv(T_sensor_tool)
    T_flange_sensor = _pose(_rot("z", rig.sensor_yaw_deg), (0.0, 0.0, rig.sensor_offset_m))
    T_world_flange = T_world_sensor @ _inv(T_flange_sensor)
    T_world_base = _pose(_rot("z", rig.base_yaw_deg), rig.base_position_m)
    T_base_flange = _inv(T_world_base) @ T_world_flange
    cam = cfg.camera
    target = (
        np.asarray(cam.target_m, dtype=np.float64)
        if cam.target_m is not None
        else _apply(
            T_world_tool,
            np.array([[0.65 * tool_length_m, 0.0, 0.0]]) if target_tool_m is None else target_tool_m[None, :],
        )[0]
    )
    if cam.eye_m is not None:
        eye = np.asarray(cam.eye_m, dtype=np.float64)
    else:
        d = np.asarray(cam.view_direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        eye = target + d * max(cam.min_distance_m, cam.distance_per_length * tool_length_m)
    T_world_optical = look_at(eye=eye, target=target, up=(0.0, 0.0, 1.0))
    # REP-103: optical z = link x, optical x = -link y, optical y = -link z; a small lens offset
    R_lo = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T_link_optical = _pose(R_lo, (0.0, 0.015, 0.0))
    T_world_link = T_world_optical @ _inv(T_link_optical)
    return _Rig(
        T_world_base,
        T_base_flange,
        T_flange_sensor,
        T_sensor_tool,
        T_world_tool,
        T_world_link,
        T_link_optical,
        T_world_optical,
    )


def _gripper_mesh(
    nominal: F64,
    grip_x: float,
    *,
    x0: float = 0.0,
    held: npt.NDArray[np.bool_] | None = None,
    palm_behind: bool = True,
) -> tuple[F64, npt.NDArray[np.int32]]:
    """Palm and two fingers (tool frame) clamping the handle from above and below over x ∈ [x0, grip_x].

    ``held``: mask of the surface vertices the fingers close on (default: x <= grip_x); ``palm_behind``: the palm
    behind the fingers' root (x < x0, for a grip at the handle's end), else on top of the upper finger (a grip in
    the middle of the tool, which the palm must not cut)."""
    handle = nominal[held] if held is not None else nominal[nominal[:, 0] <= grip_x]
    if len(handle) == 0:
        handle = nominal
    y0, y1 = handle[:, 1].min(), handle[:, 1].max()
    z0, z1 = handle[:, 2].min(), handle[:, 2].max()
    gap = 0.0005
    yc, half_w = 0.5 * (y0 + y1), max(0.5 * (y1 - y0), 0.012) + 0.003
    zc = 0.5 * (z0 + z1)
    if palm_behind:
        palm = _box_mesh((x0 - 0.045, yc - 0.04, zc - 0.035), (x0 - 0.005, yc + 0.04, zc + 0.035))
    else:
        palm = _box_mesh((x0 - 0.005, yc - 0.04, z1 + gap + 0.012), (grip_x, yc + 0.04, z1 + gap + 0.05))
    top = _box_mesh((x0 - 0.005, yc - half_w, z1 + gap), (grip_x, yc + half_w, z1 + gap + 0.012))
    bottom = _box_mesh((x0 - 0.005, yc - half_w, z0 - gap - 0.012), (grip_x, yc + half_w, z0 - gap))
    return _merge([palm, top, bottom])


def _user_gripper(tool: Any) -> tuple[F64, npt.NDArray[np.int32]]:
    """The gripper of a user's tool: the fingers close on the surface inside its fixture box (the spec's
    ``[fixture]``), over that stretch along x; the palm behind them when the grip is at the tool's end."""
    V0 = tool.surface_vertices_m
    held = tool.fixture.contains(V0)
    if not held.any():
        raise SimulationError(f"the fixture box {tool.fixture.to_list()} of {tool.name!r} holds no surface vertex")
    x0, x1 = float(V0[held, 0].min()), float(V0[held, 0].max())
    grip_x = x1 - 0.005 if x1 - x0 > 0.01 else x1
    at_end = x0 <= float(V0[:, 0].min()) + 1e-3
    return _gripper_mesh(V0, grip_x, x0=x0, held=held, palm_behind=at_end)


@dataclass(frozen=True)
class _Load:
    """Stations and the time profile of the contact load."""

    station_ids: list[npt.NDArray[np.int64]]
    """Surface-node indices of each station's patch."""
    station_points: F64
    """(K, 3) nominal patch centroids, tool frame."""
    responses: F64
    """(K, 3, S, 3) surface displacement per unit force along x, y, z at each station, m/N."""
    reactions: F64
    """(K, 3, 3) FEM fixture reaction per unit force: reactions[k, :, c] for a unit force along c."""
    reaction_moments: F64
    """(K, 3, 3) FEM reaction moment about the object origin per unit force (tool frame axes)."""
    direction: F64
    peak_N: float
    t_static: float
    t_ramp: float
    t_move: float
    t_release: float
    station_forces: F64 | None = None
    """(K, 3) a user's tool: the force each station carries at full load (its load case's), tool frame; None: the
    built-in path (one ``direction`` × ``peak_N`` everywhere)."""
    station_cases: tuple[int, ...] = ()
    """A user's tool: the load case (spec ``[[load]]`` index / dataset BC) of each station."""

    def parts(self, mag: float, s: float) -> list[tuple[int, float, F64]]:
        """(station, weight, force (3,) N on that station's patch) of the load at magnitude ``mag`` (N; a
        fraction of full load for a user's tool) and station coordinate ``s``."""
        ws = self.weights(s)
        if self.station_forces is None:
            f = mag * self.direction
            return [(k, w, w * f) for k, w in ws]
        return [(k, w, (mag * w) * self.station_forces[k]) for k, w in ws]

    def at(self, tau: npt.NDArray[np.float64]) -> tuple[F64, F64]:
        """Load magnitude (n,) N and station coordinate s (n,) in [0, K-1] at normalised times tau (n,)."""
        tau = np.asarray(tau, dtype=np.float64)
        K = len(self.station_ids)

        def smooth(x: F64) -> F64:
            x = np.clip(x, 0.0, 1.0)
            out: F64 = x * x * (3.0 - 2.0 * x)
            return out

        up = smooth((tau - self.t_static) / (self.t_ramp - self.t_static))
        down = 1.0 - smooth((tau - self.t_move) / (self.t_release - self.t_move))
        mag = self.peak_N * np.minimum(up, down)
        mag = np.where(tau < self.t_static, 0.0, mag)
        if self.t_move > self.t_ramp:
            s = smooth((tau - self.t_ramp) / (self.t_move - self.t_ramp)) * (K - 1)
        else:
            s = np.where(tau >= self.t_ramp, float(K - 1), 0.0)
        return mag, s

    def weights(self, s: float) -> list[tuple[int, float]]:
        """The (station, weight) pairs that share the load at station coordinate s."""
        K = len(self.station_ids)
        k = min(int(np.floor(s)), K - 1)
        a = s - k
        if k >= K - 1 or a <= 0.0:
            return [(k, 1.0)]
        return [(k, 1.0 - a), (k + 1, a)]


@dataclass(frozen=True)
class _CalibrationSchedule:
    """Unloaded wrist orientations before the first depth frame (rotations of the sensor about its origin)."""

    t_first_ns: int
    """First F/T and TF time (the start of the prelude; = the first depth frame without one)."""
    rotations: F64
    """(P, 3, 3) ``R_sensorhome_sensor`` of each held orientation."""
    holds_ns: npt.NDArray[np.int64]
    """(P, 2) [start, end) of each hold, log clock."""
    knots_ns: npt.NDArray[np.int64]
    """(2P + 2,) times at which the motion starts/stops: move to 1, hold 1, ..., move home, rest."""

    @classmethod
    def make(cls, rig: RigConfig, start_ns: int) -> _CalibrationSchedule:
        P = rig.ft_calibration_poses
        if P == 0:
            return cls(start_ns, np.zeros((0, 3, 3)), np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
        hold, move = int(rig.ft_calibration_hold_s * 1e9), int(rig.ft_calibration_move_s * 1e9)
        rest = hold // 2
        total = P * (move + hold) + move + rest
        t0 = start_ns - total
        rots = np.stack([_rot("z", roll) @ _rot("y", pitch) for roll, pitch in _CAL_POSES[:P]])
        knots = [t0]
        holds = []
        t = t0
        for _ in range(P):
            t += move
            holds.append((t, t + hold))
            knots.append(t)
            t += hold
            knots.append(t)
        knots.append(t + move)
        return cls(t0, rots, np.asarray(holds, dtype=np.int64), np.asarray(knots, dtype=np.int64))

    def local_rotation(self, t_ns: npt.NDArray[np.int64]) -> F64:
        """(n, 3, 3) sensor orientation relative to home at times ``t_ns`` (identity outside the prelude)."""
        from scipy.spatial.transform import Rotation

        t = np.asarray(t_ns, dtype=np.int64)
        out = np.repeat(np.eye(3)[None], len(t), axis=0)
        if len(self.rotations) == 0:
            return out
        poses = [np.eye(3), *self.rotations, np.eye(3)]  # home, 1..P, home
        k = self.knots_ns
        for i in range(len(poses) - 1):
            a, b = k[2 * i], k[2 * i + 1]  # moving from poses[i] to poses[i + 1]
            sel = (t >= a) & (t < b)
            if sel.any():
                x = np.clip((t[sel] - a) / (b - a), 0.0, 1.0)
                x = x * x * (3.0 - 2.0 * x)
                rel = Rotation.from_matrix(poses[i].T @ poses[i + 1]).as_rotvec()
                out[sel] = poses[i] @ Rotation.from_rotvec(x[:, None] * rel[None, :]).as_matrix()
            if i + 1 < len(poses) - 1:
                h = (t >= b) & (t < k[2 * i + 2])
                out[h] = poses[i + 1]
        return out


def _phase_times(cfg: SessionConfig) -> tuple[float, float, float, float]:
    """(t_static, t_ramp, t_move, t_release): the ends of the load's phases as fractions of the session."""
    ld = cfg.load
    n = cfg.frames
    duration_s = n / cfg.camera.rate_hz
    static = ld.static_frac if ld.static_s is None else ld.static_s / duration_s
    ramp = ld.ramp_frac if ld.ramp_s is None else ld.ramp_s / duration_s
    t_static = max(static, (ld.min_static_frames - 0.5) / n)
    t_ramp = t_static + ramp
    t_move = t_ramp + ld.move_frac
    t_release = t_move + ld.release_frac
    if t_release > 1.0 + 1e-9:
        raise ConfigError(
            f"with {n} frames ({duration_s:.2f} s) the {ld.min_static_frames} static frames and the load phases "
            f"(static {t_static * duration_s:.2f} s, ramp {ramp * duration_s:.2f} s, move "
            f"{ld.move_frac * duration_s:.2f} s, release {ld.release_frac * duration_s:.2f} s) do not fit; use more "
            "frames or shorter phases"
        )
    return t_static, t_ramp, t_move, t_release


def _station_basis(solver: Any, V0: F64, station_ids: list[npt.NDArray[np.int64]]) -> tuple[F64, F64, F64, F64]:
    """Unit-force solves at each station: surface responses (K, 3, S, 3), reactions (K, 3, 3), reaction moments
    about the origin (K, 3, 3), patch centroids (K, 3)."""
    from virdo_est.dataset.fem import Load

    K = len(station_ids)
    loads = [Load(ids, np.eye(3)[c]) for ids in station_ids for c in range(3)]
    sols = solver.solve_batch(loads)
    S = V0.shape[0]
    responses = np.stack([s.surface_displacement_m for s in sols]).reshape(K, 3, S, 3)
    reactions = np.stack([s.reaction_N for s in sols]).reshape(K, 3, 3).transpose(0, 2, 1)
    moments = np.stack([s.reaction_moment_origin_Nm for s in sols]).reshape(K, 3, 3).transpose(0, 2, 1)
    points = np.stack([V0[ids].mean(axis=0) for ids in station_ids])
    return responses, reactions, moments, points


@dataclass(frozen=True)
class _Case:
    """A load case of a user's tool: its index, patch (surface-node ids), force (3,) N (tool frame), split."""

    index: int
    ids: npt.NDArray[np.int64]
    force_N: F64
    split: str


def _default_cases(cases: list[_Case], tool: Any) -> list[_Case]:
    """The training cases of the largest group within 30° of one direction, ordered out from the fixture."""
    pool = [c for c in cases if c.split == "train" and np.linalg.norm(c.force_N) > 0] or [
        c for c in cases if np.linalg.norm(c.force_N) > 0
    ]
    if not pool:
        raise SimulationError(f"every load case of {tool.name!r} has a zero force: nothing to load the session with")
    d = np.stack([c.force_N / np.linalg.norm(c.force_N) for c in pool])
    near = d @ d.T >= np.cos(np.deg2rad(30.0))
    best = int(np.argmax(near.sum(axis=1)))  # ties: the first
    group = [c for c, keep in zip(pool, near[best], strict=True) if keep]
    V0 = tool.surface_vertices_m
    held = tool.fixture.contains(V0)
    grip = V0[held].mean(axis=0) if held.any() else V0.mean(axis=0)
    return sorted(group, key=lambda c: (float(np.linalg.norm(V0[c.ids].mean(axis=0) - grip)), c.index))


def _make_user_load(cfg: SessionConfig, tool: Any, solver: Any, cases: list[_Case]) -> _Load:
    """Stations at the chosen load cases' patches, each with its case's force."""
    ld = cfg.load
    if ld.spec_loads is not None:
        by_index = {c.index: c for c in cases}
        bad = [k for k in ld.spec_loads if k not in by_index]
        if bad:
            raise ConfigError(
                f"load.spec_loads: {tool.name!r} has no load case {bad[0]} (its cases are {sorted(by_index)})"
            )
        chosen = [by_index[k] for k in ld.spec_loads]
    else:
        chosen = _default_cases(cases, tool)
    forces = np.stack([np.asarray(c.force_N, dtype=np.float64) for c in chosen])
    if ld.peak_force_N is not None:
        norms = np.linalg.norm(forces, axis=1)
        if np.any(norms == 0):
            raise ConfigError("load.peak_force_N cannot scale a load case whose force is zero")
        forces = forces * (float(ld.peak_force_N) / norms)[:, None]
    station_ids = [c.ids.astype(np.int64) for c in chosen]
    responses, reactions, moments, points = _station_basis(solver, tool.surface_vertices_m, station_ids)
    t_static, t_ramp, t_move, t_release = _phase_times(cfg)
    mean_dir = forces.sum(axis=0)
    norm = float(np.linalg.norm(mean_dir))
    direction = mean_dir / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    return _Load(
        station_ids, points, responses, reactions, moments, direction, 1.0, t_static, t_ramp, t_move, t_release,
        station_forces=forces, station_cases=tuple(c.index for c in chosen),
    )


def _make_load(cfg: SessionConfig, tool: Any, solver: Any) -> _Load:
    ld = cfg.load
    V0 = tool.surface_vertices_m
    normals = tool.surface_normals()
    region = tool.load_region
    direction = np.asarray(ld.direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    lo, hi = np.asarray(region.lo), np.asarray(region.hi)
    K = ld.stations
    fr = np.linspace(ld.path_start_frac, ld.path_end_frac, K) if K > 1 else np.array([ld.path_end_frac])
    xs = lo[0] + fr * (hi[0] - lo[0])
    yc = 0.5 * (lo[1] + hi[1])
    ys = yc + ld.lateral_amplitude_m * np.sin(np.pi * (np.arange(K) / max(K - 1, 1)))
    clamped = tool.fixture.contains(V0)
    station_ids: list[npt.NDArray[np.int64]] = []
    # the loaded side: outward normals against the push direction (the tool's underside for +z)
    facing = normals @ direction < -0.5
    for k in range(K):
        r = ld.patch_radius_m
        ids = np.zeros(0, dtype=np.int64)
        for _ in range(4):
            d = np.hypot(V0[:, 0] - xs[k], V0[:, 1] - ys[k])
            ids = np.nonzero((d <= r) & facing & ~clamped)[0]
            if ids.size >= 3:
                break
            r *= 1.6
        if ids.size == 0:
            raise SimulationError(
                f"no surface node of {tool.name!r} faces the load near x={xs[k]:.3f} "
                f"y={ys[k]:.3f} m (load station {k}); change load.direction or the path"
            )
        # keep the lowest layer along the push direction (a shell has two faces within the radius)
        h = V0[ids] @ direction
        ids = ids[h <= h.min() + 0.004]
        station_ids.append(ids.astype(np.int64))
    responses, reactions, moments, points = _station_basis(solver, V0, station_ids)
    if ld.peak_force_N is not None:
        peak = float(ld.peak_force_N)
    else:
        per_newton = max(
            float(np.linalg.norm(np.einsum("c,csk->sk", direction, responses[k]), axis=1).max()) for k in range(K)
        )
        peak = ld.max_deflection_frac * tool.length_m / max(per_newton, 1e-12)
    t_static, t_ramp, t_move, t_release = _phase_times(cfg)
    return _Load(
        station_ids, points, responses, reactions, moments, direction, peak, t_static, t_ramp, t_move, t_release
    )


# --- message building --------------------------------------------------------------------------------


def _stamp(ts: Any, t_ns: int) -> Any:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def encode_compressed_depth(
    data: npt.NDArray[Any], encoding: str, *, depth_max_m: float = 10.0, quantisation: float = 100.0
) -> tuple[str, bytes]:
    """(format, data) of a ``sensor_msgs/CompressedImage`` as ``compressed_depth_image_transport`` writes it:
    a header of int32 format and two float32 parameters (A, B), then a 16-bit PNG. 16UC1: the millimetres, values
    above ``depth_max_m`` set to 0; 32FC1: q = A / depth + B truncated to uint16 with A = quantisation ·
    (quantisation + 1), B = 1 − A / depth_max_m, and 0 for no depth or beyond ``depth_max_m``."""
    import cv2

    if encoding == "32FC1":
        a = np.float32(quantisation * (quantisation + 1.0))
        b = np.float32(1.0 - a / np.float32(depth_max_m))
        d = np.asarray(data, dtype=np.float32)
        valid = np.isfinite(d) & (d < np.float32(depth_max_m)) & (d > 0)
        q = np.zeros(d.shape, dtype=np.uint16)
        q[valid] = (a / d[valid] + b).astype(np.uint16)
        header = struct.pack("<iff", 0, float(a), float(b))
    else:
        q = np.asarray(data, dtype=np.uint16).copy()
        q[q > np.uint16(min(depth_max_m * 1000.0, 65535))] = 0
        header = struct.pack("<iff", 0, 0.0, 0.0)
    ok, png = cv2.imencode(".png", q)
    if not ok:
        raise RuntimeError("cv2.imencode failed on a depth image")
    return f"{encoding}; compressedDepth png", header + png.tobytes()


class _Messages:
    """Builds rosbags message objects for one typestore (ROS 1 or ROS 2 field names)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        if ros1:
            self.ts = get_typestore(Stores.ROS1_NOETIC)
            if "tf2_msgs/msg/TFMessage" not in self.ts.types:
                self.ts.register(
                    get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
                )
        else:
            self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self._seq: dict[str, int] = {}
        T = self.ts.types
        self.Header, self.Image, self.CameraInfo = (
            T["std_msgs/msg/Header"],
            T["sensor_msgs/msg/Image"],
            T["sensor_msgs/msg/CameraInfo"],
        )
        self.Wrench, self.WrenchStamped, self.Vector3 = (
            T["geometry_msgs/msg/Wrench"],
            T["geometry_msgs/msg/WrenchStamped"],
            T["geometry_msgs/msg/Vector3"],
        )
        self.TF, self.TransformStamped, self.Transform = (
            T["tf2_msgs/msg/TFMessage"],
            T["geometry_msgs/msg/TransformStamped"],
            T["geometry_msgs/msg/Transform"],
        )
        self.Quaternion, self.ROI = T["geometry_msgs/msg/Quaternion"], T["sensor_msgs/msg/RegionOfInterest"]
        self.CompressedImage = T["sensor_msgs/msg/CompressedImage"]

    def header(self, key: str, stamp_ns: int, frame_id: str) -> Any:
        if self.ros1:
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            return self.Header(seq=seq, stamp=_stamp(self.ts, stamp_ns), frame_id=frame_id)
        return self.Header(stamp=_stamp(self.ts, stamp_ns), frame_id=frame_id)

    def image(self, key: str, stamp_ns: int, frame_id: str, data: npt.NDArray[Any], encoding: str) -> Any:
        h, w = data.shape[:2]
        raw = np.ascontiguousarray(data)
        step = raw.strides[0]
        return self.Image(
            header=self.header(key, stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=raw.view(np.uint8).reshape(-1),
        )

    def compressed_depth(self, key: str, stamp_ns: int, frame_id: str, data: npt.NDArray[Any], encoding: str) -> Any:
        """A ``sensor_msgs/CompressedImage`` as ``compressed_depth_image_transport`` publishes a depth image."""
        fmt, payload = encode_compressed_depth(data, encoding)
        return self.CompressedImage(header=self.header(key, stamp_ns, frame_id), format=fmt,
                                    data=np.frombuffer(payload, dtype=np.uint8))

    def camera_info(self, key: str, stamp_ns: int, frame_id: str, K: CameraIntrinsics) -> Any:
        k = K.K.reshape(-1)
        P = np.zeros((3, 4))
        P[:, :3] = K.K
        kw: dict[str, Any] = {
            "header": self.header(key, stamp_ns, frame_id),
            "height": K.height,
            "width": K.width,
            "distortion_model": "plumb_bob",
            "binning_x": 0,
            "binning_y": 0,
            "roi": self.ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        }
        arrays = {"d": np.zeros(5), "k": k, "r": np.eye(3).reshape(-1), "p": P.reshape(-1)}
        for name, arr in arrays.items():
            kw[name.upper() if self.ros1 else name] = np.asarray(arr, dtype=np.float64)
        return self.CameraInfo(**kw)

    def wrench(self, key: str, stamp_ns: int, frame_id: str, w: F64) -> Any:
        V = self.Vector3
        return self.WrenchStamped(
            header=self.header(key, stamp_ns, frame_id),
            wrench=self.Wrench(
                force=V(x=float(w[0]), y=float(w[1]), z=float(w[2])),
                torque=V(x=float(w[3]), y=float(w[4]), z=float(w[5])),
            ),
        )

    def transform(self, key: str, stamp_ns: int, parent: str, child: str, T: F64) -> Any:
        q = _quat_xyzw(T[:3, :3])
        t = T[:3, 3]
        return self.TransformStamped(
            header=self.header(key, stamp_ns, parent),
            child_frame_id=child,
            transform=self.Transform(
                translation=self.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=self.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            ),
        )

    def tf(self, transforms: list[Any]) -> Any:
        return self.TF(transforms=transforms)

    def joint_state(self, key: str, stamp_ns: int, q: F64) -> Any:
        names = [f"joint_{i + 1}" for i in range(len(q))]
        return self.ts.types["sensor_msgs/msg/JointState"](
            header=self.header(key, stamp_ns, ""),
            name=names,
            position=np.asarray(q, dtype=np.float64),
            velocity=np.zeros(len(q)),
            effort=np.zeros(len(q)),
        )

    def string(self, text: str) -> Any:
        return self.ts.types["std_msgs/msg/String"](data=text)

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))


# --- log writers -------------------------------------------------------------------------------------


class _LogWriter:
    """One interface over the mcap writer (ROS 2 MCAP file) and the rosbags ROS 1 / ROS 2 writers."""

    def __init__(self, path: Path, fmt: str, msgs: _Messages, *, ros2_storage: str) -> None:
        self.path, self.fmt, self.msgs = path, fmt, msgs
        self.counts: dict[str, int] = {}
        self._handles: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._file: Any = None
        if fmt == "mcap":
            from mcap.writer import CompressionType, Writer

            self._file = open(path, "wb")  # noqa: SIM115 (closed in close())
            self._w: Any = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=4 << 20)
            self._w.start(profile="ros2", library="virdo-est simulate")
        elif fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            self._w = Writer1(path)
            self._w.open()
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            plugin = StoragePlugin.MCAP if ros2_storage == "mcap" else StoragePlugin.SQLITE3
            self._w = Writer2(path, version=9, storage_plugin=plugin)
            self._w.open()

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False) -> None:
        ts = self.msgs.ts
        if self.fmt == "mcap":
            text = ts.generate_msgdef(msgtype, ros_version=2)[0]
            sid = self._w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
            self._handles[topic] = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
        elif self.fmt == "ros1":
            self._handles[topic] = self._w.add_connection(topic, msgtype, typestore=ts, latching=1 if latched else None)
        else:
            self._handles[topic] = self._w.add_connection(topic, msgtype, typestore=ts)
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        data = self.msgs.serialize(msg, self._types[topic])
        if self.fmt == "mcap":
            self._w.add_message(
                channel_id=self._handles[topic],
                log_time=int(log_time_ns),
                data=data,
                publish_time=int(log_time_ns),
                sequence=self.counts[topic],
            )
        else:
            self._w.write(self._handles[topic], int(log_time_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        if self.fmt == "mcap":
            self._w.finish()
            self._file.close()
        else:
            self._w.close()


# --- the session -------------------------------------------------------------------------------------


def _times_ns(start_ns: int, rate_hz: float, t_end_ns: int) -> npt.NDArray[np.int64]:
    n = int(np.floor((t_end_ns - start_ns) * rate_hz / 1e9)) + 1
    return start_ns + np.rint(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def _jitter(rng: np.random.Generator, t: npt.NDArray[np.int64], jitter_ms: float) -> npt.NDArray[np.int64]:
    """Uniform ±jitter (ns ints), sorted so each stream stays monotonic (each value stays within ±jitter)."""
    if jitter_ms <= 0:
        return t.copy()
    j = rng.uniform(-jitter_ms, jitter_ms, size=t.shape) * 1e6
    return np.sort(t + np.rint(j).astype(np.int64))


def _atomic_target(out: Path, overwrite: bool) -> None:
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise SimulationError(f"output {out} already exists (pass overwrite / --overwrite to replace it)")
    if not out.parent.is_dir():
        raise SimulationError(f"output folder {out.parent} does not exist")


def _replace(src: Path, dst: Path) -> None:
    if dst.is_dir() and not dst.is_symlink():
        shutil.rmtree(dst)
    os.replace(src, dst)


def _save_npz_atomic(path: Path, arrays: dict[str, Any]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def _log_path(out: Path, fmt: str) -> Path:
    if fmt == "mcap" and out.suffix != ".mcap":
        return out.with_name(out.name + ".mcap")
    if fmt == "ros1" and out.suffix != ".bag":
        return out.with_name(out.name + ".bag")
    return out


def _user_tool_and_cases(cfg: SessionConfig) -> tuple[Any, list[_Case]]:
    """A user's tool (mesh + spec, or a dataset's object) and its load cases."""
    from virdo_est.dataset.tools import Box, tool_from_tet_mesh

    if cfg.dataset is not None:
        from virdo_est.dataset.mesh import TetMesh
        from virdo_est.dataset.store import load_dataset, read_npz
        from virdo_est.errors import DatasetError

        ds = load_dataset(cfg.dataset)
        entry = ds.object(cfg.object)
        box = entry.meta.get("fixture_box_m")
        if box is None:
            raise DatasetError(f"{ds.path}: object {entry.name!r} has no fixture_box_m in the manifest (rebuild it)")
        mpath = ds.path / entry.name / "fem_mesh.npz"
        if not mpath.is_file():
            raise DatasetError(f"missing dataset file {mpath} (the FEM mesh of {entry.name!r})")
        arr = read_npz(mpath, ("nodes", "tets", "size_m", "min_quality"))
        tet = TetMesh(arr["nodes"].astype(np.float64), arr["tets"].astype(np.int64), float(arr["size_m"]),
                      float(arr["min_quality"]))
        tool = tool_from_tet_mesh(entry.name, tet, material=entry.material,
                                  fixture=Box.from_list(box, what=f"{ds.path}: {entry.name}.fixture_box_m"))
        S = tool.surface_vertices_m.shape[0]
        cases = []
        for b in ds.bcs:
            if b.object != entry.name:
                continue
            with np.load(b.path, allow_pickle=False) as z:
                if "contact_ids" not in z.files:
                    raise DatasetError(f"{b.path}: no contact_ids array")
                ids = np.asarray(z["contact_ids"], dtype=np.int64)
            if ids.size == 0 or ids.min() < 0 or ids.max() >= S:
                raise DatasetError(f"{b.path}: contact_ids do not index the {S} surface nodes of {mpath}")
            cases.append(_Case(b.bc, ids, np.asarray(b.load_N, dtype=np.float64), b.split))
        if not cases:
            raise DatasetError(f"{ds.path}: object {entry.name!r} has no boundary condition")
        return tool, cases
    from dataclasses import replace as _replace

    from virdo_est.dataset.build import _safe_name, plan_user
    from virdo_est.dataset.spec import load_spec, user_tool

    assert cfg.mesh_file is not None
    assert cfg.spec_file is not None
    spec = load_spec(cfg.spec_file, default_name=_safe_name(Path(cfg.mesh_file).stem))
    tool = user_tool(cfg.mesh_file, _replace(spec, mesh_size_m=cfg.mesh_size_m))
    plans = plan_user(tool, spec)
    return tool, [_Case(p.bc, p.surface_ids.astype(np.int64), np.asarray(p.force_N, dtype=np.float64), p.split)
                  for p in plans]


def simulate_session(
    out: str | os.PathLike[str],
    *,
    config: SessionConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SessionInfo:
    """Simulate a recorded session and write it to ``out`` plus the truth sidecar (see the module docstring).

    ``out``: the log path (``.mcap`` / ``.bag`` appended when missing for those formats; a folder for
    ``ros2``). Both outputs are written atomically (temporary name in the same folder, then renamed).
    ``progress(done, total)`` is called after each depth frame. Raises :class:`SimulationError` /
    :class:`~virdo_est.errors.ConfigError` / :class:`~virdo_est.errors.DatasetError` for bad input.
    """
    cfg = config or SessionConfig()
    cfg.validate()
    t_wall = time.perf_counter()
    timings = {"mesh": 0.0, "fem": 0.0, "render": 0.0, "noise": 0.0, "write": 0.0}
    log_path = _log_path(Path(out), cfg.format)
    truth_path = truth_path_for(log_path)
    _atomic_target(log_path, cfg.overwrite)
    _atomic_target(truth_path, cfg.overwrite)

    # --- the tool and its FEM basis ---
    from virdo_est.dataset.fem import ElasticModel
    from virdo_est.dataset.mesh import MeshConfig
    from virdo_est.dataset.tools import MATERIALS, build_tool

    material = None
    if cfg.material is not None:
        if cfg.material not in MATERIALS:
            raise ConfigError(f"unknown material {cfg.material!r}; known: {', '.join(MATERIALS)}")
        material = MATERIALS[cfg.material]
    t0 = time.perf_counter()
    cases: list[_Case] = []
    if cfg.user_tool:
        tool, cases = _user_tool_and_cases(cfg)
        if material is not None:
            tool = tool.with_material(material)
    else:
        tool = build_tool(cfg.object, mesh=MeshConfig(size_m=cfg.mesh_size_m), material=material)
    timings["mesh"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    solver = ElasticModel(tool)
    load = _make_user_load(cfg, tool, solver, cases) if cfg.user_tool else _make_load(cfg, tool, solver)
    timings["fem"] = time.perf_counter() - t0

    target = None
    if cfg.user_tool:  # aim at 65 % along the tool's extent in x, on its bounding box's centre line
        lo_b, hi_b = tool.surface_vertices_m.min(axis=0), tool.surface_vertices_m.max(axis=0)
        target = np.array([lo_b[0] + 0.65 * (hi_b[0] - lo_b[0]), 0.5 * (lo_b[1] + hi_b[1]), 0.5 * (lo_b[2] + hi_b[2])])
    rig = _make_rig(cfg, tool.length_m, target)
    names = cfg.frame_names
    topics = cfg.topics
    V0 = tool.surface_vertices_m
    faces = tool.surface_faces.astype(np.int32)
    mass = float(solver.mass_kg)
    com = np.asarray(solver.center_of_mass_m, dtype=np.float64)
    g_world = np.array([0.0, 0.0, -GRAVITY])

    # --- random streams (independent, so e.g. dropping frames does not change the noise) ---
    ss = np.random.SeedSequence(cfg.seed)
    rng_depth, rng_ft, rng_jit, rng_drop, rng_extra, rng_truth = (np.random.default_rng(s) for s in ss.spawn(6))

    # --- timelines (true times, log clock) ---
    n = cfg.frames
    start = int(cfg.start_time_ns)
    cam_period = 1e9 / cfg.camera.rate_hz
    frame_t = start + np.rint(np.arange(n) * cam_period).astype(np.int64)
    t_end = int(frame_t[-1] + cam_period)  # the session covers [start, t_end)
    duration = t_end - start
    schedule = _CalibrationSchedule.make(cfg.rig, start)
    t_first = schedule.t_first_ns
    ft_t = _times_ns(t_first, cfg.ft.rate_hz, t_end - 1)
    tf_t = _times_ns(t_first, cfg.rig.tf_rate_hz, t_end - 1)
    rob = cfg.robustness
    frame_stamp = _jitter(rng_jit, frame_t, rob.jitter_ms)
    frame_log = _jitter(rng_jit, frame_t + int(cfg.camera.latency_ms * 1e6), rob.jitter_ms)
    ft_stamp = _jitter(rng_jit, ft_t, rob.jitter_ms)
    ft_log = _jitter(rng_jit, ft_t + int(cfg.ft.latency_ms * 1e6), rob.jitter_ms)
    written = np.ones(n, dtype=bool)
    n_drop = round(rob.drop_depth_fraction * n)
    if n_drop:
        n_drop = min(n_drop, n - 1)
        written[rng_drop.choice(n, size=n_drop, replace=False)] = False

    # --- the load and the wrench at any time ---
    Parts = list[list[tuple[int, float, F64]]]  # per sample: (station, weight, force on its patch)

    def contact_state(t_ns: npt.NDArray[np.int64]) -> tuple[F64, F64, F64, Parts]:
        tau = (t_ns - start) / duration
        mag, s = load.at(tau)
        wts = [load.parts(float(m), float(si)) for m, si in zip(mag, s, strict=True)]
        if load.station_forces is None:
            forces = mag[:, None] * load.direction[None, :]
        else:
            forces = np.stack([sum((f for _, _, f in ws), np.zeros(3)) for ws in wts]) if wts else np.zeros((0, 3))
        pts_nom = np.stack([sum(w * load.station_points[k] for k, w, _ in ws) for ws in wts])
        return forces, pts_nom, mag, wts

    R_st, t_st = rig.T_sensor_tool[:3, :3], rig.T_sensor_tool[:3, 3]
    R_ws = (rig.T_world_tool @ _inv(rig.T_sensor_tool))[:3, :3]
    weight_home_s = R_ws.T @ (mass * g_world)
    com_s = R_st @ com + t_st

    def weight_wrench(t_ns: npt.NDArray[np.int64]) -> F64:
        """(n, 6) wrench of the tool's weight on the sensor (sensor frame) as the wrist turns."""
        L = schedule.local_rotation(t_ns)  # R_sensorhome_sensor (n, 3, 3)
        w_s = np.einsum("nji,j->ni", L, weight_home_s)
        return np.concatenate([w_s, np.cross(com_s[None, :], w_s)], axis=1)

    bias = np.concatenate([np.asarray(cfg.ft.bias_force_N, float), np.asarray(cfg.ft.bias_torque_Nm, float)])

    def patch_centroids(wts: Parts) -> list[list[F64]]:
        """Per sample, each loaded station's deformed patch centroid (3,), tool frame (moved by the whole load)."""
        out_c: list[list[F64]] = []
        for ws in wts:
            row = []
            for k, _, _ in ws:
                ids = load.station_ids[k]
                disp = sum(np.einsum("c,cqk->qk", f2, load.responses[k2][:, ids]) for k2, _, f2 in ws)
                row.append((V0[ids] + disp).mean(axis=0))
            out_c.append(row)
        return out_c

    def contact_points_deformed(wts: Parts, centroids: list[list[F64]]) -> F64:
        """Deformed contact points (n, 3), tool frame: the patch centroids blended by the stations' weights."""
        out_p = np.zeros((len(wts), 3))
        for i, (ws, cs) in enumerate(zip(wts, centroids, strict=True)):
            for (_, wk, _), c in zip(ws, cs, strict=True):
                out_p[i] += wk * c
        return out_p

    def sensor_contact_wrench(forces: F64, pts: F64, wts: Parts, centroids: list[list[F64]]) -> F64:
        f_s = forces @ R_st.T
        if load.station_forces is None:  # one direction: the blended point's moment is the patches' sum
            p_s = pts @ R_st.T + t_st
            return np.concatenate([f_s, np.cross(p_s, f_s)], axis=1)
        tau_s = np.zeros_like(f_s)  # patches with their own forces: the sum of each patch's moment
        for i, (ws, cs) in enumerate(zip(wts, centroids, strict=True)):
            for (_, _, f), c in zip(ws, cs, strict=True):
                tau_s[i] += np.cross(R_st @ c + t_st, R_st @ f)
        return np.concatenate([f_s, tau_s], axis=1)

    # F/T stream (noiseless truth + noise)
    ft_forces, _, _, ft_wts = contact_state(ft_t)
    ft_cents = patch_centroids(ft_wts)
    ft_pts = contact_points_deformed(ft_wts, ft_cents)
    ft_true = bias[None, :] + weight_wrench(ft_t) + sensor_contact_wrench(ft_forces, ft_pts, ft_wts, ft_cents)
    noise_sd = np.array([cfg.ft.noise_force_N] * 3 + [cfg.ft.noise_torque_Nm] * 3)
    ft_meas = ft_true + rng_ft.standard_normal(ft_true.shape) * noise_sd

    # per-frame truth
    fr_forces, fr_pts_nom, fr_mag, fr_wts = contact_state(frame_t)
    fr_cents = patch_centroids(fr_wts)
    fr_pts = contact_points_deformed(fr_wts, fr_cents)
    fr_wrench = sensor_contact_wrench(fr_forces, fr_pts, fr_wts, fr_cents)
    fem_reaction = np.zeros((n, 3))
    fem_moment_origin = np.zeros((n, 3))
    for i, ws in enumerate(fr_wts):
        for k, _, f in ws:
            fem_reaction[i] += load.reactions[k] @ f
            fem_moment_origin[i] += load.reaction_moments[k] @ f
    # moment about the sensor origin, tool axes: M_p = M_0 - p × R, p = sensor origin in the tool frame
    sensor_in_tool = _inv(rig.T_sensor_tool)[:3, 3]
    fem_moment_sensor = fem_moment_origin - np.cross(sensor_in_tool[None, :], fem_reaction)

    def deformed(i: int) -> F64:
        disp = np.zeros_like(V0)
        for k, _, f in fr_wts[i]:
            disp += np.einsum("c,csk->sk", f, load.responses[k])
        return V0 + disp

    # --- static scene meshes (world frame) ---
    static_meshes: list[tuple[F64, npt.NDArray[np.int32]]] = []
    if cfg.rig.gripper:
        gV, gF = _user_gripper(tool) if cfg.user_tool else _gripper_mesh(V0, float(tool.fixture.hi[0]) - 0.005)
        static_meshes.append((_apply(rig.T_world_tool, gV), gF))
    if cfg.rig.table:
        static_meshes.append(_box_mesh((-0.5, -0.8, -0.04), (1.3, 0.8, 0.0)))
    intr = cfg.camera.intrinsics()
    # the static scene is rendered once; per frame only the tool, in the window its vertices project into
    t0 = time.perf_counter()
    background = (
        render_depth(static_meshes, intrinsics=intr, T_world_cam=rig.T_world_optical) if static_meshes else None
    )
    timings["render"] += time.perf_counter() - t0

    # --- write ---
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{log_path.name}.", suffix=".tmp", dir=log_path.parent))
    tmp_log = tmp_dir / log_path.name
    msgs = _Messages(ros1=cfg.format == "ros1")
    vertices_out = np.zeros((n, V0.shape[0], 3), dtype=np.float32)
    try:
        writer = _LogWriter(tmp_log, cfg.format, msgs, ros2_storage=cfg.ros2_storage)
        try:
            writer.add_topic(topics.tf_static, "tf2_msgs/msg/TFMessage", latched=True)
            writer.add_topic(topics.tf, "tf2_msgs/msg/TFMessage")
            writer.add_topic(topics.camera_info, "sensor_msgs/msg/CameraInfo")
            compressed = cfg.camera.transport == "compressedDepth"
            depth_topic = topics.depth + "/compressedDepth" if compressed else topics.depth
            writer.add_topic(depth_topic, "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image")
            writer.add_topic(topics.wrench, "geometry_msgs/msg/WrenchStamped")
            if rob.extra_topics:
                writer.add_topic(topics.joint_states, "sensor_msgs/msg/JointState")
                writer.add_topic(topics.color, "sensor_msgs/msg/Image")
                writer.add_topic(topics.status, "std_msgs/msg/String")

            small: list[tuple[int, int, str, Any]] = []  # (log_time, order, topic, msg)
            statics = [
                msgs.transform("tfs", t_first, names.world, names.base, rig.T_world_base),
                msgs.transform("tfs", t_first, names.flange, names.ft_sensor, rig.T_flange_sensor),
                msgs.transform("tfs", t_first, names.ft_sensor, names.tool, rig.T_sensor_tool),
                msgs.transform("tfs", t_first, names.world, names.camera_link, rig.T_world_link),
                msgs.transform("tfs", t_first, names.camera_link, names.camera_optical, rig.T_link_optical),
            ]
            small.append((t_first - 1_000_000, 0, topics.tf_static, msgs.tf(statics)))
            tf_lat = 500_000
            T_world_sensor = rig.T_world_tool @ _inv(rig.T_sensor_tool)
            L_tf = schedule.local_rotation(tf_t)
            for t, L in zip(tf_t, L_tf, strict=True):
                T_ws = T_world_sensor.copy()
                T_ws[:3, :3] = T_world_sensor[:3, :3] @ L
                T_bf = _inv(rig.T_world_base) @ T_ws @ _inv(rig.T_flange_sensor)
                tr = msgs.transform("tf", int(t), names.base, names.flange, T_bf)
                small.append((int(t) + tf_lat, 1, topics.tf, msgs.tf([tr])))
            for j in range(len(ft_t)):
                small.append(
                    (int(ft_log[j]), 2, topics.wrench, msgs.wrench("ft", int(ft_stamp[j]), names.ft_sensor, ft_meas[j]))
                )
            if rob.extra_topics:
                q0 = np.array([0.0, -0.6, 0.0, -2.1, 0.0, 1.5, 0.8])
                for t in _times_ns(t_first, 100.0, t_end - 1):
                    q = q0 + rng_extra.normal(scale=1e-4, size=7)
                    small.append((int(t) + 300_000, 3, topics.joint_states, msgs.joint_state("js", int(t), q)))
                color = np.full((120, 160, 3), 128, dtype=np.uint8)
                for t in _times_ns(t_first, 5.0, t_end - 1):
                    small.append(
                        (
                            int(t) + 20_000_000,
                            4,
                            topics.color,
                            msgs.image("col", int(t), "camera_color_optical_frame", color, "rgb8"),
                        )
                    )
                for t in _times_ns(t_first, 1.0, t_end - 1):
                    small.append((int(t) + 100_000, 5, topics.status, msgs.string("state: holding tool")))
            small.sort(key=lambda e: (e[0], e[1]))

            it: Iterator[tuple[int, int, str, Any]] = iter(small)
            pending = next(it, None)
            for i in range(n):
                V = deformed(i)
                vertices_out[i] = V
                if not written[i]:
                    if progress is not None:
                        progress(i + 1, n)
                    continue
                t0 = time.perf_counter()
                V_world = _apply(rig.T_world_tool, V)
                roi = projected_roi(V_world, intrinsics=intr, T_world_cam=rig.T_world_optical)
                front = render_depth([(V_world, faces)], intrinsics=intr, T_world_cam=rig.T_world_optical, roi=roi)
                res = front if background is None else overlay(background, front, id_offset=len(static_meshes))
                t1 = time.perf_counter()
                depth = apply_depth_noise(res, intrinsics=intr, config=cfg.camera.noise, rng=rng_depth)
                data: npt.NDArray[Any] = (
                    encode_16uc1_mm(depth) if cfg.camera.encoding == "16UC1" else depth.astype(np.float32)
                )
                t2 = time.perf_counter()
                log_t = int(frame_log[i])
                while pending is not None and pending[0] <= log_t:
                    writer.write(pending[2], pending[0], pending[3])
                    pending = next(it, None)
                stamp = int(frame_stamp[i])
                if compressed:
                    depth_msg = msgs.compressed_depth("depth", stamp, names.camera_optical, data, cfg.camera.encoding)
                else:
                    depth_msg = msgs.image("depth", stamp, names.camera_optical, data, cfg.camera.encoding)
                writer.write(depth_topic, log_t, depth_msg)
                writer.write(topics.camera_info, log_t, msgs.camera_info("info", stamp, names.camera_optical, intr))
                timings["render"] += t1 - t0
                timings["noise"] += t2 - t1
                timings["write"] += time.perf_counter() - t2
                if progress is not None:
                    progress(i + 1, n)
            t2 = time.perf_counter()
            while pending is not None:
                writer.write(pending[2], pending[0], pending[3])
                pending = next(it, None)
        finally:
            writer.close()
        timings["write"] += time.perf_counter() - t2
        # --- truth sidecar ---
        sample_face, sample_bary = _surface_samples(V0, faces, cfg.truth_surface_samples, rng_truth)
        defl = vertices_out - V0[None].astype(np.float32)
        tip = int(np.argmax(V0[:, 0]))
        K = intr.K
        truth: dict[str, Any] = {
            "format": np.array("virdo-est-session-truth"),
            "version": np.array(1, dtype=np.int64),
            "object": np.array(tool.name),
            "material": np.array(solver.material.name),
            "frame_time_ns": frame_t,
            "frame_stamp_ns": frame_stamp,
            "frame_log_time_ns": frame_log,
            "frame_written": written,
            "frame_static": (frame_t - start) / duration < load.t_static,
            "frame_loaded": fr_mag > 0,
            "faces": faces,
            "nominal_vertices_m": V0.astype(np.float64),
            "vertices_m": vertices_out,
            "deflection_m": defl.astype(np.float32),
            "surface_points_m": _surface_points(vertices_out, faces, sample_face, sample_bary),
            "sample_face": sample_face,
            "sample_bary": sample_bary,
            "tip_vertex": np.array(tip, dtype=np.int64),
            "tip_deflection_m": (vertices_out[:, tip].astype(np.float64) - V0[tip]),
            "max_deflection_m": np.linalg.norm(defl.astype(np.float64), axis=2).max(axis=1),
            "contact_force_N": fr_forces,
            "contact_point_m": fr_pts,
            "contact_point_nominal_m": fr_pts_nom,
            "contact_wrench_sensor": fr_wrench,
            "reaction_N": -fr_forces,
            "fem_reaction_N": fem_reaction,
            "fem_reaction_moment_sensor_Nm": fem_moment_sensor,
            "station_points_m": load.station_points,
            "station_cases": np.asarray(load.station_cases, dtype=np.int64),
            "station_forces_N": (
                load.station_forces if load.station_forces is not None else np.zeros((0, 3), dtype=np.float64)
            ),
            "fixture_box_m": np.asarray(tool.fixture.to_list(), dtype=np.float64),
            "gripper_rendered": np.array(bool(cfg.rig.gripper)),
            "tool_source": np.array("dataset" if cfg.dataset is not None else "spec" if cfg.mesh_file else "builtin"),
            "ft_time_ns": ft_t,
            "ft_calibration_holds_ns": schedule.holds_ns,
            "ft_calibration_rotations": schedule.rotations,
            "ft_wrench": ft_true,
            "ft_bias_force_N": bias[:3].copy(),
            "ft_bias_torque_Nm": bias[3:].copy(),
            "ft_noise_force_N": np.array(cfg.ft.noise_force_N),
            "ft_noise_torque_Nm": np.array(cfg.ft.noise_torque_Nm),
            "mass_kg": np.array(mass),
            "com_m": com,
            "com_sensor_m": com_s,
            "gravity_world_m_s2": g_world,
            "camera_K": K,
            "camera_width": np.array(intr.width, dtype=np.int64),
            "camera_height": np.array(intr.height, dtype=np.int64),
            "T_world_base": rig.T_world_base,
            "T_base_flange": rig.T_base_flange,
            "T_flange_sensor": rig.T_flange_sensor,
            "T_sensor_tool": rig.T_sensor_tool,
            "T_world_tool": rig.T_world_tool,
            "T_world_camera_link": rig.T_world_link,
            "T_camera_link_optical": rig.T_link_optical,
            "T_world_optical": rig.T_world_optical,
            "T_optical_tool": _inv(rig.T_world_optical) @ rig.T_world_tool,
            "frame_names": np.array(
                [
                    names.world,
                    names.base,
                    names.flange,
                    names.ft_sensor,
                    names.tool,
                    names.camera_link,
                    names.camera_optical,
                ]
            ),
            "topics": np.array([depth_topic, topics.camera_info, topics.wrench, topics.tf, topics.tf_static]),
            "depth_encoding": np.array(cfg.camera.encoding),
            "depth_transport": np.array(cfg.camera.transport),
            "seed": np.array(cfg.seed, dtype=np.int64),
            "mesh_size_m": np.array(tool.tet_mesh.size_m),
            "E_Pa": np.array(solver.material.E_Pa),
            "nu": np.array(solver.material.nu),
        }
        _save_npz_atomic(truth_path, truth)
        # the log last: a log never appears without its truth sidecar
        _replace(tmp_log, log_path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)

    all_log = [int(t_first - 1_000_000), int(frame_log[written].max()), int(ft_log.max()), int(tf_t.max() + 500_000)]
    return SessionInfo(
        log_path=log_path,
        truth_path=truth_path,
        format=cfg.format,
        object=tool.name,
        frames=n,
        depth_frames_written=int(written.sum()),
        message_counts=dict(writer.counts),
        start_ns=min(all_log),
        end_ns=max(all_log),
        peak_force_N=float(
            load.peak_N if load.station_forces is None else np.linalg.norm(load.station_forces, axis=1).max()
        ),
        max_deflection_m=float(truth["max_deflection_m"].max()),
        wall_s=time.perf_counter() - t_wall,
        timings_s=timings,
    )
