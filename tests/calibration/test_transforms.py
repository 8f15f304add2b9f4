"""The 4×4 matrix helpers of calibration/transforms.py against scipy and RigidTransform (seeded random poses)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.transforms import (
    RigidTransform,
    invert_pose,
    pose_matrix,
    rotation_about,
    transform_points,
)

# tolerance 1e-12: products of a few unit-norm float64 matrices (round-off ~1e-16 per operation), on any CPU


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_rotation_about_matches_scipy(axis: str) -> None:
    for deg in (-170.0, -35.0, 0.0, 10.0, 90.0, 123.4):
        np.testing.assert_allclose(rotation_about(axis, deg),
                                   Rotation.from_euler(axis, deg, degrees=True).as_matrix(), atol=1e-12)


def test_pose_inverse_and_points_agree_with_rigid_transform() -> None:
    rng = np.random.default_rng(18)
    for _ in range(20):
        R = Rotation.random(random_state=rng).as_matrix()
        t = rng.normal(size=3)
        T = pose_matrix(R, t)
        np.testing.assert_array_equal(T[:3, :3], R)
        np.testing.assert_array_equal(T[:3, 3], t)
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
        np.testing.assert_allclose(T @ invert_pose(T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(invert_pose(T), RigidTransform.from_matrix(T).inverse().matrix, atol=1e-12)
        p = rng.normal(size=(7, 3))
        np.testing.assert_allclose(transform_points(T, p), RigidTransform.from_matrix(T).apply(p), atol=1e-12)
        np.testing.assert_allclose(transform_points(invert_pose(T), transform_points(T, p)), p, atol=1e-12)


def test_bad_shapes_and_axes_are_one_line_errors() -> None:
    with pytest.raises(CalibrationError, match="rotation axis must be 'x', 'y' or 'z', got 'w'"):
        rotation_about("w", 1.0)
    with pytest.raises(CalibrationError, match=r"rotation: expected a \(3, 3\) matrix, got shape \(2, 2\)"):
        pose_matrix(np.eye(2), np.zeros(3))
    with pytest.raises(CalibrationError, match="translation: expected 3 finite numbers"):
        pose_matrix(np.eye(3), [0.0, np.nan, 0.0])
    with pytest.raises(CalibrationError, match=r"expected shape \(4, 4\), got \(3, 3\)"):
        invert_pose(np.eye(3))
    with pytest.raises(CalibrationError, match=r"points \(N, 3\), got \(4, 4\) and \(3,\)"):
        transform_points(np.eye(4), np.zeros(3))
