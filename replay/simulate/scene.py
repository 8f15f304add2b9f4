"""The physical scene of a simulated session: the rig's TF chain and camera, the wrist's calibration motion, the
gripper and the table as box meshes (world frame z up, metres; see :mod:`replay.simulate`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import trimesh

from calibration.transforms import invert_pose, pose_matrix, rotation_about, transform_points
from replay.simulate.config import CAL_POSES, F64, RigConfig, SessionConfig, SimulationError
from virdo_est.render import look_at

Mesh = tuple[F64, npt.NDArray[np.int32]]
"""A triangle mesh: vertices (V, 3) float64 metres and outward triangles (F, 3) int32."""


def box_mesh(lo: npt.ArrayLike, hi: npt.ArrayLike) -> Mesh:
    """An axis-aligned box from corner ``lo`` (3,) to corner ``hi`` (3,), metres: 8 vertices, 12 outward triangles.

    Written out rather than ``trimesh.creation.box(bounds=...)``: trimesh puts the far corners at ``lo + (hi - lo)``
    (an ulp off ``hi``) and splits the faces along the other diagonals, and that moves single depth pixels (one
    pixel in each of 10 of the 150 frames of ``benchmarks/identity.py``'s spatula session), so the simulated logs
    would no longer be byte-identical to the ones recorded before."""
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    V = np.array(
        [[hi_[0] if i & 1 else lo_[0], hi_[1] if i & 2 else lo_[1], hi_[2] if i & 4 else lo_[2]] for i in range(8)]
    )
    F = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
         [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
        dtype=np.int32,
    )
    return V, F


def merge_meshes(meshes: list[Mesh]) -> Mesh:
    """One mesh of several (``trimesh.util.concatenate``: vertices stacked, faces re-indexed)."""
    merged = trimesh.util.concatenate([trimesh.Trimesh(V, F, process=False) for V, F in meshes])
    assert isinstance(merged, trimesh.Trimesh)
    return np.asarray(merged.vertices, dtype=np.float64), np.asarray(merged.faces, dtype=np.int32)


@dataclass(frozen=True)
class Rig:
    T_world_base: F64
    T_base_flange: F64
    T_flange_sensor: F64
    T_sensor_tool: F64
    T_world_tool: F64
    T_world_link: F64
    T_link_optical: F64
    T_world_optical: F64


def make_rig(cfg: SessionConfig, tool_length_m: float, target_tool_m: F64 | None = None) -> Rig:
    """The TF chain and the camera; ``target_tool_m`` (3,): the point the camera aims at, tool frame (None: 65 %
    along the tool axis from the origin, the built-in tools' framing)."""
    rig = cfg.rig
    R_wt = rotation_about("z", rig.tool_yaw_deg) @ rotation_about("y", rig.tool_pitch_deg)
    T_world_tool = pose_matrix(R_wt, rig.tool_position_m)
    # tool x = sensor z (out of the flange), tool y = sensor y, tool z = -sensor x
    R_st = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    if rig.sensor_roll_deg:
        R_st = rotation_about("z", -rig.sensor_roll_deg) @ R_st  # the sensor's frame turned by +roll about its z axis
    T_sensor_tool = pose_matrix(R_st, (0.0, 0.0, rig.grip_offset_m))
    T_world_sensor = T_world_tool @ invert_pose(T_sensor_tool)
    T_flange_sensor = pose_matrix(rotation_about("z", rig.sensor_yaw_deg), (0.0, 0.0, rig.sensor_offset_m))
    T_world_flange = T_world_sensor @ invert_pose(T_flange_sensor)
    T_world_base = pose_matrix(rotation_about("z", rig.base_yaw_deg), rig.base_position_m)
    T_base_flange = invert_pose(T_world_base) @ T_world_flange
    cam = cfg.camera
    target = (
        np.asarray(cam.target_m, dtype=np.float64)
        if cam.target_m is not None
        else transform_points(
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
    T_link_optical = pose_matrix(R_lo, (0.0, 0.015, 0.0))
    T_world_link = T_world_optical @ invert_pose(T_link_optical)
    return Rig(
        T_world_base,
        T_base_flange,
        T_flange_sensor,
        T_sensor_tool,
        T_world_tool,
        T_world_link,
        T_link_optical,
        T_world_optical,
    )


def gripper_mesh(
    nominal: F64,
    grip_x: float,
    *,
    x0: float = 0.0,
    held: npt.NDArray[np.bool_] | None = None,
    palm_behind: bool = True,
) -> Mesh:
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
        palm = box_mesh((x0 - 0.045, yc - 0.04, zc - 0.035), (x0 - 0.005, yc + 0.04, zc + 0.035))
    else:
        palm = box_mesh((x0 - 0.005, yc - 0.04, z1 + gap + 0.012), (grip_x, yc + 0.04, z1 + gap + 0.05))
    top = box_mesh((x0 - 0.005, yc - half_w, z1 + gap), (grip_x, yc + half_w, z1 + gap + 0.012))
    bottom = box_mesh((x0 - 0.005, yc - half_w, z0 - gap - 0.012), (grip_x, yc + half_w, z0 - gap))
    return merge_meshes([palm, top, bottom])


def user_gripper(tool: Any) -> Mesh:
    """The gripper of a user's tool: the fingers close on the surface inside its fixture box (the spec's
    ``[fixture]``), over that stretch along x; the palm behind them when the grip is at the tool's end."""
    V0 = tool.surface_vertices_m
    held = tool.fixture.contains(V0)
    if not held.any():
        raise SimulationError(f"the fixture box {tool.fixture.to_list()} of {tool.name!r} holds no surface vertex")
    x0, x1 = float(V0[held, 0].min()), float(V0[held, 0].max())
    grip_x = x1 - 0.005 if x1 - x0 > 0.01 else x1
    at_end = x0 <= float(V0[:, 0].min()) + 1e-3
    return gripper_mesh(V0, grip_x, x0=x0, held=held, palm_behind=at_end)



@dataclass(frozen=True)
class CalibrationSchedule:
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
    def make(cls, rig: RigConfig, start_ns: int) -> CalibrationSchedule:
        P = rig.ft_calibration_poses
        if P == 0:
            return cls(start_ns, np.zeros((0, 3, 3)), np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
        hold, move = int(rig.ft_calibration_hold_s * 1e9), int(rig.ft_calibration_move_s * 1e9)
        rest = hold // 2
        total = P * (move + hold) + move + rest
        t0 = start_ns - total
        rots = np.stack([rotation_about("z", roll) @ rotation_about("y", pitch) for roll, pitch in CAL_POSES[:P]])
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

