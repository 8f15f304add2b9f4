from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import (
    CalibrationError,
    HandEyeError,
    RigidTransform,
    calibrate_hand_eye,
    load_pose_pairs_csv,
)
from calibration.handeye import POSE_PAIR_COLUMNS


def noisy(T: RigidTransform, rng: np.random.Generator, deg: float, m: float) -> RigidTransform:
    dR = Rotation.from_rotvec(rng.normal(0, np.deg2rad(deg), 3))
    return RigidTransform(dR * T.rotation, T.translation + rng.normal(0, m, 3))


def poses(rng: np.random.Generator, n: int) -> list[RigidTransform]:
    out = []
    for _ in range(n):
        R = Rotation.from_rotvec(rng.uniform(-1, 1, 3) * np.deg2rad(35))
        out.append(RigidTransform(R, np.array([0.5, 0.0, 0.4]) + rng.uniform(-0.12, 0.12, 3)))
    return out


def simulate(setup: str, seed: int, n: int = 30):
    rng = np.random.default_rng(seed)
    X = RigidTransform(Rotation.from_euler("xyz", [170, -20, 95], degrees=True), np.array([0.6, -0.4, 0.9]))
    if setup == "eye_in_hand":
        X = RigidTransform(Rotation.from_euler("xyz", [5, -10, 90], degrees=True), np.array([0.03, -0.05, 0.08]))
    Y = RigidTransform(Rotation.from_euler("xyz", [10, 5, -30], degrees=True), np.array([0.02, 0.01, 0.12]))
    if setup == "eye_in_hand":
        Y = RigidTransform(Rotation.from_euler("xyz", [180, 0, 20], degrees=True), np.array([0.6, 0.1, 0.0]))
    A = poses(rng, n)  # T_base_gripper
    # T_camera_target = X^-1 A^-1 Y (eye-in-hand), X^-1 A Y (eye-to-hand)
    B = [X.inverse() @ (a.inverse() if setup == "eye_in_hand" else a) @ Y for a in A]
    A_n = [noisy(a, rng, 0.01, 0.05e-3) for a in A]
    B_n = [noisy(b, rng, 0.05, 0.2e-3) for b in B]
    return X, Y, A_n, B_n


@pytest.mark.parametrize("setup", ["eye_in_hand", "eye_to_hand"])
def test_hand_eye_recovers_the_transform_within_1mm_and_0_1deg(setup: str) -> None:
    X, Y, A, B = simulate(setup, seed=11)
    res = calibrate_hand_eye(A, B, setup=setup, base_frame="base_link", camera_frame="cam_optical")
    err_deg = np.rad2deg(res.transform.angle_to(X))
    err_m = res.transform.distance_to(X)
    assert err_deg < 0.1, err_deg
    assert err_m < 1e-3, err_m
    assert res.target.distance_to(Y) < 2e-3
    assert res.n_pairs == 30
    assert res.child == "cam_optical"
    assert res.parent == ("gripper" if setup == "eye_in_hand" else "base_link")
    assert res.rms_translation_m < 5e-3


def test_refinement_is_no_worse_than_the_closed_form() -> None:
    X, _, A, B = simulate("eye_to_hand", seed=12)
    plain = calibrate_hand_eye(A, B, setup="eye_to_hand", refine=False, method="tsai")
    refined = calibrate_hand_eye(A, B, setup="eye_to_hand", method="tsai")
    assert refined.transform.distance_to(X) <= plain.transform.distance_to(X) + 1e-4


def test_degenerate_pose_sets_are_refused() -> None:
    X, Y, A, B = simulate("eye_to_hand", seed=13)
    with pytest.raises(HandEyeError, match="at least 3"):
        calibrate_hand_eye(A[:2], B[:2])
    with pytest.raises(HandEyeError, match="must match"):
        calibrate_hand_eye(A, B[:-1])
    # rotations about a single axis only
    A1 = [RigidTransform(Rotation.from_euler("z", [[a]], degrees=True)[0], np.array([0.5, 0, 0.4])) for a in
          range(0, 90, 10)]  # fmt: skip
    B1 = [X.inverse() @ a @ Y for a in A1]
    with pytest.raises(HandEyeError, match="single axis"):
        calibrate_hand_eye(A1, B1)
    with pytest.raises(CalibrationError, match="setup 'eye_on_head'"):
        calibrate_hand_eye(A, B, setup="eye_on_head")


def test_pose_pairs_csv(tmp_path: Path) -> None:
    X, _, A, B = simulate("eye_to_hand", seed=14)
    rows = [",".join(POSE_PAIR_COLUMNS)]
    for a, b in zip(A, B, strict=True):
        rows.append(",".join(f"{v:.12g}" for v in [*a.translation, *a.quaternion_xyzw, *b.translation,
                                                    *b.quaternion_xyzw]))  # fmt: skip
    path = tmp_path / "pairs.csv"
    path.write_text("\n".join(rows) + "\n")
    A2, B2 = load_pose_pairs_csv(path)
    assert len(A2) == len(A)
    res = calibrate_hand_eye(A2, B2)
    assert res.transform.distance_to(X) < 1e-3
    bad = tmp_path / "bad.csv"
    bad.write_text("robot_tx,robot_ty\n1,2\n")
    with pytest.raises(CalibrationError, match=r"lacks column.*robot_tz"):
        load_pose_pairs_csv(bad)
    rows[3] = rows[3].replace(rows[3].split(",")[2], "abc", 1)
    bad.write_text("\n".join(rows))
    with pytest.raises(CalibrationError, match=r"bad.csv:4: not a number"):
        load_pose_pairs_csv(bad)
