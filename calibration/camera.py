"""Pinhole camera geometry: intrinsics from CameraInfo, plumb_bob (un)distortion, depth -> points, projection.

Frames: points are in the camera's optical frame (REP-103: x right, y down, z forward), metres, float64.
Pixels: (u, v) = (column, row); pixel (u, v) has its centre at integer coordinates, as OpenCV and ROS
``CameraInfo`` (``K``) use.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]

DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "none", "")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image.

    ``width``/``height`` in pixels; ``fx, fy, cx, cy`` in pixels; ``D`` distortion coefficients
    (plumb_bob: k1 k2 p1 p2 k3; rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6), a tuple of floats;
    ``frame_id`` the optical frame the back-projected points are in.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    D: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"
    frame_id: str = ""

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"intrinsics: width and height must be > 0, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise CalibrationError(f"intrinsics: {name} must be a finite number > 0, got {v}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise CalibrationError(f"intrinsics: {name} must be finite")
        if self.distortion_model not in DISTORTION_MODELS:
            raise CalibrationError(
                f"intrinsics: distortion_model {self.distortion_model!r} is not supported "
                f"(expected one of plumb_bob, rational_polynomial, none)"
            )
        d = tuple(float(x) for x in self.D)
        if not all(np.isfinite(d)):
            raise CalibrationError(f"intrinsics: D must be finite, got {d}")
        max_len = 8 if self.distortion_model == "rational_polynomial" else 5
        if len(d) > max_len:
            raise CalibrationError(
                f"intrinsics: D has {len(d)} coefficients; {self.distortion_model} takes at most {max_len}"
            )
        object.__setattr__(self, "D", d)

    @property
    def K(self) -> FloatArray:  # noqa: N802  (the camera matrix is K everywhere)
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return any(abs(x) > 0.0 for x in self.D)

    def coefficients(self) -> FloatArray:
        """(8,) float64: k1 k2 p1 p2 k3 k4 k5 k6 (zeros where absent)."""
        c = np.zeros(8)
        c[: len(self.D)] = self.D
        return c

    def cropped(self, u0: int, v0: int, width: int, height: int) -> Intrinsics:
        """Intrinsics of the sub-image ``[v0:v0+height, u0:u0+width]`` (the principal point shifts)."""
        return replace(self, width=width, height=height, cx=self.cx - u0, cy=self.cy - v0)

    @classmethod
    def from_camera_info(
        cls, info: Any, *, use_projection: bool = False, override: IntrinsicsOverride | None = None
    ) -> Intrinsics:
        """From a CameraInfo-like record (``K`` (3, 3) or (9,), ``D``, ``distortion_model``, ``P``, ``width``,
        ``height``, ``frame_id``).

        ``use_projection``: take ``P[:3, :3]`` and no distortion (for rectified images).
        ``override``: values that replace the message's (from the calibration file's ``[camera]`` table).
        """
        try:
            K = np.asarray(info.K, dtype=np.float64).reshape(3, 3)
            width, height = int(info.width), int(info.height)
        except (AttributeError, ValueError, TypeError) as exc:
            raise CalibrationError(f"CameraInfo: missing or malformed K/width/height ({exc})") from exc
        D: tuple[float, ...] = tuple(np.asarray(getattr(info, "D", ()), dtype=np.float64).ravel().tolist())
        model = str(getattr(info, "distortion_model", "plumb_bob") or ("plumb_bob" if D else "none"))
        if use_projection:
            P = np.asarray(info.P, dtype=np.float64).reshape(3, 4)
            K = P[:, :3]
            D, model = (), "none"
        if K[0, 0] == 0 and override is None:
            raise CalibrationError("CameraInfo: K is all zeros (uncalibrated camera); give intrinsics in [camera]")
        out = cls(
            width=width,
            height=height,
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
            D=D,
            distortion_model=model,
            frame_id=str(getattr(info, "frame_id", "")),
        )
        return override.apply(out) if override is not None else out


@dataclass(frozen=True)
class IntrinsicsOverride:
    """Values that replace those of a CameraInfo message; ``None`` keeps the message's."""

    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    D: tuple[float, ...] | None = None
    distortion_model: str | None = None
    frame_id: str | None = None
    width: int | None = None
    height: int | None = None

    def apply(self, base: Intrinsics) -> Intrinsics:
        """A copy of ``base`` with the non-None fields replaced."""
        changes = {k: v for k, v in self.__dict__.items() if v is not None}
        return replace(base, **changes)


# ---------------------------------------------------------------------------------------------------------
# distortion
# ---------------------------------------------------------------------------------------------------------
# OpenCV's plumb_bob / rational_polynomial model (k1 k2 p1 p2 k3 k4 k5 k6, the order of ``D``), on normalised
# coordinates (camera matrix = identity). Only called for a camera with non-zero distortion: an undistorted camera
# (the simulator's, D = 0) never reaches cv2, so its rays and projections are plain numpy.
def distort_normalised(xy: ArrayLike, coefficients: ArrayLike) -> FloatArray:
    """Apply plumb_bob / rational_polynomial distortion to normalised coordinates (N, 2) -> (N, 2)
    (``cv2.projectPoints`` of the rays ``(x, y, 1)``; NaN rows stay NaN)."""
    import cv2

    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    rays = np.concatenate([p, np.ones((len(p), 1))], axis=1).reshape(-1, 1, 3)
    # Against the closed form in numpy it replaced (same values to 2e-16; AMD EPYC, one thread, both in one run):
    # 8 points 12.5 against 30 us, 20k points 3.8 against 0.47 ms. The run-time caller projects a crop box's 8
    # corners per frame.
    out, _ = cv2.projectPoints(rays, _ZERO3, _ZERO3, _EYE3, np.asarray(coefficients, dtype=np.float64))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def undistort_normalised(xy_distorted: ArrayLike, coefficients: ArrayLike, *, iterations: int = 20) -> FloatArray:
    """Invert :func:`distort_normalised` (N, 2) -> (N, 2): ``cv2.undistortPoints`` with ``iterations`` fixed-point
    steps (its default of 5 leaves an error at the corners of a strongly distorted image). The per-pixel rays of a
    distorted camera come from here, once per camera (640x480: 94 ms, the numpy loop it replaced 89 ms; same rays
    to 2e-16)."""
    import cv2

    d = np.ascontiguousarray(np.asarray(xy_distorted, dtype=np.float64).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT, int(iterations), 0.0)
    out = cv2.undistortPoints(d, _EYE3, np.asarray(coefficients, dtype=np.float64), criteria=crit)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


_ZERO3 = np.zeros(3)
_EYE3 = np.eye(3)


@lru_cache(maxsize=8)
def _ray_table(intr: Intrinsics) -> tuple[FloatArray, FloatArray]:
    """Normalised ray coordinates x/z and y/z (H, W) float64 of every pixel (undistorted), read-only."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    xy = np.stack([(u.ravel() - intr.cx) / intr.fx, (v.ravel() - intr.cy) / intr.fy], axis=1)
    if intr.distorted:
        xy = undistort_normalised(xy, intr.coefficients())
    x = np.ascontiguousarray(xy[:, 0].reshape(intr.height, intr.width))
    y = np.ascontiguousarray(xy[:, 1].reshape(intr.height, intr.width))
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def pixel_rays(intr: Intrinsics, roi: Roi | None = None) -> FloatArray:
    """Normalised rays (h, w, 2) float64 (x/z, y/z) of the pixels of ``roi`` (the whole image if None)."""
    r = roi or Roi(0, 0, intr.width, intr.height)
    x, y = _ray_table(intr)
    return np.stack([x[r.v0 : r.v1, r.u0 : r.u1], y[r.v0 : r.v1, r.u0 : r.u1]], axis=-1)


# ---------------------------------------------------------------------------------------------------------
# depth -> points
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Roi:
    """A pixel rectangle ``[v0:v1, u0:u1]`` (half-open, columns u, rows v)."""

    u0: int
    v0: int
    u1: int
    v1: int

    @property
    def empty(self) -> bool:
        """Whether the rectangle holds no pixel."""
        return self.u1 <= self.u0 or self.v1 <= self.v0


@dataclass(frozen=True)
class DepthPoints:
    """Back-projected depth: ``points`` (N, 3) float64 metres, camera optical frame; ``index`` (N,) int64 flat
    index of each point's pixel inside ``roi`` (row-major); :attr:`pixels` (N, 2) int64 (u, v) in the full
    image, computed on first use."""

    points: FloatArray
    index: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    roi: Roi = field(default_factory=lambda: Roi(0, 0, 0, 0))
    stride: int = 1
    """Every ``stride``-th pixel of every ``stride``-th row of ``roi`` was back-projected; ``index`` counts in
    that sub-grid."""

    @cached_property
    def pixels(self) -> NDArray[np.int64]:
        """(N, 2) int64 (u, v) of each point in the full image."""
        w = max(-(-(self.roi.u1 - self.roi.u0) // self.stride), 1)
        rows, cols = np.divmod(self.index, w)
        return np.stack(
            [cols * self.stride + self.roi.u0, rows * self.stride + self.roi.v0], axis=1
        ).astype(np.int64)


def depth_scale_for(depth: NDArray[Any], depth_scale_m: float | None) -> float:
    """Metres per depth unit: given, else 1e-3 for integer images (16UC1 = mm), 1.0 for float (32FC1 = m)."""
    if depth_scale_m is not None:
        if not np.isfinite(depth_scale_m) or depth_scale_m <= 0:
            raise CalibrationError(f"depth_scale_m must be a positive number of metres per unit, got {depth_scale_m}")
        return float(depth_scale_m)
    if np.issubdtype(depth.dtype, np.integer):
        return 1e-3
    if np.issubdtype(depth.dtype, np.floating):
        return 1.0
    raise CalibrationError(f"depth image has unsupported dtype {depth.dtype} (expected uint16 mm or float metres)")


def depth_to_points(
    depth: ArrayLike,
    intrinsics: Intrinsics,
    *,
    depth_scale_m: float | None = None,
    roi: Roi | None = None,
    min_depth_m: float = 1e-3,
    max_depth_m: float = np.inf,
    stride: int = 1,
) -> DepthPoints:
    """Back-project a depth image (H, W) to points (N, 3), metres, camera optical frame (vectorised).

    ``depth``: z-depth per pixel, uint16 millimetres or float metres (``depth_scale_m`` overrides: metres per
    unit). NaN, 0 and values outside ``[min_depth_m, max_depth_m]`` are invalid and dropped.
    ``roi``: back-project only this rectangle (pixel indices in the result still refer to the full image).
    ``stride``: only every ``stride``-th pixel of every ``stride``-th row (a cheaper, sparser cloud).
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise CalibrationError(f"depth image: expected shape (H, W), got {d.shape}")
    if d.shape != (intrinsics.height, intrinsics.width):
        raise CalibrationError(
            f"depth image is {d.shape[1]}x{d.shape[0]} but the intrinsics are {intrinsics.width}x{intrinsics.height}"
        )
    scale = depth_scale_for(d, depth_scale_m)
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise CalibrationError(f"depth_to_points: stride must be an integer >= 1, got {stride!r}")
    stride = int(stride)
    r = roi or Roi(0, 0, intrinsics.width, intrinsics.height)
    if r.empty:
        return DepthPoints(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), r, stride)
    full = r == Roi(0, 0, intrinsics.width, intrinsics.height) and stride == 1
    sub = d if full else d[r.v0 : r.v1 : stride, r.u0 : r.u1 : stride]
    # mask in the image's own dtype (float32 / uint16): NaN fails both comparisons
    if np.issubdtype(sub.dtype, np.integer):
        z = sub.ravel()
        lo = max(int(np.ceil(min_depth_m / scale)), 1)
        valid = z >= lo
        if np.isfinite(max_depth_m):
            valid &= z <= int(np.floor(max_depth_m / scale))
    else:
        z = sub.ravel()
        hi = max_depth_m / scale if np.isfinite(max_depth_m) else np.finfo(np.float64).max
        valid = (z >= min_depth_m / scale) & (z <= hi)
    idx = np.flatnonzero(valid)
    zv = z[idx].astype(np.float64)
    if scale != 1.0:
        zv *= scale
    xt, yt = _ray_table(intrinsics)
    if not full:
        xt = xt[r.v0 : r.v1 : stride, r.u0 : r.u1 : stride]
        yt = yt[r.v0 : r.v1 : stride, r.u0 : r.u1 : stride]
    pts = np.empty((len(zv), 3))
    np.multiply(xt.ravel()[idx], zv, out=pts[:, 0])
    np.multiply(yt.ravel()[idx], zv, out=pts[:, 1])
    pts[:, 2] = zv
    return DepthPoints(pts, idx.astype(np.int64, copy=False), r, stride)


def project_points(points: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Project points (N, 3), camera optical frame, metres, to pixels (N, 2) float64 (u, v), with distortion.

    Points with z <= 0 project to NaN.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationError(f"points: expected shape (N, 3), got {P.shape}")
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = P[:, :2] / z[:, None]
    xy[z <= 0] = np.nan
    if intrinsics.distorted:
        xy = distort_normalised(xy, intrinsics.coefficients())
    return np.stack([xy[:, 0] * intrinsics.fx + intrinsics.cx, xy[:, 1] * intrinsics.fy + intrinsics.cy], axis=1)


def roi_of_points(points: ArrayLike, intrinsics: Intrinsics, *, margin_px: int = 2) -> Roi:
    """The pixel rectangle (clipped to the image) holding the projections of points (N, 3), camera frame.

    If any point lies behind the camera (z <= 0) the projection is unbounded: the whole image is returned.
    """
    P = np.asarray(points, dtype=np.float64)
    full = Roi(0, 0, intrinsics.width, intrinsics.height)
    if len(P) == 0:
        return Roi(0, 0, 0, 0)
    if np.any(P[:, 2] <= 1e-6):
        return full if np.any(P[:, 2] > 1e-6) else Roi(0, 0, 0, 0)
    uv = project_points(P, intrinsics)
    if intrinsics.distorted:
        # distortion can bend box edges outwards: be generous
        margin_px += int(0.02 * max(intrinsics.width, intrinsics.height))
    u0 = int(np.floor(uv[:, 0].min())) - margin_px
    v0 = int(np.floor(uv[:, 1].min())) - margin_px
    u1 = int(np.ceil(uv[:, 0].max())) + margin_px + 1
    v1 = int(np.ceil(uv[:, 1].max())) + margin_px + 1
    return Roi(
        max(0, min(u0, intrinsics.width)),
        max(0, min(v0, intrinsics.height)),
        max(0, min(u1, intrinsics.width)),
        max(0, min(v1, intrinsics.height)),
    )
