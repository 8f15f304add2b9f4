""":func:`simulate_session`: a synthetic session written as named steps (see :mod:`replay.simulate` for the scene).

The steps, in order: the tool and its FEM load stations (:func:`_tool_and_load`), the rig (:func:`make_rig`), the
timelines (:func:`_clock`), the mechanics — load, weight and wrench at any time (:class:`_Mechanics`) — giving the
F/T stream (:func:`_ft_stream`) and the per-frame truth (:func:`_frame_truth`), the static scene
(:func:`_static_scene`), then the log (:func:`_write_log`: topics, the small messages, the rendered depth frames
in log-time order) and the truth sidecar (:func:`_truth_arrays`), and what was written (:class:`SessionInfo`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.transforms import invert_pose, transform_points
from replay.simulate.config import F64, GRAVITY, SessionConfig, SessionInfo, SimulationError
from replay.simulate.load import ContactLoad, LoadCase, make_load, make_user_load, user_tool_and_cases
from replay.simulate.messages import RosMessages
from replay.simulate.scene import CalibrationSchedule, Mesh, Rig, box_mesh, gripper_mesh, make_rig, user_gripper
from replay.simulate.truth import surface_points, surface_samples, truth_path_for, write_truth
from replay.sinks.logwriter import LogWriter, WriterFormat, open_log_writer
from virdo_est.errors import ConfigError
from virdo_est.render import (
    CameraIntrinsics,
    apply_depth_noise,
    encode_16uc1_mm,
    overlay,
    projected_roi,
    render_depth,
)

_WRITERS: dict[str, tuple[WriterFormat, dict[str, Any]]] = {
    "mcap": ("mcap-ros2", {"compression": "zstd", "chunk_size": 4 << 20, "library": "virdo-est simulate"}),
    "ros1": ("ros1-bag", {"compression": "none"}),
    "ros2": ("rosbag2", {}),
}
"""The log writer of each ``SessionConfig.format`` and its settings."""

Parts = list[list[tuple[int, float, F64]]]
"""Per sample: (station, weight, force (3,) N on its patch) of the load."""

_TF_LATENCY_NS = 500_000
"""Log time minus stamp of ``/tf``."""


def _times_ns(start_ns: int, rate_hz: float, t_end_ns: int) -> npt.NDArray[np.int64]:
    n = int(np.floor((t_end_ns - start_ns) * rate_hz / 1e9)) + 1
    return start_ns + np.rint(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def _jitter(rng: np.random.Generator, t: npt.NDArray[np.int64], jitter_ms: float) -> npt.NDArray[np.int64]:
    """Uniform ±jitter (ns ints), sorted so each stream stays monotonic (each value stays within ±jitter)."""
    if jitter_ms <= 0:
        return t.copy()
    j = rng.uniform(-jitter_ms, jitter_ms, size=t.shape) * 1e6
    return np.sort(t + np.rint(j).astype(np.int64))


def _atomic_target(out: Path, overwrite: bool, *, folder: bool = False) -> None:
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise SimulationError(f"output {out} already exists (pass overwrite / --overwrite to replace it)")
    if out.is_dir() and not folder:  # --overwrite replaces a file, never a folder that happens to have its name
        raise SimulationError(f"output {out} is a folder: remove it or choose another output name")
    if not out.parent.is_dir():
        raise SimulationError(f"output folder {out.parent} does not exist")


def _log_path(out: Path, fmt: str) -> Path:
    if fmt == "mcap" and out.suffix != ".mcap":
        return out.with_name(out.name + ".mcap")
    if fmt == "ros1" and out.suffix != ".bag":
        return out.with_name(out.name + ".bag")
    return out


# --- step 1: the tool, its FEM model and the load ----------------------------------------------------------


def _tool_and_load(cfg: SessionConfig, timings: dict[str, float]) -> tuple[Any, Any, ContactLoad]:
    """The tool (built-in, a user's or a dataset's), its factorised elastic model and the contact load."""
    from virdo_est.dataset.fem import ElasticModel
    from virdo_est.dataset.mesh import MeshConfig
    from virdo_est.dataset.tools import MATERIALS, build_tool

    material = None
    if cfg.material is not None:
        if cfg.material not in MATERIALS:
            raise ConfigError(f"unknown material {cfg.material!r}; known: {', '.join(MATERIALS)}")
        material = MATERIALS[cfg.material]
    t0 = time.perf_counter()
    cases: list[LoadCase] = []
    if cfg.user_tool:
        tool, cases = user_tool_and_cases(cfg)
        if material is not None:
            tool = tool.with_material(material)
    else:
        tool = build_tool(cfg.object, mesh=MeshConfig(size_m=cfg.mesh_size_m), material=material)
    timings["mesh"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    solver = ElasticModel(tool)
    load = make_user_load(cfg, tool, solver, cases) if cfg.user_tool else make_load(cfg, tool, solver)
    timings["fem"] = time.perf_counter() - t0
    return tool, solver, load


def _camera_target(cfg: SessionConfig, tool: Any) -> F64 | None:
    """A user's tool: the camera aims at 65 % along its extent in x, on its bounding box's centre line (tool frame);
    None for a built-in tool (:func:`make_rig`'s framing)."""
    if not cfg.user_tool:
        return None
    lo_b, hi_b = tool.surface_vertices_m.min(axis=0), tool.surface_vertices_m.max(axis=0)
    return np.array([lo_b[0] + 0.65 * (hi_b[0] - lo_b[0]), 0.5 * (lo_b[1] + hi_b[1]), 0.5 * (lo_b[2] + hi_b[2])])


# --- step 2: the timelines ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Streams:
    """Independent random streams, so that e.g. dropping frames does not change the noise."""

    depth: np.random.Generator
    ft: np.random.Generator
    jitter: np.random.Generator
    drop: np.random.Generator
    extra: np.random.Generator
    truth: np.random.Generator

    @classmethod
    def make(cls, seed: int) -> _Streams:
        return cls(*(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)))


@dataclass(frozen=True)
class _Clock:
    """The session's times, log clock, int ns: true times, the stamps and log times written (after jitter)."""

    start: int
    t_end: int
    """The session covers [start, t_end)."""
    schedule: CalibrationSchedule
    frame_t: npt.NDArray[np.int64]
    frame_stamp: npt.NDArray[np.int64]
    frame_log: npt.NDArray[np.int64]
    written: npt.NDArray[np.bool_]
    ft_t: npt.NDArray[np.int64]
    ft_stamp: npt.NDArray[np.int64]
    ft_log: npt.NDArray[np.int64]
    tf_t: npt.NDArray[np.int64]

    @property
    def duration(self) -> int:
        return self.t_end - self.start

    @property
    def t_first(self) -> int:
        """First F/T and TF time (the calibration prelude's start, else the first frame's)."""
        return self.schedule.t_first_ns


def _clock(cfg: SessionConfig, streams: _Streams) -> _Clock:
    n = cfg.frames
    start = int(cfg.start_time_ns)
    cam_period = 1e9 / cfg.camera.rate_hz
    frame_t = start + np.rint(np.arange(n) * cam_period).astype(np.int64)
    t_end = int(frame_t[-1] + cam_period)
    schedule = CalibrationSchedule.make(cfg.rig, start)
    t_first = schedule.t_first_ns
    ft_t = _times_ns(t_first, cfg.ft.rate_hz, t_end - 1)
    tf_t = _times_ns(t_first, cfg.rig.tf_rate_hz, t_end - 1)
    rob = cfg.robustness
    rng = streams.jitter
    frame_stamp = _jitter(rng, frame_t, rob.jitter_ms)
    frame_log = _jitter(rng, frame_t + int(cfg.camera.latency_ms * 1e6), rob.jitter_ms)
    ft_stamp = _jitter(rng, ft_t, rob.jitter_ms)
    ft_log = _jitter(rng, ft_t + int(cfg.ft.latency_ms * 1e6), rob.jitter_ms)
    written = np.ones(n, dtype=bool)
    n_drop = round(rob.drop_depth_fraction * n)
    if n_drop:
        n_drop = min(n_drop, n - 1)
        written[streams.drop.choice(n, size=n_drop, replace=False)] = False
    return _Clock(start, t_end, schedule, frame_t, frame_stamp, frame_log, written, ft_t, ft_stamp, ft_log, tf_t)


# --- step 3: the mechanics ---------------------------------------------------------------------------------


class _Mechanics:
    """The load, the tool's shape and the wrench on the sensor at any time."""

    def __init__(
        self, cfg: SessionConfig, *, tool: Any, solver: Any, load: ContactLoad, rig: Rig, clock: _Clock
    ) -> None:
        self.load, self.rig, self.clock = load, rig, clock
        self.V0: F64 = tool.surface_vertices_m
        self.mass = float(solver.mass_kg)
        self.com = np.asarray(solver.center_of_mass_m, dtype=np.float64)
        self.g_world = np.array([0.0, 0.0, -GRAVITY])
        self.R_st, self.t_st = rig.T_sensor_tool[:3, :3], rig.T_sensor_tool[:3, 3]
        R_ws = (rig.T_world_tool @ invert_pose(rig.T_sensor_tool))[:3, :3]
        self.weight_home_s = R_ws.T @ (self.mass * self.g_world)
        self.com_s = self.R_st @ self.com + self.t_st
        self.bias = np.concatenate([np.asarray(cfg.ft.bias_force_N, float), np.asarray(cfg.ft.bias_torque_Nm, float)])

    def contact_state(self, t_ns: npt.NDArray[np.int64]) -> tuple[F64, F64, F64, Parts]:
        """Contact forces (n, 3) N and nominal points (n, 3) m (tool frame), magnitudes (n,), the load's parts."""
        load = self.load
        tau = (t_ns - self.clock.start) / self.clock.duration
        mag, s = load.at(tau)
        wts = [load.parts(float(m), float(si)) for m, si in zip(mag, s, strict=True)]
        if load.station_forces is None:
            forces = mag[:, None] * load.direction[None, :]
        else:
            forces = np.stack([sum((f for _, _, f in ws), np.zeros(3)) for ws in wts]) if wts else np.zeros((0, 3))
        pts_nom = np.stack([sum(w * load.station_points[k] for k, w, _ in ws) for ws in wts])
        return forces, pts_nom, mag, wts

    def weight_wrench(self, t_ns: npt.NDArray[np.int64]) -> F64:
        """(n, 6) wrench of the tool's weight on the sensor (sensor frame) as the wrist turns."""
        L = self.clock.schedule.local_rotation(t_ns)  # R_sensorhome_sensor (n, 3, 3)
        w_s = np.einsum("nji,j->ni", L, self.weight_home_s)
        return np.concatenate([w_s, np.cross(self.com_s[None, :], w_s)], axis=1)

    def patch_centroids(self, wts: Parts) -> list[list[F64]]:
        """Per sample, each loaded station's deformed patch centroid (3,), tool frame (moved by the whole load)."""
        load, V0 = self.load, self.V0
        out_c: list[list[F64]] = []
        for ws in wts:
            row = []
            for k, _, _ in ws:
                ids = load.station_ids[k]
                disp = sum(np.einsum("c,cqk->qk", f2, load.responses[k2][:, ids]) for k2, _, f2 in ws)
                row.append((V0[ids] + disp).mean(axis=0))
            out_c.append(row)
        return out_c

    @staticmethod
    def contact_points_deformed(wts: Parts, centroids: list[list[F64]]) -> F64:
        """Deformed contact points (n, 3), tool frame: the patch centroids blended by the stations' weights."""
        out_p = np.zeros((len(wts), 3))
        for i, (ws, cs) in enumerate(zip(wts, centroids, strict=True)):
            for (_, wk, _), c in zip(ws, cs, strict=True):
                out_p[i] += wk * c
        return out_p

    def sensor_contact_wrench(self, forces: F64, pts: F64, wts: Parts, centroids: list[list[F64]]) -> F64:
        """(n, 6) wrench the contact load exerts on the sensor, sensor frame, torque about its origin."""
        R_st, t_st = self.R_st, self.t_st
        f_s = forces @ R_st.T
        if self.load.station_forces is None:  # one direction: the blended point's moment is the patches' sum
            p_s = pts @ R_st.T + t_st
            return np.concatenate([f_s, np.cross(p_s, f_s)], axis=1)
        tau_s = np.zeros_like(f_s)  # patches with their own forces: the sum of each patch's moment
        for i, (ws, cs) in enumerate(zip(wts, centroids, strict=True)):
            for (_, _, f), c in zip(ws, cs, strict=True):
                tau_s[i] += np.cross(R_st @ c + t_st, R_st @ f)
        return np.concatenate([f_s, tau_s], axis=1)

    def deformed(self, parts: list[tuple[int, float, F64]]) -> F64:
        """The deformed surface vertices (S, 3), tool frame, under one sample's load parts."""
        disp = np.zeros_like(self.V0)
        for k, _, f in parts:
            disp += np.einsum("c,csk->sk", f, self.load.responses[k])
        return self.V0 + disp


def _ft_stream(cfg: SessionConfig, mech: _Mechanics, streams: _Streams) -> tuple[F64, F64]:
    """The F/T samples' noiseless wrench (bias + weight + contact) and the measured one (+ noise), (M, 6)."""
    t = mech.clock.ft_t
    forces, _, _, wts = mech.contact_state(t)
    cents = mech.patch_centroids(wts)
    pts = mech.contact_points_deformed(wts, cents)
    true = mech.bias[None, :] + mech.weight_wrench(t) + mech.sensor_contact_wrench(forces, pts, wts, cents)
    noise_sd = np.array([cfg.ft.noise_force_N] * 3 + [cfg.ft.noise_torque_Nm] * 3)
    return true, true + streams.ft.standard_normal(true.shape) * noise_sd


@dataclass(frozen=True)
class _FrameTruth:
    """The load of each depth frame (tool frame unless stated)."""

    forces: F64
    points_nominal: F64
    magnitude: F64
    parts: Parts
    points: F64
    wrench_sensor: F64
    fem_reaction: F64
    fem_moment_sensor: F64
    """FEM fixture reaction moment about the sensor origin, tool frame axes."""


def _frame_truth(mech: _Mechanics) -> _FrameTruth:
    load, n = mech.load, len(mech.clock.frame_t)
    forces, pts_nom, mag, wts = mech.contact_state(mech.clock.frame_t)
    cents = mech.patch_centroids(wts)
    pts = mech.contact_points_deformed(wts, cents)
    wrench = mech.sensor_contact_wrench(forces, pts, wts, cents)
    fem_reaction = np.zeros((n, 3))
    fem_moment_origin = np.zeros((n, 3))
    for i, ws in enumerate(wts):
        for k, _, f in ws:
            fem_reaction[i] += load.reactions[k] @ f
            fem_moment_origin[i] += load.reaction_moments[k] @ f
    # moment about the sensor origin, tool axes: M_p = M_0 - p × R, p = sensor origin in the tool frame
    sensor_in_tool = invert_pose(mech.rig.T_sensor_tool)[:3, 3]
    fem_moment_sensor = fem_moment_origin - np.cross(sensor_in_tool[None, :], fem_reaction)
    return _FrameTruth(forces, pts_nom, mag, wts, pts, wrench, fem_reaction, fem_moment_sensor)


# --- step 4: the static scene ------------------------------------------------------------------------------


def _static_scene(cfg: SessionConfig, tool: Any, rig: Rig) -> list[Mesh]:
    """The gripper (world frame) and the table top, rendered once."""
    meshes: list[Mesh] = []
    if cfg.rig.gripper:
        V0 = tool.surface_vertices_m
        gV, gF = user_gripper(tool) if cfg.user_tool else gripper_mesh(V0, float(tool.fixture.hi[0]) - 0.005)
        meshes.append((transform_points(rig.T_world_tool, gV), gF))
    if cfg.rig.table:
        meshes.append(box_mesh((-0.5, -0.8, -0.04), (1.3, 0.8, 0.0)))
    return meshes


# --- step 5: the log ---------------------------------------------------------------------------------------


class _SessionLog:
    """The session's topics on a :class:`~replay.sinks.logwriter.LogWriter`: each message serialized by
    :class:`RosMessages` and counted per topic (the count is the MCAP sequence number)."""

    def __init__(self, writer: LogWriter, msgs: RosMessages) -> None:
        self.writer, self.msgs = writer, msgs
        self.counts: dict[str, int] = {}
        self._conns: dict[str, int] = {}
        self._types: dict[str, str] = {}

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False) -> None:
        self._conns[topic] = self.writer.add_connection(
            topic, msgtype, typestore=self.msgs.ts, latching=1 if latched else None
        )
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        t = int(log_time_ns)
        data = self.msgs.serialize(msg, self._types[topic])
        self.writer.write(self._conns[topic], t, data, publish_time_ns=t, sequence=self.counts[topic])
        self.counts[topic] += 1


def _depth_topic(cfg: SessionConfig) -> str:
    compressed = cfg.camera.transport == "compressedDepth"
    return cfg.topics.depth + "/compressedDepth" if compressed else cfg.topics.depth


def _add_topics(log: _SessionLog, cfg: SessionConfig) -> None:
    topics = cfg.topics
    log.add_topic(topics.tf_static, "tf2_msgs/msg/TFMessage", latched=True)
    log.add_topic(topics.tf, "tf2_msgs/msg/TFMessage")
    log.add_topic(topics.camera_info, "sensor_msgs/msg/CameraInfo")
    compressed = cfg.camera.transport == "compressedDepth"
    log.add_topic(_depth_topic(cfg), "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image")
    log.add_topic(topics.wrench, "geometry_msgs/msg/WrenchStamped")
    if cfg.robustness.extra_topics:
        log.add_topic(topics.joint_states, "sensor_msgs/msg/JointState")
        log.add_topic(topics.color, "sensor_msgs/msg/Image")
        log.add_topic(topics.status, "std_msgs/msg/String")


SmallMessage = tuple[int, int, str, Any]
"""(log time ns, order among equal times, topic, message)."""


def _small_messages(
    cfg: SessionConfig, msgs: RosMessages, *, rig: Rig, clock: _Clock, ft_meas: F64, streams: _Streams
) -> list[SmallMessage]:
    """Every message but the depth frames' (TF, wrench, the extra topics), sorted by log time."""
    names, topics, rob = cfg.frame_names, cfg.topics, cfg.robustness
    t_first, t_end = clock.t_first, clock.t_end
    small: list[SmallMessage] = []
    statics = [
        msgs.transform("tfs", t_first, names.world, names.base, rig.T_world_base),
        msgs.transform("tfs", t_first, names.flange, names.ft_sensor, rig.T_flange_sensor),
        msgs.transform("tfs", t_first, names.ft_sensor, names.tool, rig.T_sensor_tool),
        msgs.transform("tfs", t_first, names.world, names.camera_link, rig.T_world_link),
        msgs.transform("tfs", t_first, names.camera_link, names.camera_optical, rig.T_link_optical),
    ]
    small.append((t_first - 1_000_000, 0, topics.tf_static, msgs.tf(statics)))
    T_world_sensor = rig.T_world_tool @ invert_pose(rig.T_sensor_tool)
    L_tf = clock.schedule.local_rotation(clock.tf_t)
    for t, L in zip(clock.tf_t, L_tf, strict=True):
        T_ws = T_world_sensor.copy()
        T_ws[:3, :3] = T_world_sensor[:3, :3] @ L
        T_bf = invert_pose(rig.T_world_base) @ T_ws @ invert_pose(rig.T_flange_sensor)
        tr = msgs.transform("tf", int(t), names.base, names.flange, T_bf)
        small.append((int(t) + _TF_LATENCY_NS, 1, topics.tf, msgs.tf([tr])))
    for j in range(len(clock.ft_t)):
        small.append(
            (int(clock.ft_log[j]), 2, topics.wrench,
             msgs.wrench("ft", int(clock.ft_stamp[j]), names.ft_sensor, ft_meas[j]))
        )
    if rob.extra_topics:
        q0 = np.array([0.0, -0.6, 0.0, -2.1, 0.0, 1.5, 0.8])
        for t in _times_ns(t_first, 100.0, t_end - 1):
            q = q0 + streams.extra.normal(scale=1e-4, size=7)
            small.append((int(t) + 300_000, 3, topics.joint_states, msgs.joint_state("js", int(t), q)))
        color = np.full((120, 160, 3), 128, dtype=np.uint8)
        for t in _times_ns(t_first, 5.0, t_end - 1):
            small.append(
                (int(t) + 20_000_000, 4, topics.color,
                 msgs.image("col", int(t), "camera_color_optical_frame", color, "rgb8"))
            )
        for t in _times_ns(t_first, 1.0, t_end - 1):
            small.append((int(t) + 100_000, 5, topics.status, msgs.string("state: holding tool")))
    small.sort(key=lambda e: (e[0], e[1]))
    return small


@dataclass
class _Scene:
    """What the depth frames are rendered from."""

    intrinsics: CameraIntrinsics
    T_world_optical: F64
    T_world_tool: F64
    faces: npt.NDArray[np.int32]
    n_static: int
    background: Any
    """The static scene's render (None: nothing static)."""


def _write_log(
    cfg: SessionConfig,
    log: _SessionLog,
    small: list[SmallMessage],
    *,
    mech: _Mechanics,
    truth: _FrameTruth,
    scene: _Scene,
    streams: _Streams,
    timings: dict[str, float],
    progress: Callable[[int, int], None] | None,
) -> npt.NDArray[np.float32]:
    """Render each frame's depth (the deformed tool over the static scene, then noise) and write it with its camera
    info, the small messages up to its log time before it; then the rest. Returns the deformed vertices (N, S, 3)
    of every frame, written or dropped."""
    names, clock, msgs = cfg.frame_names, mech.clock, log.msgs
    n = cfg.frames
    intr, T_wo = scene.intrinsics, scene.T_world_optical
    compressed = cfg.camera.transport == "compressedDepth"
    depth_topic = _depth_topic(cfg)
    vertices_out = np.zeros((n, mech.V0.shape[0], 3), dtype=np.float32)
    it: Iterator[SmallMessage] = iter(small)
    pending = next(it, None)
    for i in range(n):
        V = mech.deformed(truth.parts[i])
        vertices_out[i] = V
        if not clock.written[i]:
            if progress is not None:
                progress(i + 1, n)
            continue
        t0 = time.perf_counter()
        V_world = transform_points(scene.T_world_tool, V)
        roi = projected_roi(V_world, intrinsics=intr, T_world_cam=T_wo)
        front = render_depth([(V_world, scene.faces)], intrinsics=intr, T_world_cam=T_wo, roi=roi)
        res = front if scene.background is None else overlay(scene.background, front, id_offset=scene.n_static)
        t1 = time.perf_counter()
        depth = apply_depth_noise(res, intrinsics=intr, config=cfg.camera.noise, rng=streams.depth)
        data: npt.NDArray[Any] = encode_16uc1_mm(depth) if cfg.camera.encoding == "16UC1" else depth.astype(np.float32)
        t2 = time.perf_counter()
        log_t = int(clock.frame_log[i])
        while pending is not None and pending[0] <= log_t:
            log.write(pending[2], pending[0], pending[3])
            pending = next(it, None)
        stamp = int(clock.frame_stamp[i])
        if compressed:
            depth_msg = msgs.compressed_depth("depth", stamp, names.camera_optical, data, cfg.camera.encoding)
        else:
            depth_msg = msgs.image("depth", stamp, names.camera_optical, data, cfg.camera.encoding)
        log.write(depth_topic, log_t, depth_msg)
        log.write(cfg.topics.camera_info, log_t, msgs.camera_info("info", stamp, names.camera_optical, intr))
        timings["render"] += t1 - t0
        timings["noise"] += t2 - t1
        timings["write"] += time.perf_counter() - t2
        if progress is not None:
            progress(i + 1, n)
    t2 = time.perf_counter()
    while pending is not None:
        log.write(pending[2], pending[0], pending[3])
        pending = next(it, None)
    timings["write"] += time.perf_counter() - t2
    return vertices_out


# --- step 6: the truth sidecar -----------------------------------------------------------------------------


def _truth_arrays(
    cfg: SessionConfig,
    *,
    tool: Any,
    solver: Any,
    mech: _Mechanics,
    truth: _FrameTruth,
    ft_true: F64,
    vertices_out: npt.NDArray[np.float32],
    intr: CameraIntrinsics,
    streams: _Streams,
) -> dict[str, Any]:
    """The sidecar's arrays after ``format`` and ``version`` (:mod:`replay.simulate.truth`), in their order."""
    clock, load, rig, names, topics = mech.clock, mech.load, mech.rig, cfg.frame_names, cfg.topics
    V0 = mech.V0
    faces = tool.surface_faces.astype(np.int32)
    sample_face, sample_bary = surface_samples(V0, faces, cfg.truth_surface_samples, streams.truth)
    defl = vertices_out - V0[None].astype(np.float32)
    tip = int(np.argmax(V0[:, 0]))
    frame_t = clock.frame_t
    return {
        "object": np.array(tool.name),
        "material": np.array(solver.material.name),
        "frame_time_ns": frame_t,
        "frame_stamp_ns": clock.frame_stamp,
        "frame_log_time_ns": clock.frame_log,
        "frame_written": clock.written,
        "frame_static": (frame_t - clock.start) / clock.duration < load.t_static,
        "frame_loaded": truth.magnitude > 0,
        "faces": faces,
        "nominal_vertices_m": V0.astype(np.float64),
        "vertices_m": vertices_out,
        "deflection_m": defl.astype(np.float32),
        "surface_points_m": surface_points(vertices_out, faces, sample_face, sample_bary),
        "sample_face": sample_face,
        "sample_bary": sample_bary,
        "tip_vertex": np.array(tip, dtype=np.int64),
        "tip_deflection_m": (vertices_out[:, tip].astype(np.float64) - V0[tip]),
        "max_deflection_m": np.linalg.norm(defl.astype(np.float64), axis=2).max(axis=1),
        "contact_force_N": truth.forces,
        "contact_point_m": truth.points,
        "contact_point_nominal_m": truth.points_nominal,
        "contact_wrench_sensor": truth.wrench_sensor,
        "reaction_N": -truth.forces,
        "fem_reaction_N": truth.fem_reaction,
        "fem_reaction_moment_sensor_Nm": truth.fem_moment_sensor,
        "station_points_m": load.station_points,
        "station_cases": np.asarray(load.station_cases, dtype=np.int64),
        "station_forces_N": (
            load.station_forces if load.station_forces is not None else np.zeros((0, 3), dtype=np.float64)
        ),
        "fixture_box_m": np.asarray(tool.fixture.to_list(), dtype=np.float64),
        "gripper_rendered": np.array(bool(cfg.rig.gripper)),
        "tool_source": np.array("dataset" if cfg.dataset is not None else "spec" if cfg.mesh_file else "builtin"),
        "ft_time_ns": clock.ft_t,
        "ft_calibration_holds_ns": clock.schedule.holds_ns,
        "ft_calibration_rotations": clock.schedule.rotations,
        "ft_wrench": ft_true,
        "ft_bias_force_N": mech.bias[:3].copy(),
        "ft_bias_torque_Nm": mech.bias[3:].copy(),
        "ft_noise_force_N": np.array(cfg.ft.noise_force_N),
        "ft_noise_torque_Nm": np.array(cfg.ft.noise_torque_Nm),
        "mass_kg": np.array(mech.mass),
        "com_m": mech.com,
        "com_sensor_m": mech.com_s,
        "gravity_world_m_s2": mech.g_world,
        "camera_K": intr.K,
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
        "T_optical_tool": invert_pose(rig.T_world_optical) @ rig.T_world_tool,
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
        "topics": np.array([_depth_topic(cfg), topics.camera_info, topics.wrench, topics.tf, topics.tf_static]),
        "depth_encoding": np.array(cfg.camera.encoding),
        "depth_transport": np.array(cfg.camera.transport),
        "seed": np.array(cfg.seed, dtype=np.int64),
        "mesh_size_m": np.array(tool.tet_mesh.size_m),
        "E_Pa": np.array(solver.material.E_Pa),
        "nu": np.array(solver.material.nu),
    }


# --- the session -------------------------------------------------------------------------------------------


def simulate_session(
    out: str | os.PathLike[str],
    *,
    config: SessionConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SessionInfo:
    """Simulate a recorded session and write it to ``out`` plus the truth sidecar (see :mod:`replay.simulate`).

    ``out``: the log path (``.mcap`` / ``.bag`` appended when missing for those formats; a folder for
    ``ros2``). Both outputs are written atomically (temporary name in the same folder, then renamed; the sidecar
    first, so a log never appears without it). ``progress(done, total)`` is called after each depth frame. Raises
    :class:`SimulationError` / :class:`~virdo_est.errors.ConfigError` / :class:`~virdo_est.errors.DatasetError`
    for bad input.
    """
    cfg = config or SessionConfig()
    cfg.validate()
    t_wall = time.perf_counter()
    timings = {"mesh": 0.0, "fem": 0.0, "render": 0.0, "noise": 0.0, "write": 0.0}
    log_path = _log_path(Path(out), cfg.format)
    truth_path = truth_path_for(log_path)
    _atomic_target(log_path, cfg.overwrite, folder=cfg.format == "ros2")  # rosbag2: a folder
    _atomic_target(truth_path, cfg.overwrite)

    tool, solver, load = _tool_and_load(cfg, timings)
    rig = make_rig(cfg, tool.length_m, _camera_target(cfg, tool))
    streams = _Streams.make(cfg.seed)
    clock = _clock(cfg, streams)
    mech = _Mechanics(cfg, tool=tool, solver=solver, load=load, rig=rig, clock=clock)
    ft_true, ft_meas = _ft_stream(cfg, mech, streams)
    truth = _frame_truth(mech)

    static_meshes = _static_scene(cfg, tool, rig)
    intr = cfg.camera.intrinsics()
    # the static scene is rendered once; per frame only the tool, in the window its vertices project into
    t0 = time.perf_counter()
    background = (
        render_depth(static_meshes, intrinsics=intr, T_world_cam=rig.T_world_optical) if static_meshes else None
    )
    timings["render"] += time.perf_counter() - t0
    scene = _Scene(intr, rig.T_world_optical, rig.T_world_tool, tool.surface_faces.astype(np.int32),
                   len(static_meshes), background)

    fmt, settings = _WRITERS[cfg.format]
    with open_log_writer(log_path, fmt, ros2_storage=cfg.ros2_storage, **settings) as writer:
        msgs = RosMessages(ros1=cfg.format == "ros1")
        log = _SessionLog(writer, msgs)
        _add_topics(log, cfg)
        small = _small_messages(cfg, msgs, rig=rig, clock=clock, ft_meas=ft_meas, streams=streams)
        vertices_out = _write_log(
            cfg, log, small, mech=mech, truth=truth, scene=scene, streams=streams, timings=timings, progress=progress
        )
        arrays = _truth_arrays(
            cfg, tool=tool, solver=solver, mech=mech, truth=truth, ft_true=ft_true, vertices_out=vertices_out,
            intr=intr, streams=streams,
        )
        write_truth(truth_path, arrays)
        t0 = time.perf_counter()
        writer.close()  # the log last: it never appears without its truth sidecar
        timings["write"] += time.perf_counter() - t0

    all_log = [int(clock.t_first - 1_000_000), int(clock.frame_log[clock.written].max()), int(clock.ft_log.max()),
               int(clock.tf_t.max() + _TF_LATENCY_NS)]
    return SessionInfo(
        log_path=log_path,
        truth_path=truth_path,
        format=cfg.format,
        object=tool.name,
        frames=cfg.frames,
        depth_frames_written=int(clock.written.sum()),
        message_counts=dict(log.counts),
        start_ns=min(all_log),
        end_ns=max(all_log),
        peak_force_N=float(
            load.peak_N if load.station_forces is None else np.linalg.norm(load.station_forces, axis=1).max()
        ),
        max_deflection_m=float(arrays["max_deflection_m"].max()),
        wall_s=time.perf_counter() - t_wall,
        timings_s=timings,
    )
