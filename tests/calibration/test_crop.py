from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import (
    CalibrationError,
    CropBox,
    CropConfig,
    CropStatus,
    RigidTransform,
    crop_object_cloud,
    crop_points,
    denormalise_points,
    depth_to_points,
    estimate_table_plane,
    normalise_points,
    refine_object_pose,
)

RAW = CropConfig(voxel_m=0.0, outlier_neighbors=0)  # no down-sampling: every point can be checked


def object_box(scene, margin: float = 0.01) -> CropBox:
    return CropBox(np.zeros(3), scene.semi_axes_m + margin, frame="object")


def test_crop_points_is_idempotent_and_inside() -> None:
    rng = np.random.default_rng(0)
    P = rng.uniform(-1, 1, (2000, 3))
    box = CropBox(np.array([0.1, -0.2, 0.0]), np.array([0.3, 0.2, 0.5]))
    once = crop_points(P, box)
    twice = crop_points(once, box)
    np.testing.assert_array_equal(once, twice)
    assert np.all(np.abs(once - box.center_m) <= box.half_extent_m)
    outside = P[~box.contains(P)]
    assert len(once) + len(outside) == len(P)
    assert np.all(np.any(np.abs(outside - box.center_m) > box.half_extent_m, axis=1))
    same = CropBox.from_bounds(box.center_m - box.half_extent_m, box.center_m + box.half_extent_m)
    np.testing.assert_allclose(same.center_m, box.center_m)
    np.testing.assert_allclose(same.half_extent_m, box.half_extent_m)
    with pytest.raises(CalibrationError, match="half_extent_m"):
        CropBox.from_bounds([0, 0, 0], [1, -1, 1])


def test_object_cloud_keeps_every_object_point(make_scene: Callable) -> None:
    scene = make_scene()
    box = object_box(scene)
    table = estimate_table_plane(depth_to_points(scene.depth_m, scene.intrinsics).points, frame="camera_optical")
    cloud = crop_object_cloud(
        scene.depth_m, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box, table=table, config=RAW
    )
    assert cloud.status is CropStatus.OK
    assert not cloud.empty
    # ground truth: the pixels the renderer says hit the ellipsoid, back-projected independently
    truth_cam = depth_to_points(np.where(scene.is_object, scene.depth_m, np.nan), scene.intrinsics).points
    truth = scene.T_camera_object.inverse().apply(truth_cam)
    assert len(truth) > 200
    assert len(cloud.points_m) == len(truth)
    d = np.linalg.norm(np.sort(cloud.points_m, axis=0) - np.sort(truth, axis=0), axis=1)
    assert d.max() < 1e-9
    assert np.all(box.contains(cloud.points_m))
    # the object's surface: points satisfy the ellipsoid equation
    np.testing.assert_allclose(
        np.sum((cloud.points_m / scene.semi_axes_m) ** 2, axis=1), 1.0, atol=1e-5
    )  # float32 depth
    # only the ROI was back-projected
    assert cloud.n_roi < scene.intrinsics.width * scene.intrinsics.height / 2
    # the crop is idempotent on its own output
    np.testing.assert_array_equal(crop_points(cloud.points_m, box), cloud.points_m)


def test_table_points_in_the_box_are_removed(make_scene: Callable) -> None:
    scene = make_scene()
    # a box reaching down through the table (object frame z is near table z): table pixels fall inside
    table_frame_box = CropBox(np.array([0.02, 0.03, 0.1]), np.array([0.12, 0.12, 0.2]), frame="table")
    T_camera_table = scene.T_camera_table
    table = estimate_table_plane(depth_to_points(scene.depth_m, scene.intrinsics).points)
    no_table = crop_object_cloud(
        scene.depth_m, scene.intrinsics, T_camera_box=T_camera_table, box=table_frame_box, config=RAW
    )
    with_table = crop_object_cloud(
        scene.depth_m,
        scene.intrinsics,
        T_camera_box=T_camera_table,
        box=table_frame_box,
        table=table,
        config=RAW,
    )
    assert no_table.n_box > with_table.n_above_table
    assert np.min(no_table.points_m[:, 2]) < 1e-3  # table points (z = 0 in the table frame) were in the box
    assert np.min(with_table.points_m[:, 2]) > RAW.table_margin_m - 1e-6
    n_obj = int(scene.is_object.sum())
    assert len(with_table.points_m) == n_obj


def test_table_plane_normal_and_offset(make_scene: Callable) -> None:
    scene = make_scene(with_object=False)
    P = depth_to_points(scene.depth_m, scene.intrinsics).points
    plane = estimate_table_plane(P, seed=1)
    n_true = scene.T_camera_table.apply_vectors([0.0, 0.0, 1.0])
    assert plane.normal @ n_true > 0.9999
    np.testing.assert_allclose(plane.signed_distance(scene.T_camera_table.translation), 0.0, atol=1e-3)
    assert plane.signed_distance([0.0, 0.0, 0.0])[0] > 0.5  # the camera is on the kept side
    # expressed in the table frame it is z = 0
    in_table = plane.transformed(scene.T_camera_table.inverse(), frame="table")
    np.testing.assert_allclose(in_table.normal, [0, 0, 1], atol=1e-4)
    assert abs(in_table.offset) < 1e-3
    with pytest.raises(CalibrationError, match="deg from the expected"):
        estimate_table_plane(P, expected_normal=[1.0, 0.0, 0.0])


def test_empty_crop_is_a_result_not_an_exception(make_scene: Callable) -> None:
    scene = make_scene(with_object=False)
    box = CropBox(np.zeros(3), np.full(3, 0.05), frame="object")
    # in the air between camera and table: rays pass through, no point inside
    cloud = crop_object_cloud(scene.depth_m, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box)
    assert cloud.empty
    assert cloud.status is CropStatus.EMPTY
    assert cloud.points_m.shape == (0, 3)
    assert "no point in the crop box" in cloud.reason
    behind = RigidTransform(Rotation.identity(), np.array([0.0, 0.0, -1.0]))
    cloud2 = crop_object_cloud(scene.depth_m, scene.intrinsics, T_camera_box=behind, box=box)
    assert cloud2.empty
    assert "does not project" in cloud2.reason


def test_voxel_and_outlier_filter_thin_the_cloud(make_scene: Callable) -> None:
    scene = make_scene()
    box = object_box(scene)
    depth = scene.depth_m.copy()
    raw = crop_object_cloud(depth, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box, config=RAW)
    thin = crop_object_cloud(
        depth, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box,
        config=CropConfig(voxel_m=0.01, outlier_neighbors=10),
    )  # fmt: skip
    assert 0 < len(thin.points_m) < len(raw.points_m)
    assert thin.n_voxel >= len(thin.points_m)
    assert np.all(box.contains(thin.points_m))
    # output frame change: object -> "gripper" with a known offset
    T_g_o = RigidTransform(Rotation.identity(), np.array([0.0, 0.0, 0.1]))
    moved = crop_object_cloud(
        depth, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box, config=RAW, T_out_box=T_g_o,
        out_frame="gripper",
    )  # fmt: skip
    assert moved.frame == "gripper"
    # an excluded box (e.g. the gripper's fingers) removes exactly its points
    ex = CropBox(np.array([0.05, 0.0, 0.0]), np.array([0.03, 0.1, 0.1]), frame="object")
    cut = crop_object_cloud(
        depth, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box, config=RAW, exclude=[ex]
    )
    assert 0 < len(cut.points_m) < len(raw.points_m)
    assert not np.any(ex.contains(cut.points_m))
    assert len(cut.points_m) == int((~ex.contains(raw.points_m)).sum())
    np.testing.assert_allclose(np.sort(moved.points_m[:, 2]), np.sort(raw.points_m[:, 2]) + 0.1, atol=1e-12)


def test_normalisation_round_trip() -> None:
    rng = np.random.default_rng(2)
    P = rng.normal(size=(10, 3))
    c = np.array([0.1, 0.0, -0.2])
    n = normalise_points(P, center_m=c, scale_m=0.25)
    np.testing.assert_allclose(n, (P - c) / 0.25)
    np.testing.assert_allclose(denormalise_points(n, center_m=c, scale_m=0.25), P)
    with pytest.raises(CalibrationError, match="scale_m"):
        normalise_points(P, center_m=c, scale_m=0.0)


def test_icp_refines_a_perturbed_object_pose(make_scene: Callable) -> None:
    import open3d as o3d

    scene = make_scene()
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    V = np.asarray(mesh.vertices) * scene.semi_axes_m
    F = np.asarray(mesh.triangles)
    # observed: the object's points in the camera frame; the truth is T_camera_object
    box = object_box(scene)
    cloud = crop_object_cloud(scene.depth_m, scene.intrinsics, T_camera_box=scene.T_camera_object, box=box, config=RAW)
    P_cam = scene.T_camera_object.apply(cloud.points_m)
    guess = scene.T_camera_object @ RigidTransform.from_rotvec(np.deg2rad([2.0, -3.0, 1.5]), [0.004, -0.003, 0.002])
    res = refine_object_pose(P_cam, guess, V, F, max_correspondence_m=0.02)
    assert res.T_frame_object.distance_to(scene.T_camera_object) < 1.5e-3
    assert res.T_frame_object.distance_to(scene.T_camera_object) < guess.distance_to(scene.T_camera_object) / 2
    assert np.rad2deg(res.T_frame_object.angle_to(scene.T_camera_object)) < 1.0
    assert res.fitness > 0.9
