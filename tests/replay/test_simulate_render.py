"""The depth renderer (virdo_est.render): analytic planes, occlusion, noise statistics, back-projection."""

from __future__ import annotations

import numpy as np
import pytest

from virdo_est.errors import ConfigError
from virdo_est.render import (
    CameraIntrinsics,
    DepthNoiseConfig,
    RenderError,
    apply_depth_noise,
    back_project,
    decode_16uc1_mm,
    encode_16uc1_mm,
    look_at,
    overlay,
    projected_roi,
    render_depth,
    render_partial_view,
    transform_points,
)

K_SMALL = CameraIntrinsics(width=80, height=60, fx=70.0, fy=72.0, cx=39.5, cy=29.0)


def _quad(center: np.ndarray, normal: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """A square of side 2*half centred at ``center`` with unit ``normal`` (two triangles)."""
    n = normal / np.linalg.norm(normal)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    V = np.array([center + half * (sa * a + sb * b) for sa, sb in [(-1, -1), (1, -1), (1, 1), (-1, 1)]])
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_fronto_parallel_plane_reads_its_distance_everywhere() -> None:
    # camera at 0.6 m above the floor looking straight down; the floor plane z = 0
    T = look_at(eye=[0.0, 0.0, 0.6], target=[0.0, 0.0, 0.0], up=[1.0, 0.0, 0.0])
    V, F = _quad(np.zeros(3), np.array([0.0, 0.0, 1.0]), 5.0)
    res = render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=T)
    assert res.depth_m.dtype == np.float32
    assert res.depth_m.shape == (60, 80)
    np.testing.assert_allclose(res.depth_m, 0.6, atol=1e-5)
    assert np.all(res.mesh_id == 0)
    # cos of incidence: ray direction vs the normal, 1 in the centre, smaller in the corners
    r = np.hypot((np.arange(80) - 39.5) / 70.0, 0.0)
    np.testing.assert_allclose(res.cos_incidence[29, :], 1.0 / np.sqrt(1.0 + r**2), atol=1e-4)


def test_tilted_plane_depth_matches_the_ray_plane_intersection() -> None:
    T = np.eye(4)  # camera at the world origin, optical axes = world axes
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    p0 = np.array([0.05, -0.02, 0.8])
    V, F = _quad(p0, n, 3.0)
    res = render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=T)
    uu, vv = np.meshgrid(np.arange(80), np.arange(60))
    rays = np.stack([(uu - K_SMALL.cx) / K_SMALL.fx, (vv - K_SMALL.cy) / K_SMALL.fy, np.ones_like(uu, float)], -1)
    t_expected = (n @ p0) / (rays @ n)
    np.testing.assert_allclose(res.depth_m, t_expected, rtol=1e-5)
    # back-projection puts every pixel back on the plane, and the pixel grid projects to itself
    pts = back_project(res.depth_m, K_SMALL)
    assert pts.shape == (80 * 60, 3)
    np.testing.assert_allclose(pts @ n, n @ p0, atol=2e-6)
    u_proj = K_SMALL.fx * pts[:, 0] / pts[:, 2] + K_SMALL.cx
    np.testing.assert_allclose(u_proj, uu.ravel(), atol=1e-3)


def test_world_pose_and_back_projection_round_trip() -> None:
    T = look_at(eye=[0.5, -0.4, 0.7], target=[0.0, 0.05, 0.0])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    V, F = _quad(np.zeros(3), np.array([0.0, 0.0, 1.0]), 3.0)
    res = render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=T)
    pts_w = back_project(res.depth_m, K_SMALL, T_world_cam=T)
    assert len(pts_w) > 0.9 * 80 * 60
    np.testing.assert_allclose(pts_w[:, 2], 0.0, atol=1e-5)  # on the floor, in the world frame
    centre = back_project(
        np.where(np.isfinite(res.depth_m), res.depth_m, np.nan),
        K_SMALL,
        T_world_cam=T,
        mask=np.pad(np.ones((1, 1), bool), ((29, 30), (39, 40))),
    )
    # the principal ray row 29 col ~39.5: the pixel near it lands near the target
    assert np.linalg.norm(centre[0, :2] - [0.0, 0.05]) < 0.02


def test_nearer_mesh_occludes_and_ids_follow_the_list_order() -> None:
    T = np.eye(4)
    far, ff = _quad(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 3.0)
    near, fn = _quad(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, -1.0]), 0.1)  # covers |x|,|y| < 0.1
    res = render_depth([(far, ff), (near, fn)], intrinsics=K_SMALL, T_world_cam=T)
    pts = back_project(res.depth_m, K_SMALL)
    ids = res.mesh_id.ravel()
    inside = (np.abs(pts[:, 0]) < 0.099) & (np.abs(pts[:, 1]) < 0.099) & (pts[:, 2] < 0.75)
    assert np.all(ids[inside] == 1)
    np.testing.assert_allclose(pts[ids == 1, 2], 0.5, atol=1e-5)
    np.testing.assert_allclose(pts[ids == 0, 2], 1.0, atol=1e-5)
    assert 0 < inside.sum() < ids.size


def test_no_hit_is_nan_and_minus_one() -> None:
    V, F = _quad(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]), 1.0)  # behind the camera
    res = render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=np.eye(4))
    assert np.all(np.isnan(res.depth_m))
    assert np.all(res.mesh_id == -1)
    assert back_project(res.depth_m, K_SMALL).shape == (0, 3)


def test_axial_noise_follows_the_stereo_model() -> None:
    K = CameraIntrinsics.d435_like(width=200, height=150)
    V, F = _quad(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 5.0)
    res = render_depth([(V, F)], intrinsics=K, T_world_cam=np.eye(4))
    cfg = DepthNoiseConfig(speckle=0.0, edge_dropout=0.0)
    noisy = apply_depth_noise(res, intrinsics=K, config=cfg, rng=np.random.default_rng(3))
    err = (noisy - res.depth_m)[np.isfinite(noisy)]
    sigma_expected = 1.0**2 * 0.08 / (615.0 * 0.05)  # 2.6 mm at 1 m
    assert abs(np.std(err) / sigma_expected - 1.0) < 0.05
    assert abs(np.mean(err)) < 3 * sigma_expected / np.sqrt(err.size)
    again = apply_depth_noise(res, intrinsics=K, config=cfg, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(noisy, again)


def test_grazing_angle_dropout_and_speckle_rates() -> None:
    # a narrow field of view: about the same incidence angle at every pixel
    K = CameraIntrinsics(width=120, height=100, fx=2000.0, fy=2000.0, cx=59.5, cy=49.5)
    T = np.eye(4)
    ang = np.deg2rad(80.0)  # incidence 80 deg: between 70 and 85 -> p = 2/3
    n = np.array([0.0, -np.sin(ang), -np.cos(ang)])
    V, F = _quad(np.array([0.0, 0.0, 1.0]), n, 20.0)
    res = render_depth([(V, F)], intrinsics=K, T_world_cam=T)
    assert np.all(np.isfinite(res.depth_m))
    cfg = DepthNoiseConfig(speckle=0.0, edge_dropout=0.0, subpixel_px=0.0)
    noisy = apply_depth_noise(res, intrinsics=K, config=cfg, rng=np.random.default_rng(0))
    dropped = np.mean(np.isnan(noisy))
    assert abs(dropped - 2.0 / 3.0) < 0.04
    # fronto-parallel: only speckle drops pixels
    V2, F2 = _quad(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 20.0)
    res2 = render_depth([(V2, F2)], intrinsics=K, T_world_cam=T)
    noisy2 = apply_depth_noise(
        res2,
        intrinsics=K,
        config=DepthNoiseConfig(speckle=0.1, edge_dropout=0.0),
        rng=np.random.default_rng(1),
    )
    assert abs(np.mean(np.isnan(noisy2)) - 0.1) < 0.02


def test_edge_dropout_only_near_depth_discontinuities() -> None:
    T = np.eye(4)
    far, ff = _quad(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]), 3.0)
    near, fn = _quad(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, -1.0]), 0.1)
    res = render_depth([(far, ff), (near, fn)], intrinsics=K_SMALL, T_world_cam=T)
    cfg = DepthNoiseConfig(speckle=0.0, edge_dropout=1.0, subpixel_px=0.0)
    noisy = apply_depth_noise(res, intrinsics=K_SMALL, config=cfg, rng=np.random.default_rng(0))
    holes = np.isnan(noisy)
    ids = res.mesh_id
    boundary = np.zeros_like(holes)
    boundary[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    boundary[:, :-1] |= ids[:, 1:] != ids[:, :-1]
    boundary[1:, :] |= ids[1:, :] != ids[:-1, :]
    boundary[:-1, :] |= ids[1:, :] != ids[:-1, :]
    assert holes[boundary].all()
    # nothing farther than two pixels from the boundary is dropped
    from scipy.ndimage import binary_dilation

    assert not holes[~binary_dilation(boundary, iterations=2)].any()


def test_partial_view_returns_only_the_visible_side_in_the_mesh_frame() -> None:
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.04, 0.01)
    V = np.asarray(box.vertices)
    F = np.asarray(box.triangles)
    T = look_at(eye=[0.1, 0.02, 0.5], target=[0.1, 0.02, 0.0], up=[1.0, 0.0, 0.0])  # above, looking down
    K = CameraIntrinsics.d435_like(width=160, height=120, focal_px=300.0)
    pts = render_partial_view(V, F, intrinsics=K, T_mesh_cam=T)
    assert pts.shape[0] > 100
    np.testing.assert_allclose(pts[:, 2], 0.01, atol=1e-5)  # the top face only
    occ_V, occ_F = _quad(np.array([0.05, 0.02, 0.1]), np.array([0.0, 0.0, 1.0]), 0.05)
    pts_occ = render_partial_view(V, F, intrinsics=K, T_mesh_cam=T, occluders=[(occ_V, occ_F)])
    assert 0 < len(pts_occ) < len(pts)
    assert not np.any(pts_occ[:, 0] < 0.099)  # the occluder hides x < 0.1
    noisy = render_partial_view(
        V, F, intrinsics=K, T_mesh_cam=T, noise=DepthNoiseConfig(), rng=np.random.default_rng(0)
    )
    assert 0.8 * len(pts) < len(noisy) <= len(pts)
    assert np.abs(noisy[:, 2] - 0.01).max() < 0.01


def test_16uc1_round_trip() -> None:
    z = np.array([[0.5, np.nan, 1.2344], [0.0, 70.0, 0.0004]], np.float32)
    mm = encode_16uc1_mm(z)
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, [[500, 0, 1234], [0, 0, 0]])
    back = decode_16uc1_mm(mm)
    np.testing.assert_allclose(back[0, [0, 2]], [0.5, 1.234])
    assert np.isnan(back[1]).all()
    assert np.isnan(back[0, 1])


def test_transform_points_inverse() -> None:
    T = look_at(eye=[0.3, 0.2, 0.1], target=[0.0, 0.0, 0.0])
    p = np.random.default_rng(0).normal(size=(10, 3))
    back = transform_points(np.linalg.inv(T), transform_points(T, p))
    np.testing.assert_allclose(back, p, atol=1e-12)


def test_bad_input_raises_clear_errors() -> None:
    V, F = _quad(np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0)
    with pytest.raises(RenderError, match="T_world_cam must be a"):
        render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=np.eye(3))
    with pytest.raises(RenderError, match=r"meshes\[0\] faces index"):
        render_depth([(V, F + 10)], intrinsics=K_SMALL, T_world_cam=np.eye(4))
    with pytest.raises(RenderError, match=r"meshes\[0\] vertices must have shape"):
        render_depth([(V[:, :2], F)], intrinsics=K_SMALL, T_world_cam=np.eye(4))
    with pytest.raises(RenderError, match="no meshes"):
        render_depth([], intrinsics=K_SMALL, T_world_cam=np.eye(4))
    with pytest.raises(RenderError, match="does not match the intrinsics"):
        back_project(np.ones((3, 3)), K_SMALL)
    with pytest.raises(RenderError, match="not a proper rotation"):
        render_depth([(V, F)], intrinsics=K_SMALL, T_world_cam=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ConfigError, match="focal lengths"):
        CameraIntrinsics(width=10, height=10, fx=-1.0, fy=1.0, cx=0.0, cy=0.0)
    with pytest.raises(ConfigError, match="speckle"):
        DepthNoiseConfig(speckle=1.5)
    with pytest.raises(RenderError, match="uint16"):
        decode_16uc1_mm(np.zeros((2, 2), np.float32))


def test_roi_render_and_overlay_equal_the_joint_render() -> None:
    K = CameraIntrinsics.d435_like(width=160, height=120, focal_px=150.0)
    T = look_at(eye=[0.3, -0.2, 0.5], target=[0.0, 0.0, 0.05])
    table, tf = _quad(np.zeros(3), np.array([0.0, 0.0, 1.0]), 2.0)
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.1, 0.05, 0.03)
    bV = np.asarray(box.vertices) + np.array([-0.05, -0.02, 0.05])
    bF = np.asarray(box.triangles)
    joint = render_depth([(table, tf), (bV, bF)], intrinsics=K, T_world_cam=T)
    back = render_depth([(table, tf)], intrinsics=K, T_world_cam=T)
    roi = projected_roi(bV, intrinsics=K, T_world_cam=T)
    assert roi is not None
    u0, v0, u1, v1 = roi
    assert 0 < (u1 - u0) * (v1 - v0) < K.width * K.height / 2
    front = render_depth([(bV, bF)], intrinsics=K, T_world_cam=T, roi=roi)
    # every pixel that sees the box in the joint render lies inside the window
    vv, uu = np.nonzero(joint.mesh_id == 1)
    assert u0 <= uu.min() <= uu.max() < u1
    assert v0 <= vv.min() <= vv.max() < v1
    comp = overlay(back, front, id_offset=1)
    np.testing.assert_array_equal(comp.mesh_id, joint.mesh_id)
    np.testing.assert_allclose(comp.depth_m, joint.depth_m, atol=1e-6)
    np.testing.assert_allclose(comp.cos_incidence, joint.cos_incidence, atol=1e-6)
    assert projected_roi(np.array([[0.3, -0.2, 0.6]]), intrinsics=K, T_world_cam=T) is None  # behind the camera
    with pytest.raises(RenderError, match="roi"):
        render_depth([(bV, bF)], intrinsics=K, T_world_cam=T, roi=(0, 0, 500, 10))
    with pytest.raises(RenderError, match="different camera poses"):
        overlay(back, render_depth([(bV, bF)], intrinsics=K, T_world_cam=np.eye(4)))
