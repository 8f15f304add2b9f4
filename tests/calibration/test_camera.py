from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from calibration import (
    CalibrationError,
    Intrinsics,
    IntrinsicsOverride,
    Roi,
    depth_to_points,
    project_points,
    roi_of_points,
)

D_PLUMB = (0.1, -0.05, 0.001, -0.0015, 0.01)


def test_depth_points_reprojection_returns_the_pixels(intrinsics: Intrinsics) -> None:
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 2.0, size=(intrinsics.height, intrinsics.width)).astype(np.float32)
    depth[5, 7] = np.nan
    depth[9, 11] = 0.0
    dp = depth_to_points(depth, intrinsics)
    assert len(dp.points) == intrinsics.width * intrinsics.height - 2
    uv = project_points(dp.points, intrinsics)
    np.testing.assert_allclose(uv, dp.pixels.astype(np.float64), atol=1e-6)
    np.testing.assert_allclose(dp.points[:, 2], depth[dp.pixels[:, 1], dp.pixels[:, 0]], rtol=1e-6)
    # an ROI gives the same points for its pixels
    roi = Roi(10, 20, 50, 40)
    sub = depth_to_points(depth, intrinsics, roi=roi)
    assert sub.pixels[:, 0].min() == 10
    assert sub.pixels[:, 0].max() == 49
    assert sub.pixels[:, 1].min() == 20
    assert sub.pixels[:, 1].max() == 39
    full = {tuple(p): x for p, x in zip(dp.pixels.tolist(), dp.points, strict=True)}
    for p, x in zip(sub.pixels.tolist()[::97], sub.points[::97], strict=True):
        np.testing.assert_allclose(full[tuple(p)], x)


def test_plumb_bob_back_projection_agrees_with_opencv(intrinsics: Intrinsics) -> None:
    intr = Intrinsics(**{**intrinsics.__dict__, "D": D_PLUMB})
    depth = np.full((intr.height, intr.width), 0.8, dtype=np.float32)
    dp = depth_to_points(depth, intr)
    # OpenCV projects our points (its own distortion model) back onto the pixel grid
    uv, _ = cv2.projectPoints(dp.points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, np.array(D_PLUMB))
    np.testing.assert_allclose(uv.reshape(-1, 2), dp.pixels, atol=1e-4)
    # and ignoring the distortion would have been a real error at the corners (mm at 0.8 m)
    plain = depth_to_points(depth, intrinsics)
    assert np.max(np.linalg.norm(plain.points - dp.points, axis=1)) > 0.01
    np.testing.assert_allclose(project_points(dp.points, intr), dp.pixels, atol=1e-6)


def test_rendered_plane_comes_back_planar(intrinsics: Intrinsics) -> None:
    intr = Intrinsics(**{**intrinsics.__dict__, "D": D_PLUMB})
    # render a tilted plane n.x = d with OpenCV's undistortion (an implementation independent of ours)
    n = np.array([0.2, -0.3, 1.0])
    n /= np.linalg.norm(n)
    d = 0.9
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xy = (
        cv2.undistortPointsIter(pix, intr.K, np.array(D_PLUMB), None, None, crit)
        if hasattr(cv2, "undistortPointsIter")
        else cv2.undistortPoints(pix, intr.K, np.array(D_PLUMB), None, None, None, crit)
    )
    rays = np.c_[xy.reshape(-1, 2), np.ones(len(pix))]
    depth = (d / (rays @ n)).reshape(intr.height, intr.width)
    P = depth_to_points(depth.astype(np.float64), intr).points
    c = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c, full_matrices=False)
    resid = (P - c) @ Vt[2]
    assert np.max(np.abs(resid)) < 0.5e-3
    assert abs(abs(Vt[2] @ n) - 1.0) < 1e-6
    # float32 metres: still planar to well under 0.5 mm
    P32 = depth_to_points(depth.astype(np.float32), intr).points
    assert np.max(np.abs((P32 - c) @ Vt[2])) < 0.5e-3


def test_millimetre_and_metre_depth_agree(intrinsics: Intrinsics) -> None:
    rng = np.random.default_rng(4)
    mm = rng.integers(300, 2000, size=(intrinsics.height, intrinsics.width)).astype(np.uint16)
    mm[0, 0] = 0
    a = depth_to_points(mm, intrinsics)
    b = depth_to_points(mm.astype(np.float32) / 1000.0, intrinsics)
    c = depth_to_points(mm.astype(np.float32), intrinsics, depth_scale_m=1e-3)
    np.testing.assert_allclose(a.points, b.points, rtol=1e-6)
    np.testing.assert_allclose(a.points, c.points, rtol=1e-6)
    assert len(a.points) == mm.size - 1
    assert a.points[:, 2].min() >= 0.3
    assert a.points[:, 2].max() < 2.0


def test_depth_shape_and_dtype_errors(intrinsics: Intrinsics) -> None:
    with pytest.raises(CalibrationError, match="intrinsics are 160x120"):
        depth_to_points(np.zeros((10, 10), np.float32), intrinsics)
    with pytest.raises(CalibrationError, match="dtype"):
        depth_to_points(np.zeros((120, 160), bool), intrinsics)
    with pytest.raises(CalibrationError, match="fx must be"):
        Intrinsics(width=10, height=10, fx=0.0, fy=1.0, cx=5, cy=5)


def test_from_camera_info_with_override() -> None:
    info = SimpleNamespace(
        K=np.array([500.0, 0, 320, 0, 501.0, 240, 0, 0, 1]),
        D=np.array(D_PLUMB),
        distortion_model="plumb_bob",
        P=np.array([480.0, 0, 322, 0, 0, 481.0, 241, 0, 0, 0, 1, 0]),
        width=640,
        height=480,
        frame_id="cam_opt",
    )
    intr = Intrinsics.from_camera_info(info)
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.D, intr.frame_id) == (
        500,
        501,
        320,
        240,
        D_PLUMB,
        "cam_opt",
    )
    rect = Intrinsics.from_camera_info(info, use_projection=True)
    assert (rect.fx, rect.cx, rect.distorted) == (480.0, 322.0, False)
    over = Intrinsics.from_camera_info(info, override=IntrinsicsOverride(fx=510.0, D=()))
    assert over.fx == 510.0
    assert over.fy == 501.0
    assert not over.distorted


def test_roi_of_points_covers_the_projection(intrinsics: Intrinsics) -> None:
    P = np.array([[0.0, 0.0, 1.0], [0.1, 0.05, 1.2], [-0.05, -0.02, 0.9]])
    roi = roi_of_points(P, intrinsics)
    uv = project_points(P, intrinsics)
    assert np.all((uv[:, 0] >= roi.u0) & (uv[:, 0] < roi.u1) & (uv[:, 1] >= roi.v0) & (uv[:, 1] < roi.v1))
    assert roi_of_points(-P, intrinsics).empty  # all behind the camera


@pytest.mark.parametrize(
    "D",
    [(*D_PLUMB, 0.0, 0.0, 0.0), (-0.3, 0.1, 0.001, -0.0015, -0.02, 0.01, 0.002, 0.001)],
    ids=["plumb_bob", "rational_polynomial"],
)
def test_distortion_is_the_documented_model_and_undistortion_inverts_it(D: tuple[float, ...]) -> None:
    """The (un)distortion is OpenCV's; here it is checked against the model's formula written out (OpenCV's
    calib3d documentation), an implementation independent of the one under test, and for the inverse."""
    from calibration.camera import distort_normalised, undistort_normalised

    k1, k2, p1, p2, k3, k4, k5, k6 = D
    rng = np.random.default_rng(7)
    xy = rng.uniform(-0.6, 0.6, size=(2000, 2))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    expected = np.stack(
        [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y],
        axis=1,
    )
    np.testing.assert_allclose(distort_normalised(xy, D), expected, rtol=0, atol=1e-12)  # float64 rounding only
    # the inverse: back to the undistorted coordinates (20 fixed-point steps converge to ~1e-9 at |xy| <= 0.6)
    np.testing.assert_allclose(undistort_normalised(expected, D), xy, rtol=0, atol=1e-7)
    intr = Intrinsics(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0, D=D,
                      distortion_model="rational_polynomial")
    P = np.c_[xy, np.ones(len(xy))] * 0.8
    np.testing.assert_allclose(project_points(P, intr), expected * 500.0 + [320.0, 240.0], rtol=0, atol=1e-9)
