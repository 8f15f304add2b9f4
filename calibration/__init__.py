"""calibration: camera models, rigid transforms and a TF buffer, hand-eye, F/T compensation, cropping.

Geometry on numpy, scipy and open3d only: no torch, no log formats (it takes arrays and records).
"""

from __future__ import annotations

from calibration.camera import (
    DepthPoints,
    Intrinsics,
    IntrinsicsOverride,
    Roi,
    depth_to_points,
    project_points,
    roi_of_points,
)
from calibration.config import (
    CalibrationFile,
    CalibrationFileError,
    CameraSection,
    CropSection,
    ExtrinsicsSection,
    ObjectSection,
)
from calibration.crop import (
    CropBox,
    CropConfig,
    CropStatus,
    ObjectCloud,
    PoseRefinement,
    TablePlane,
    crop_object_cloud,
    crop_points,
    denormalise_points,
    estimate_table_plane,
    normalise_points,
    refine_object_pose,
)
from calibration.errors import CalibrationError
from calibration.handeye import (
    HandEyeError,
    HandEyeResult,
    calibrate_hand_eye,
    load_pose_pairs_csv,
    pose_pairs_from_tf,
)
from calibration.segments import StaticSegment, StaticSegmentConfig, find_static_segments
from calibration.session import PreprocessConfig, SessionPreprocessor, reaction_force_in_object
from calibration.tf import TFBuffer, TFError
from calibration.transforms import RigidTransform, interpolate_transforms
from calibration.wrench import (
    STANDARD_GRAVITY,
    ContactWrench,
    FTCalibration,
    FTCalibrationError,
    FTLogCalibration,
    WrenchCompensator,
    calibrate_ft_from_records,
    identify_ft,
    identify_ft_from_segments,
    rebias,
    tare,
)

__all__ = [
    "STANDARD_GRAVITY",
    "CalibrationError",
    "CalibrationFile",
    "CalibrationFileError",
    "CameraSection",
    "ContactWrench",
    "CropBox",
    "CropConfig",
    "CropSection",
    "CropStatus",
    "DepthPoints",
    "ExtrinsicsSection",
    "FTCalibration",
    "FTCalibrationError",
    "FTLogCalibration",
    "HandEyeError",
    "HandEyeResult",
    "Intrinsics",
    "IntrinsicsOverride",
    "ObjectCloud",
    "ObjectSection",
    "PoseRefinement",
    "PreprocessConfig",
    "RigidTransform",
    "Roi",
    "SessionPreprocessor",
    "StaticSegment",
    "StaticSegmentConfig",
    "TFBuffer",
    "TFError",
    "TablePlane",
    "WrenchCompensator",
    "calibrate_ft_from_records",
    "calibrate_hand_eye",
    "crop_object_cloud",
    "crop_points",
    "denormalise_points",
    "depth_to_points",
    "estimate_table_plane",
    "find_static_segments",
    "identify_ft",
    "identify_ft_from_segments",
    "interpolate_transforms",
    "load_pose_pairs_csv",
    "normalise_points",
    "pose_pairs_from_tf",
    "project_points",
    "reaction_force_in_object",
    "rebias",
    "refine_object_pose",
    "roi_of_points",
    "tare",
]
