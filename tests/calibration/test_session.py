from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration import (
    CalibrationError,
    CalibrationFile,
    CameraSection,
    FTCalibration,
    ObjectSection,
    RigidTransform,
    SessionPreprocessor,
)


@dataclass(frozen=True)
class TFRec:
    parent: str
    child: str
    translation: np.ndarray
    quaternion_xyzw: np.ndarray
    header_stamp_ns: int = 0
    static: bool = True


@dataclass(frozen=True)
class Depth:
    depth_m: np.ndarray
    frame_id: str
    header_stamp_ns: int


@dataclass(frozen=True)
class Wrench:
    force: np.ndarray
    torque: np.ndarray
    frame_id: str = "ft"


def tf(parent: str, child: str, T: RigidTransform) -> TFRec:
    return TFRec(parent, child, T.translation, T.quaternion_xyzw)


def test_session_object_cloud_and_reaction_force(make_scene: Callable) -> None:
    scene = make_scene()
    T_table_camera = scene.T_camera_table.inverse()
    T_table_object = T_table_camera @ scene.T_camera_object
    T_gripper_object = RigidTransform(Rotation.from_euler("z", [[90.0]], degrees=True)[0], np.array([0.05, 0, 0]))
    T_table_gripper = T_table_object @ T_gripper_object.inverse()
    T_gripper_ft = RigidTransform(Rotation.from_euler("x", [[180.0]], degrees=True)[0], np.array([0, 0, -0.02]))
    cal = CalibrationFile(
        object=ObjectSection("gripper", T_gripper_object, name="ellipsoid"),
        ft=FTCalibration(bias_force_N=np.array([0.5, 0.0, -1.0]), bias_torque_Nm=np.zeros(3), frame="ft"),
    )
    # nominal mesh: points on the ellipsoid, object frame
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    V = d / np.linalg.norm(d, axis=1, keepdims=True) * scene.semi_axes_m
    pre = SessionPreprocessor(cal, nominal_vertices_m=V)
    pre.add_transforms(
        [tf("table", "camera_optical", T_table_camera), tf("table", "gripper", T_table_gripper),
         tf("gripper", "ft", T_gripper_ft)]
    )  # fmt: skip
    cloud = pre.object_cloud(Depth(scene.depth_m, "camera_optical", 5), scene.intrinsics, stamp_ns=5)
    assert not cloud.empty
    assert cloud.frame == "virdo_object"
    # every point lies on the ellipsoid surface in the object frame (voxel centroids: slightly inside)
    r = np.sqrt(np.sum((cloud.points_m / scene.semi_axes_m) ** 2, axis=1))
    assert np.all(np.abs(r - 1.0) < 0.1)
    assert pre.table is not None
    assert pre.table.frame == "table"
    np.testing.assert_allclose(pre.table.normal, [0, 0, 1], atol=1e-3)
    # reaction force: the contact force (sensor frame) minus bias, rotated to the object frame, negated
    f = np.array([1.5, 2.0, -4.0])
    u = pre.reaction_force(Wrench(f, np.zeros(3)), stamp_ns=5)
    R_obj_ft = (T_gripper_object.inverse() @ T_gripper_ft).rotation_matrix
    np.testing.assert_allclose(u, -R_obj_ft @ (f - [0.5, 0.0, -1.0]), atol=1e-12)
    with pytest.raises(CalibrationError, match="frame 'other_sensor' but the F/T calibration is for 'ft'"):
        pre.contact_wrench(Wrench(f, np.zeros(3), frame_id="other_sensor"), stamp_ns=5)


@dataclass(frozen=True)
class RecordedDepth:  # as replay.records.DepthImage: the recorded pixels and their unit
    pixels: np.ndarray
    depth_scale_m: float
    frame_id: str
    header_stamp_ns: int


@pytest.mark.parametrize("unit_m", [1e-3, 5e-4])
def test_session_reads_recorded_pixels_in_the_calibrations_depth_unit(make_scene: Callable, unit_m: float) -> None:
    """``[camera].depth_scale_m`` is the metres per unit of the recorded image (a 16UC1 camera in 0.5 mm units),
    applied once: the same cloud as from the image in metres, and as from the record's own unit."""
    scene = make_scene()
    T_table_object = scene.T_camera_table.inverse() @ scene.T_camera_object
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    V = d / np.linalg.norm(d, axis=1, keepdims=True) * scene.semi_axes_m

    def cloud(cal: CalibrationFile, depth: object) -> np.ndarray:
        pre = SessionPreprocessor(cal, nominal_vertices_m=V)
        pre.add_transforms([tf("table", "camera_optical", scene.T_camera_table.inverse())])
        oc = pre.object_cloud(depth, scene.intrinsics, stamp_ns=5)
        assert not oc.empty
        return oc.points_m

    obj = ObjectSection("table", T_table_object, name="ellipsoid")
    metres = scene.depth_m.astype(np.float64)
    units = np.where(np.isfinite(metres), np.round(np.nan_to_num(metres) / unit_m), 0).astype(np.uint16)
    reference = cloud(CalibrationFile(object=obj), Depth(units * np.float32(unit_m), "camera_optical", 5))
    given = CalibrationFile(object=obj, camera=CameraSection(depth_scale_m=unit_m))
    np.testing.assert_allclose(cloud(given, RecordedDepth(units, 1e-3, "camera_optical", 5)), reference, atol=1e-6)
    np.testing.assert_allclose(cloud(given, units), reference, atol=1e-6)  # a bare array in the recorded unit
    if unit_m == 1e-3:  # no [camera] unit: the record's own
        own = cloud(CalibrationFile(object=obj), RecordedDepth(units, unit_m, "camera_optical", 5))
        np.testing.assert_allclose(own, reference, atol=1e-6)


def test_session_without_a_box_or_ft_says_so() -> None:
    pre = SessionPreprocessor(CalibrationFile())
    with pytest.raises(CalibrationError, match=r"no \[crop\] table and no nominal mesh"):
        _ = pre.box
    with pytest.raises(CalibrationError, match="no F/T calibration"):
        pre.contact_wrench(Wrench(np.zeros(3), np.zeros(3)), stamp_ns=0)
