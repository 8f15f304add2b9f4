"""Cutting the held object out of a depth frame, cheaply, and expressing it in the model's frames.

Per frame (cost measured in ``benchmarks/bm_calibration.py``): project the crop box into the image (ROI) ->
back-project the ROI only -> keep the points inside the box (box frame, e.g. the gripper or object frame, from
TF) -> drop points within a margin of the table plane (estimated once per session by RANSAC, see
:func:`estimate_table_plane`) -> voxel down-sample -> statistical outlier removal on the small cloud.

An empty box is a result (:attr:`CropStatus.EMPTY`), not an exception: the estimator can skip the frame.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.camera import Intrinsics, Roi, depth_to_points, roi_of_points
from calibration.errors import CalibrationError
from calibration.transforms import RigidTransform

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned box in ``frame``: centre (3,) and half extents (3,), metres."""

    center_m: FloatArray
    half_extent_m: FloatArray
    frame: str = ""

    def __post_init__(self) -> None:
        c = np.array(self.center_m, dtype=np.float64)
        h = np.array(self.half_extent_m, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise CalibrationError(f"crop.center_m: expected 3 finite numbers (metres), got {c.ravel().tolist()}")
        if h.shape != (3,) or not np.all(np.isfinite(h)) or np.any(h <= 0):
            raise CalibrationError(
                f"crop.half_extent_m: expected 3 positive numbers (metres), got {h.ravel().tolist()}"
            )
        c.setflags(write=False)
        h.setflags(write=False)
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "half_extent_m", h)

    @classmethod
    def from_bounds(cls, lo_m: ArrayLike, hi_m: ArrayLike, *, frame: str = "") -> CropBox:
        """The box with corners ``lo_m`` (3,) and ``hi_m`` (3,), metres, in ``frame``."""
        lo = np.asarray(lo_m, dtype=np.float64)
        hi = np.asarray(hi_m, dtype=np.float64)
        return cls((lo + hi) / 2, (hi - lo) / 2, frame)

    @classmethod
    def around(cls, points_m: ArrayLike, *, margin_m: float = 0.02, frame: str = "") -> CropBox:
        """The bounding box of points (N, 3), metres, grown by ``margin_m`` on every side (room to deform)."""
        P = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(P) == 0:
            raise CalibrationError("CropBox.around: no points")
        lo, hi = P.min(axis=0), P.max(axis=0)
        return cls((lo + hi) / 2, (hi - lo) / 2 + margin_m, frame)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Mask (N,) of the points (N, 3), box frame, metres, inside the closed box."""
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo = self.center_m - self.half_extent_m
        hi = self.center_m + self.half_extent_m
        # one pass per bound on column views: ~8x faster than np.all(np.abs(P - c) <= h, axis=1) on 60k points
        inside = (P[:, 0] >= lo[0]) & (P[:, 0] <= hi[0])
        for axis in (1, 2):
            inside &= P[:, axis] >= lo[axis]
            inside &= P[:, axis] <= hi[axis]
        return inside

    def corners(self) -> FloatArray:
        """(8, 3) float64 corners, box frame, metres."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return self.center_m + s * self.half_extent_m


def crop_points(points: ArrayLike, box: CropBox) -> FloatArray:
    """The points (N, 3), box frame, that lie inside the box (M, 3)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return P[box.contains(P)]


@dataclass(frozen=True)
class TablePlane:
    """A plane ``normal . p + offset = 0`` in ``frame`` (metres); ``normal`` (3,) unit, pointing to the
    side kept (up, towards the camera); ``inlier_fraction`` of the RANSAC fit."""

    normal: FloatArray
    offset: float
    frame: str = ""
    inlier_fraction: float = float("nan")

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """Signed distance (N,) in metres of points (N, 3), same frame: positive on the kept side."""
        P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.asarray(P @ self.normal + self.offset, dtype=np.float64)

    def transformed(self, T_new_old: RigidTransform, *, frame: str = "") -> TablePlane:
        """The same plane in another frame (``T_new_old`` maps old-frame points to the new frame)."""
        n = T_new_old.apply_vectors(self.normal)
        p0 = T_new_old.apply(-self.offset * self.normal)
        return TablePlane(n, float(-n @ p0), frame, self.inlier_fraction)


def estimate_table_plane(
    points: ArrayLike,
    *,
    frame: str = "",
    voxel_m: float = 0.01,
    distance_m: float = 0.005,
    iterations: int = 1000,
    seed: int | None = 0,
    up_hint: ArrayLike = (0.0, 0.0, 0.0),
    expected_normal: ArrayLike | None = None,
    max_angle_deg: float = 30.0,
    min_inlier_fraction: float = 0.2,
) -> TablePlane:
    """RANSAC table plane from a full frame's points (N, 3), metres (do it once per session, not per frame).

    The cloud is voxelised first (``voxel_m``), ``distance_m`` is the inlier threshold. The normal is
    flipped to point towards ``up_hint`` (a point above the table: the camera centre, the origin of the
    camera frame, by default). ``expected_normal`` (optional): reject a plane more than ``max_angle_deg``
    away from it. A plane holding fewer than ``min_inlier_fraction`` of the (voxelised) points is rejected:
    RANSAC always returns a plane, even where there is no table.
    """
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 3:
        raise CalibrationError(f"table plane: need at least 3 points, got {len(P)}")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if voxel_m > 0:
        pc = pc.voxel_down_sample(voxel_m)
    n_pts = len(pc.points)
    if n_pts < 3:
        raise CalibrationError(f"table plane: only {n_pts} points after the {voxel_m} m voxel grid")
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    model, inliers = pc.segment_plane(distance_threshold=distance_m, ransac_n=3, num_iterations=iterations)
    a, b, c, d = (float(x) for x in model)
    n = np.array([a, b, c])
    norm = float(np.linalg.norm(n))
    n, d = n / norm, d / norm
    hint = np.asarray(up_hint, dtype=np.float64)
    if n @ hint + d < 0:
        n, d = -n, -d
    frac = len(inliers) / n_pts
    if frac < min_inlier_fraction:
        raise CalibrationError(
            f"table plane: the best plane holds only {frac:.0%} of the points (< {min_inlier_fraction:.0%}); "
            "is the table in view?"
        )
    if expected_normal is not None:
        e = np.asarray(expected_normal, dtype=np.float64)
        e = e / np.linalg.norm(e)
        ang = float(np.rad2deg(np.arccos(np.clip(abs(n @ e), -1.0, 1.0))))
        if ang > max_angle_deg:
            raise CalibrationError(
                f"table plane: normal {np.round(n, 3).tolist()} is {ang:.0f} deg from the expected "
                f"{np.round(e, 3).tolist()} (> {max_angle_deg} deg)"
            )
    return TablePlane(n, d, frame, frac)


@dataclass(frozen=True)
class CropConfig:
    """Per-frame object-cloud extraction settings."""

    voxel_m: float = 0.003
    """Voxel size of the down-sampling (m); 0 disables it."""
    outlier_neighbors: int = 20
    """Neighbours of the statistical outlier filter; 0 disables it."""
    outlier_std_ratio: float = 2.0
    """Points farther than mean + ratio * std of the neighbour distance are dropped."""
    table_margin_m: float = 0.005
    """Points closer than this to the table plane (or below it) are dropped (m)."""
    min_depth_m: float = 0.05
    """Depths below this are invalid (m)."""
    max_depth_m: float = 10.0
    """Depths above this are invalid (m)."""
    depth_scale_m: float | None = None
    """Metres per depth unit; None: 1e-3 for uint16 images, 1 for float images."""
    pixel_stride: int | None = None
    """Back-project only every n-th pixel of every n-th row. None: the largest n (at most 4) whose pixel
    spacing at the crop box's nearest depth stays below ``voxel_m`` / 1.5 — the voxel grid keeps one point
    per voxel anyway, so the sparser image loses no voxel while the per-frame cost falls ~n²-fold (a D435-like
    640×480 camera 0.6 m from the tool, 3 mm voxels: n = 2)."""

    def __post_init__(self) -> None:
        for name in ("voxel_m", "table_margin_m", "min_depth_m", "outlier_std_ratio"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise CalibrationError(f"crop.{name}: expected a finite number >= 0, got {v}")
        if self.pixel_stride is not None and (not isinstance(self.pixel_stride, int) or self.pixel_stride < 1):
            raise CalibrationError(f"crop.pixel_stride: expected an integer >= 1, got {self.pixel_stride!r}")
        if self.outlier_neighbors < 0:
            raise CalibrationError(f"crop.outlier_neighbors: expected an integer >= 0, got {self.outlier_neighbors}")
        if not self.max_depth_m > self.min_depth_m:
            raise CalibrationError(
                f"crop.max_depth_m: expected a number > min_depth_m ({self.min_depth_m}), got {self.max_depth_m}"
            )


class CropStatus(enum.Enum):
    """Outcome of :func:`crop_object_cloud`."""

    OK = "ok"
    EMPTY = "empty"


@dataclass(frozen=True)
class ObjectCloud:
    """The object's points of one frame.

    ``points_m`` (N, 3) float64, metres, in ``frame``; ``status`` EMPTY when no point survived (``reason``
    says at which step); counts after each step: ``n_roi`` back-projected, ``n_box`` in the box,
    ``n_above_table``, ``n_voxel``, and the final ``len(points_m)``; ``roi`` the pixel rectangle
    back-projected.
    """

    points_m: FloatArray
    status: CropStatus
    frame: str = ""
    reason: str = ""
    n_roi: int = 0
    n_box: int = 0
    n_above_table: int = 0
    n_voxel: int = 0
    roi: Roi = field(default_factory=lambda: Roi(0, 0, 0, 0))

    @property
    def empty(self) -> bool:
        """Whether no point survived the crop."""
        return self.status is CropStatus.EMPTY


def _voxel_and_outliers(P: FloatArray, cfg: CropConfig) -> tuple[FloatArray, int]:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if cfg.voxel_m > 0:
        pc = pc.voxel_down_sample(cfg.voxel_m)
    n_voxel = len(pc.points)
    if cfg.outlier_neighbors > 0 and n_voxel > cfg.outlier_neighbors:
        pc, _ = pc.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std_ratio)
    return np.asarray(pc.points, dtype=np.float64), n_voxel


def auto_pixel_stride(intrinsics: Intrinsics, depth_m: float, voxel_m: float, *, most: int = 4) -> int:
    """The largest pixel stride (1 … ``most``) whose spacing at ``depth_m`` stays below ``voxel_m`` / 1.5."""
    if not voxel_m > 0 or not depth_m > 0:
        return 1
    spacing = depth_m / max(float(intrinsics.fx), float(intrinsics.fy))  # metres per pixel at that depth
    return int(min(max(math.floor(voxel_m / (1.5 * spacing)), 1), most))


def crop_object_cloud(
    depth: ArrayLike,
    intrinsics: Intrinsics,
    *,
    T_camera_box: RigidTransform,
    box: CropBox,
    table: TablePlane | None = None,
    T_out_box: RigidTransform | None = None,
    out_frame: str | None = None,
    exclude: Sequence[CropBox] = (),
    exclude_out: Sequence[CropBox] = (),
    config: CropConfig | None = None,
    depth_scale_m: float | None = None,
) -> ObjectCloud:
    """Extract the object's points from one depth image.

    ``depth`` (H, W) uint16 mm or float m; ``T_camera_box`` maps box-frame points to the camera optical frame
    (from TF, at the image's stamp); ``table`` in the camera frame (or None: no table removal); the result
    is in the box frame, or in another frame if ``T_out_box`` is given (e.g. gripper -> object, from the
    calibration file's ``[object]``; ``out_frame`` names it); ``depth_scale_m``: metres per unit of ``depth``
    (None: ``config.depth_scale_m``, else by dtype). Points inside an ``exclude`` box (box frame) or an
    ``exclude_out`` box (output frame: e.g. the gripper's fixture in the object frame) are dropped before the
    down-sampling and outlier filter.
    """
    cfg = config or CropConfig()
    frame = out_frame if out_frame is not None else box.frame
    T_box_camera = T_camera_box.inverse()
    corners_cam = T_camera_box.apply(box.corners())
    roi = roi_of_points(corners_cam, intrinsics)

    def empty(reason: str, **counts: int) -> ObjectCloud:
        return ObjectCloud(np.zeros((0, 3)), CropStatus.EMPTY, frame, reason, roi=roi, **counts)

    if roi.empty:
        return empty("the crop box does not project into the image")
    # every point of the box lies within the depth range of its corners: cull the rest while masking
    z_corners = corners_cam[:, 2]
    z_near = max(cfg.min_depth_m, float(z_corners.min()))
    dp = depth_to_points(
        depth,
        intrinsics,
        depth_scale_m=depth_scale_m if depth_scale_m is not None else cfg.depth_scale_m,
        roi=roi,
        min_depth_m=z_near,
        max_depth_m=min(cfg.max_depth_m, float(z_corners.max())),
        stride=cfg.pixel_stride if cfg.pixel_stride is not None else auto_pixel_stride(intrinsics, z_near, cfg.voxel_m),
    )
    n_roi = len(dp.points)
    if n_roi == 0:
        return empty("no point in the crop box (no valid depth in its image region and depth range)")
    P_box = T_box_camera.apply(dp.points)
    inside = box.contains(P_box)
    for ex in exclude:
        inside &= ~ex.contains(P_box)
    if exclude_out:
        P_out = P_box if T_out_box is None else T_out_box.apply(P_box)
        for ex in exclude_out:
            inside &= ~ex.contains(P_out)
    n_box = int(inside.sum())
    if n_box == 0:
        excluded = bool(exclude) or bool(exclude_out)
        return empty("no point in the crop box" + (" outside the excluded boxes" if excluded else ""), n_roi=n_roi)
    keep = inside
    if table is not None:
        keep = inside & (table.signed_distance(dp.points) > cfg.table_margin_m)
    n_above = int(keep.sum())
    if n_above == 0:
        return empty("every point in the crop box lies on or below the table", n_roi=n_roi, n_box=n_box)
    P, n_voxel = _voxel_and_outliers(P_box[keep], cfg)
    if T_out_box is not None:
        P = T_out_box.apply(P)
    status = CropStatus.OK if len(P) else CropStatus.EMPTY
    reason = "" if len(P) else "every point was an outlier"
    return ObjectCloud(P, status, frame, reason, n_roi, n_box, n_above, n_voxel, roi)


# ---------------------------------------------------------------------------------------------------------
# model frames
# ---------------------------------------------------------------------------------------------------------
def normalise_points(points_m: ArrayLike, *, center_m: ArrayLike, scale_m: float) -> FloatArray:
    """Object frame (metres) -> the model's normalised frame: ``(x - center_m) / scale_m``; (N, 3) float64."""
    if not np.isfinite(scale_m) or scale_m <= 0:
        raise CalibrationError(f"scale_m must be a positive number of metres, got {scale_m}")
    return (np.asarray(points_m, dtype=np.float64) - np.asarray(center_m, dtype=np.float64)) / scale_m


def denormalise_points(points_norm: ArrayLike, *, center_m: ArrayLike, scale_m: float) -> FloatArray:
    """Normalised frame -> object frame (metres): ``x * scale_m + center_m``; (N, 3) float64."""
    return np.asarray(points_norm, dtype=np.float64) * scale_m + np.asarray(center_m, dtype=np.float64)


@dataclass(frozen=True)
class PoseRefinement:
    """Result of :func:`refine_object_pose`: the refined ``T_frame_object``; ``fitness`` (fraction of observed
    points with a model match within the threshold), ``inlier_rmse_m``, ``n_points`` used, and the size of the
    correction (``correction_deg``, ``correction_m``)."""

    T_frame_object: RigidTransform
    fitness: float
    inlier_rmse_m: float
    n_points: int
    correction_deg: float
    correction_m: float


def refine_object_pose(
    points: ArrayLike,
    T_frame_object: RigidTransform,
    mesh_vertices_m: ArrayLike,
    mesh_faces: ArrayLike,
    *,
    max_correspondence_m: float = 0.01,
    iterations: int = 50,
    n_model_samples: int = 20000,
    voxel_m: float = 0.002,
    robust_k_m: float | None = 0.003,
    seed: int = 0,
) -> PoseRefinement:
    """Refine the object's pose by point-to-plane ICP of an observed, unloaded cloud against the nominal mesh.

    ``points`` (N, 3) metres in some frame F (e.g. the gripper frame); ``T_frame_object`` the initial guess
    (object -> F); ``mesh_vertices_m`` (V, 3) metres, object frame, ``mesh_faces`` (F, 3) int. The observed
    cloud is the ICP source and the densely sampled mesh the target, so every observed point has a match.
    Rotation about a symmetry axis of the object is not observable and stays at the guess.
    """
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) < 10:
        raise CalibrationError(f"object pose refinement needs at least 10 observed points, got {len(P)}")
    V = np.asarray(mesh_vertices_m, dtype=np.float64)
    Fc = np.asarray(mesh_faces, dtype=np.int32)
    if V.ndim != 2 or V.shape[1] != 3 or Fc.ndim != 2 or Fc.shape[1] != 3 or len(Fc) == 0:
        raise CalibrationError(f"object mesh: expected vertices (V, 3) and faces (F, 3), got {V.shape}, {Fc.shape}")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(Fc))
    mesh.compute_triangle_normals()
    o3d.utility.random.seed(int(seed))
    target = mesh.sample_points_uniformly(number_of_points=n_model_samples, use_triangle_normal=True)
    reg_ = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(T_frame_object.inverse().apply(P)))
    if voxel_m > 0:
        source = source.voxel_down_sample(voxel_m)
    estimation = (
        reg_.TransformationEstimationPointToPlane(reg_.TukeyLoss(k=robust_k_m))
        if robust_k_m is not None
        else reg_.TransformationEstimationPointToPlane()
    )
    M = np.eye(4)
    reg = None
    for d in (max_correspondence_m, max_correspondence_m / 2, max_correspondence_m / 4):
        reg = reg_.registration_icp(
            source, target, d, M, estimation, reg_.ICPConvergenceCriteria(max_iteration=iterations)
        )
        M = np.asarray(reg.transformation)
    assert reg is not None
    U, _, Vt = np.linalg.svd(M[:3, :3])
    M = M.copy()
    M[:3, :3] = U @ Vt
    corr = RigidTransform.from_matrix(M)
    refined = T_frame_object @ corr.inverse()
    return PoseRefinement(
        T_frame_object=refined,
        fitness=float(reg.fitness),
        inlier_rmse_m=float(reg.inlier_rmse),
        n_points=len(P),
        correction_deg=float(np.rad2deg(corr.rotation.magnitude())),
        correction_m=float(np.linalg.norm(corr.translation)),
    )
