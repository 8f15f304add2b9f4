"""The ground-truth sidecar of a simulated session: where it lies, how it is written and read.

The sidecar (:func:`truth_path_for`: ``run.mcap`` / ``run.bag`` / folder ``run`` →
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

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from replay.simulate.config import F64, SimulationError
from virdo_est.files import atomic_write

TRUTH_FORMAT = "virdo-est-session-truth"
TRUTH_VERSION = 1


def truth_path_for(log_path: str | os.PathLike[str]) -> Path:
    """The truth sidecar of a log: ``run.mcap`` / ``run.bag`` / folder ``run`` → ``run.truth.npz``."""
    p = Path(log_path)
    if p.suffix in (".mcap", ".bag", ".db3"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".truth.npz")



def find_truth(log_path: str | os.PathLike[str]) -> Path | None:
    """The truth sidecar of a log if one exists (``run.truth.npz`` or ``run.mcap.truth.npz``), else None."""
    p = Path(log_path)
    for cand in (truth_path_for(p), p.with_name(p.name + ".truth.npz")):
        if cand.is_file():
            return cand
    return None


def write_truth(path: Path, arrays: dict[str, Any]) -> None:
    """Write the sidecar atomically: ``format`` and ``version`` first, then ``arrays`` in their order (the keys of
    the module docstring's table)."""
    buf = io.BytesIO()
    np.savez(buf, format=np.array(TRUTH_FORMAT), version=np.array(TRUTH_VERSION, dtype=np.int64), **arrays)
    atomic_write(path, buf.getvalue())


def read_truth(path: str | os.PathLike[str]) -> dict[str, npt.NDArray[Any]]:
    """Every array of a sidecar (``np.load(path, allow_pickle=False)``), after checking its format and version;
    raises :class:`SimulationError` naming the file for anything else."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise SimulationError(f"{p}: not a readable truth sidecar ({exc})") from exc
    fmt = str(arrays.get("format", ""))
    version = int(arrays["version"]) if "version" in arrays else None
    if fmt != TRUTH_FORMAT or version != TRUTH_VERSION:
        raise SimulationError(
            f"{p}: not a {TRUTH_FORMAT} version {TRUTH_VERSION} sidecar (format {fmt!r}, version {version})"
        )
    return arrays


def surface_samples(
    V: F64, faces: npt.NDArray[np.int32], n: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.float32]]:
    """``n`` area-uniform samples on a triangle mesh: face indices (n,) and barycentric coordinates (n, 3)."""
    tri = V[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(faces), size=n, p=area / area.sum()).astype(np.int32)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1).astype(np.float32)
    return face, bary


def surface_points(
    vertices: npt.NDArray[np.float32],
    faces: npt.NDArray[np.int32],
    face: npt.NDArray[np.int32],
    bary: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]:
    """(N, P, 3) points of the samples on each frame's surface (vertices (N, S, 3))."""
    corners = vertices[:, faces[face]]  # (N, P, 3 corners, 3)
    out: npt.NDArray[np.float32] = np.einsum("npcd,pc->npd", corners, bary).astype(np.float32)
    return out

