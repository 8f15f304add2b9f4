"""Rigid transforms: a small frozen record on top of :class:`scipy.spatial.transform.Rotation`.

Naming convention: ``T_a_b`` maps coordinates of a point in frame ``b`` to frame ``a``
(``p_a = T_a_b.apply(p_b)``), so chains read ``T_base_obj = T_base_grip @ T_grip_obj``.
Quaternions are always (x, y, z, w), as ROS ``geometry_msgs/Quaternion`` and scipy's default.
Translations are metres, float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]


def _vec3(value: ArrayLike, *, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: expected 3 finite numbers, got shape {arr.shape} {arr.ravel()[:6]}")
    return arr


def _quat_xyzw(value: ArrayLike, *, name: str) -> FloatArray:
    q = np.asarray(value, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise CalibrationError(f"{name}: expected 4 finite numbers (x, y, z, w), got shape {q.shape}")
    n = float(np.linalg.norm(q))
    if not 0.9 < n < 1.1:
        raise CalibrationError(f"{name}: quaternion (x, y, z, w) {q.tolist()} is not unit length (norm {n:.4g})")
    return q / n


@dataclass(frozen=True)
class RigidTransform:
    """A rigid transform ``T_a_b``: ``p_a = R @ p_b + t``.

    ``rotation``: scipy ``Rotation`` (a single rotation); ``translation``: (3,) float64, metres, expressed in
    the target frame ``a``.
    """

    rotation: Rotation = field(default_factory=Rotation.identity)
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))
    _R: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.rotation.single:
            raise CalibrationError("RigidTransform.rotation must be a single rotation, not a stack")
        object.__setattr__(self, "translation", _vec3(self.translation, name="translation"))
        R = np.asarray(self.rotation.as_matrix(), dtype=np.float64)
        R.setflags(write=False)
        object.__setattr__(self, "_R", R)  # cached for apply(): a matmul beats Rotation.apply on large clouds

    # construction -----------------------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> RigidTransform:
        """The identity transform."""
        return cls()

    @classmethod
    def from_matrix(cls, T: ArrayLike) -> RigidTransform:
        """From a (4, 4) homogeneous matrix (the rotation block must be orthonormal to 1e-6)."""
        M = np.asarray(T, dtype=np.float64)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise CalibrationError(f"transform matrix: expected a finite (4, 4) array, got shape {M.shape}")
        R = M[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CalibrationError("transform matrix: the rotation block is not a proper rotation")
        if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0]):
            raise CalibrationError(f"transform matrix: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
        return cls(Rotation.from_matrix(R), M[:3, 3].copy())

    @classmethod
    def from_quat_xyzw(cls, translation: ArrayLike, quaternion_xyzw: ArrayLike) -> RigidTransform:
        """From a translation (3,) in metres and a unit quaternion (x, y, z, w)."""
        q = _quat_xyzw(quaternion_xyzw, name="quaternion_xyzw")
        return cls(Rotation.from_quat(q), _vec3(translation, name="translation"))

    @classmethod
    def from_rotvec(cls, rotvec: ArrayLike, translation: ArrayLike) -> RigidTransform:
        """From a rotation vector (3,) in radians and a translation (3,) in metres."""
        return cls(Rotation.from_rotvec(_vec3(rotvec, name="rotvec")), _vec3(translation, name="translation"))

    # views ------------------------------------------------------------------------------------------------
    @property
    def matrix(self) -> FloatArray:
        """(4, 4) float64 homogeneous matrix."""
        M = np.eye(4)
        M[:3, :3] = self.rotation.as_matrix()
        M[:3, 3] = self.translation
        return M

    @property
    def quaternion_xyzw(self) -> FloatArray:
        """(4,) float64 unit quaternion (x, y, z, w) with w >= 0."""
        q = np.asarray(self.rotation.as_quat(), dtype=np.float64)
        return -q if q[3] < 0 else q

    @property
    def rotation_matrix(self) -> FloatArray:
        """(3, 3) float64 rotation matrix (a copy)."""
        return np.array(self._R)

    # algebra ----------------------------------------------------------------------------------------------
    def inverse(self) -> RigidTransform:
        """``T_b_a`` from ``T_a_b``."""
        inv = self.rotation.inv()
        return RigidTransform(inv, -inv.apply(self.translation))

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        """Composition: ``(T_a_b @ T_b_c) = T_a_c``."""
        if not isinstance(other, RigidTransform):
            return NotImplemented
        return RigidTransform(self.rotation * other.rotation, self.rotation.apply(other.translation) + self.translation)

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points (N, 3) or (3,) from the source frame to the target frame; float64, metres."""
        P = np.asarray(points, dtype=np.float64)
        if P.shape[-1:] != (3,) or P.ndim not in (1, 2):
            raise CalibrationError(f"points: expected shape (N, 3) or (3,), got {P.shape}")
        return np.asarray(P @ self._R.T + self.translation, dtype=np.float64)

    def apply_vectors(self, vectors: ArrayLike) -> FloatArray:
        """Rotate direction vectors (N, 3) or (3,) (forces, normals) from the source to the target frame."""
        V = np.asarray(vectors, dtype=np.float64)
        if V.shape[-1:] != (3,) or V.ndim not in (1, 2):
            raise CalibrationError(f"vectors: expected shape (N, 3) or (3,), got {V.shape}")
        return np.asarray(V @ self._R.T, dtype=np.float64)

    def interpolate(self, other: RigidTransform, alpha: float) -> RigidTransform:
        """Slerp the rotation and lerp the translation: ``alpha = 0`` gives self, ``1`` gives ``other``."""
        return interpolate_transforms(self, other, alpha)

    def angle_to(self, other: RigidTransform) -> float:
        """Rotation angle in radians between the two rotations."""
        return float((self.rotation.inv() * other.rotation).magnitude())

    def distance_to(self, other: RigidTransform) -> float:
        """Euclidean distance in metres between the two translations."""
        return float(np.linalg.norm(self.translation - other.translation))


def interpolate_transforms(a: RigidTransform, b: RigidTransform, alpha: float) -> RigidTransform:
    """Slerp rotation / lerp translation between ``a`` (alpha 0) and ``b`` (alpha 1)."""
    rel = a.rotation.inv() * b.rotation
    rot = a.rotation * Rotation.from_rotvec(rel.as_rotvec() * alpha)
    return RigidTransform(rot, (1.0 - alpha) * a.translation + alpha * b.translation)


def stack_matrices(transforms: Sequence[RigidTransform]) -> FloatArray:
    """(N, 4, 4) float64 matrices of a sequence of transforms."""
    return np.stack([t.matrix for t in transforms]) if transforms else np.zeros((0, 4, 4))


# 4×4 matrices ---------------------------------------------------------------------------------------------
# For code that composes homogeneous matrices directly (the simulator's rig): exact matrix products, with no
# round trip through a quaternion (so a chain of them gives the same bits as the hand-written products).


def rotation_about(axis: str, angle_deg: float) -> FloatArray:
    """(3, 3) float64 rotation by ``angle_deg`` degrees (right-handed) about the frame's ``x``, ``y`` or ``z`` axis."""
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
    raise CalibrationError(f"rotation axis must be 'x', 'y' or 'z', got {axis!r}")


def pose_matrix(rotation: ArrayLike, translation: ArrayLike) -> FloatArray:
    """(4, 4) float64 ``T_a_b`` from its rotation (3, 3) and translation (3,) in metres."""
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape != (3, 3):
        raise CalibrationError(f"rotation: expected a (3, 3) matrix, got shape {R.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = _vec3(translation, name="translation")
    return T


def invert_pose(T: ArrayLike) -> FloatArray:
    """``T_b_a`` (4, 4) of a rigid ``T_a_b`` (4, 4): ``[Rᵀ, −Rᵀ t]``."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise CalibrationError(f"transform matrix: expected shape (4, 4), got {M.shape}")
    R = M[:3, :3]
    return pose_matrix(R.T, -R.T @ M[:3, 3])


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """Points (N, 3) of frame ``b`` in frame ``a`` by the (4, 4) ``T_a_b``: ``p @ Rᵀ + t``; float64, metres."""
    M = np.asarray(T, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    if M.shape != (4, 4) or P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationError(f"transform_points: expected T (4, 4) and points (N, 3), got {M.shape} and {P.shape}")
    out: FloatArray = P @ M[:3, :3].T + M[:3, 3]
    return out
