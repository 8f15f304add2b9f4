"""Hand-eye calibration (AX = XB / AX = YB): camera <-> robot from pose pairs.

Inputs per pair ``i``: ``T_base_gripper[i]`` (the robot's forward kinematics: gripper -> base) and
``T_camera_target[i]`` (the calibration target seen by the camera, e.g. from solvePnP: target -> camera).

- ``eye_in_hand``: the camera rides on the gripper, the target is fixed in the world.
  Unknown ``X = T_gripper_camera`` (and the constant ``T_base_target``): ``A_i X B_i = Y``.
- ``eye_to_hand``: the camera is fixed, the target rides on the gripper.
  Unknown ``X = T_base_camera`` (and the constant ``T_gripper_target``): ``X B_i = A_i Y``.

A closed-form start from OpenCV's ``calibrateHandEye`` is refined by nonlinear least squares on virtual target
points (metres, so rotation and translation need no relative weighting).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.transforms import RigidTransform

FloatArray = NDArray[np.float64]
Setup = Literal["eye_in_hand", "eye_to_hand"]
SETUPS: tuple[str, ...] = ("eye_in_hand", "eye_to_hand")
METHODS: tuple[str, ...] = ("tsai", "park", "horaud", "andreff", "daniilidis")


class HandEyeError(CalibrationError):
    """The pose pairs do not determine the hand-eye transform."""


@dataclass(frozen=True)
class HandEyeResult:
    """A hand-eye calibration.

    ``transform``: ``T_gripper_camera`` (eye-in-hand) or ``T_base_camera`` (eye-to-hand), metres;
    ``target``: ``T_base_target`` (eye-in-hand) or ``T_gripper_target`` (eye-to-hand);
    ``parent``/``child``: the frame names of ``transform`` (parent <- child); ``rms_rotation_deg`` /
    ``rms_translation_m``: the spread of the per-pair implied ``target`` about the estimate (a consistency
    measure of the data).
    """

    transform: RigidTransform
    target: RigidTransform
    setup: str
    method: str
    n_pairs: int
    parent: str
    child: str
    rms_rotation_deg: float
    rms_translation_m: float


def _check_pairs(T_base_gripper: Sequence[RigidTransform], T_camera_target: Sequence[RigidTransform]) -> int:
    n = len(T_base_gripper)
    if n != len(T_camera_target):
        raise HandEyeError(f"hand-eye: {n} robot poses but {len(T_camera_target)} target poses (must match)")
    if n < 3:
        raise HandEyeError(f"hand-eye needs at least 3 pose pairs (with rotations about 2 axes), got {n}")
    # motion diversity: relative rotations of the robot about at least two non-parallel axes
    axes = []
    for i in range(1, n):
        rel = (T_base_gripper[0].rotation.inv() * T_base_gripper[i].rotation).as_rotvec()
        ang = float(np.linalg.norm(rel))
        if ang > np.deg2rad(5.0):
            axes.append(rel / ang)
    spread = 0.0
    for i in range(len(axes)):
        for j in range(i + 1, len(axes)):
            spread = max(spread, float(np.linalg.norm(np.cross(axes[i], axes[j]))))
    if spread < np.sin(np.deg2rad(10.0)):
        raise HandEyeError(
            "hand-eye: the robot poses rotate about a single axis (or barely rotate); record poses with "
            "rotations of 15 degrees or more about at least two different axes"
        )
    return n


def _opencv_start(A: Sequence[RigidTransform], B: Sequence[RigidTransform], setup: str, method: str) -> RigidTransform:
    import cv2

    flags = {
        "tsai": cv2.CALIB_HAND_EYE_TSAI,
        "park": cv2.CALIB_HAND_EYE_PARK,
        "horaud": cv2.CALIB_HAND_EYE_HORAUD,
        "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
        "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
    }
    gr = [a if setup == "eye_in_hand" else a.inverse() for a in A]
    R_g = [g.rotation_matrix for g in gr]
    t_g = [g.translation.reshape(3, 1) for g in gr]
    R_t = [b.rotation_matrix for b in B]
    t_t = [b.translation.reshape(3, 1) for b in B]
    R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=flags[method])
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise HandEyeError(f"hand-eye ({method}) returned NaN: the pose pairs are degenerate")
    U, _, Vt = np.linalg.svd(R)
    return RigidTransform(Rotation.from_matrix(U @ Vt), t)


def _implied_targets(
    X: RigidTransform, A: Sequence[RigidTransform], B: Sequence[RigidTransform], setup: str
) -> list[RigidTransform]:
    if setup == "eye_in_hand":
        return [a @ X @ b for a, b in zip(A, B, strict=True)]  # T_base_target
    return [a.inverse() @ X @ b for a, b in zip(A, B, strict=True)]  # T_gripper_target


def _mean_transform(ts: Sequence[RigidTransform]) -> RigidTransform:
    rots = Rotation.concatenate([t.rotation for t in ts])
    return RigidTransform(rots.mean(), np.mean([t.translation for t in ts], axis=0))


def calibrate_hand_eye(
    T_base_gripper: Sequence[RigidTransform],
    T_camera_target: Sequence[RigidTransform],
    *,
    setup: str = "eye_to_hand",
    method: str = "park",
    refine: bool = True,
    target_size_m: float = 0.2,
    robust: bool = False,
    base_frame: str = "base",
    gripper_frame: str = "gripper",
    camera_frame: str = "camera",
) -> HandEyeResult:
    """Solve the hand-eye problem from N >= 3 pose pairs (see the module docstring for the conventions).

    ``method``: the OpenCV closed form used as the start (tsai, park, horaud, andreff, daniilidis);
    ``refine``: nonlinear least squares over both unknowns on virtual target points spread over a square of
    ``target_size_m`` (``robust``: soft-L1 loss against outlier pairs).
    """
    if setup not in SETUPS:
        raise CalibrationError(f"hand-eye setup {setup!r}: expected one of {', '.join(SETUPS)}")
    if method not in METHODS:
        raise CalibrationError(f"hand-eye method {method!r}: expected one of {', '.join(METHODS)}")
    n = _check_pairs(T_base_gripper, T_camera_target)
    A, B = list(T_base_gripper), list(T_camera_target)
    X = _opencv_start(A, B, setup, method)
    Y = _mean_transform(_implied_targets(X, A, B, setup))
    if refine:
        h = target_size_m / 2
        C = np.array([[x, y, 0.0] for x in (-h, 0.0, h) for y in (-h, 0.0, h)])
        Am = np.stack([a.matrix for a in A])
        Bm = np.stack([b.matrix for b in B])

        def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray]:
            Xm = np.eye(4)
            Xm[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix()
            Xm[:3, 3] = p[3:6]
            Ym = np.eye(4)
            Ym[:3, :3] = Rotation.from_rotvec(p[6:9]).as_matrix()
            Ym[:3, 3] = p[9:12]
            return Xm, Ym

        def residual(p: FloatArray) -> FloatArray:
            Xm, Ym = unpack(p)
            if setup == "eye_in_hand":
                L = Am @ Xm @ Bm  # (n, 4, 4) T_base_target per pair
                Rr = np.broadcast_to(Ym, L.shape)
            else:
                L = Xm @ Bm  # T_base_target via the camera
                Rr = Am @ Ym  # T_base_target via the robot
            pl = L[:, :3, :3] @ C.T + L[:, :3, 3:4]
            pr = Rr[:, :3, :3] @ C.T + Rr[:, :3, 3:4]
            return np.asarray((pl - pr).ravel(), dtype=np.float64)

        p0 = np.concatenate([X.rotation.as_rotvec(), X.translation, Y.rotation.as_rotvec(), Y.translation])
        sol = least_squares(residual, p0, method="trf", loss="soft_l1" if robust else "linear", f_scale=0.005)
        if not np.all(np.isfinite(sol.x)):
            raise HandEyeError("hand-eye refinement diverged (non-finite result)")
        X = RigidTransform.from_rotvec(sol.x[:3], sol.x[3:6])
        Y = RigidTransform.from_rotvec(sol.x[6:9], sol.x[9:12])
    implied = _implied_targets(X, A, B, setup)
    rot_err = np.array([Y.angle_to(t) for t in implied])
    tr_err = np.array([Y.distance_to(t) for t in implied])
    parent = gripper_frame if setup == "eye_in_hand" else base_frame
    return HandEyeResult(
        transform=X,
        target=Y,
        setup=setup,
        method=method + ("+lsq" if refine else ""),
        n_pairs=n,
        parent=parent,
        child=camera_frame,
        rms_rotation_deg=float(np.rad2deg(np.sqrt(np.mean(rot_err**2)))),
        rms_translation_m=float(np.sqrt(np.mean(tr_err**2))),
    )


POSE_PAIR_COLUMNS = (
    "robot_tx", "robot_ty", "robot_tz", "robot_qx", "robot_qy", "robot_qz", "robot_qw",
    "target_tx", "target_ty", "target_tz", "target_qx", "target_qy", "target_qz", "target_qw",
)  # fmt: skip


def load_pose_pairs_csv(path: str | Path) -> tuple[list[RigidTransform], list[RigidTransform]]:
    """Read pose pairs from a CSV with a header holding :data:`POSE_PAIR_COLUMNS` (metres, quaternions x y
    z w): ``robot_*`` = ``T_base_gripper``, ``target_*`` = ``T_camera_target``. Extra columns are ignored."""
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [c for c in POSE_PAIR_COLUMNS if c not in header]
            if missing:
                raise CalibrationError(f"{p}: pose-pair CSV lacks column(s) {', '.join(missing)}")
            A: list[RigidTransform] = []
            B: list[RigidTransform] = []
            for line, raw_row in enumerate(reader, start=2):
                row = {k.strip(): v for k, v in raw_row.items() if k is not None}
                try:
                    v = [float(row[c]) for c in POSE_PAIR_COLUMNS]
                except (TypeError, ValueError) as exc:
                    raise CalibrationError(f"{p}:{line}: not a number in a pose column ({exc})") from exc
                try:
                    A.append(RigidTransform.from_quat_xyzw(v[0:3], v[3:7]))
                    B.append(RigidTransform.from_quat_xyzw(v[7:10], v[10:14]))
                except CalibrationError as exc:
                    raise CalibrationError(f"{p}:{line}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{p}: not a text CSV file ({exc.reason})") from exc
    return A, B


def pose_pairs_from_tf(
    buffer: Any,
    stamps_ns: Sequence[int],
    *,
    base_frame: str,
    gripper_frame: str,
    camera_frame: str,
    target_frame: str,
    settle_ns: int = 100_000_000,
    max_motion_m: float = 0.001,
    max_motion_deg: float = 0.2,
    min_step_deg: float = 2.0,
    min_step_m: float = 0.005,
) -> tuple[list[RigidTransform], list[RigidTransform]]:
    """Pose pairs (``T_base_gripper``, ``T_camera_target``) from a TF buffer at the stamps of target detections.

    A stamp is kept when the robot is still within ``settle_ns`` either side of it (moves less than
    ``max_motion_m`` / ``max_motion_deg``; detections during motion are badly synchronised) and its pose
    differs from the last kept one by ``min_step_deg`` or ``min_step_m`` (repeats add no information).
    ``buffer`` is a :class:`calibration.tf.TFBuffer`.
    """
    from calibration.tf import TFError

    A: list[RigidTransform] = []
    B: list[RigidTransform] = []
    for s in sorted(int(x) for x in stamps_ns):
        try:
            a = buffer.lookup(base_frame, gripper_frame, s)
            b = buffer.lookup(camera_frame, target_frame, s)
        except TFError:
            continue
        still = True
        for ds in (-settle_ns, settle_ns):
            if buffer.can_transform(base_frame, gripper_frame, s + ds):
                o = buffer.lookup(base_frame, gripper_frame, s + ds)
                if a.distance_to(o) > max_motion_m or np.rad2deg(a.angle_to(o)) > max_motion_deg:
                    still = False
        if not still:
            continue
        if A and A[-1].distance_to(a) < min_step_m and np.rad2deg(A[-1].angle_to(a)) < min_step_deg:
            continue
        A.append(a)
        B.append(b)
    return A, B
