"""Pinhole depth rendering of triangle meshes (open3d raycasting), depth-sensor noise, back-projection.

Conventions (REP-103 / OpenCV optical frame): the camera looks along its +z axis, x to the right of the
image, y down. A pixel ``(u, v)`` (column, row, integers at pixel *centres*, as in ROS ``CameraInfo``) sees
the ray ``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame, so the ray parameter of a hit is the
z-depth in metres (open3d's ``t_hit`` is in units of the ray direction's length). Camera poses are
``T_world_cam`` (4, 4) float64: ``p_world = T_world_cam @ p_cam`` (the ``camera_depth_optical_frame`` pose
in the world, as TF gives it).

Invalid depth is ``NaN`` in every float array here (no hit, dropout, out of range); the 16UC1 helpers map
it to 0.

Typical use::

    K = CameraIntrinsics.d435_like()                       # 640 x 480, f = 615 px
    T = look_at(eye=[0.6, 0.0, 0.4], target=[0.0, 0.0, 0.0])
    res = render_depth([(V_world, F), (table_V, table_F)], intrinsics=K, T_world_cam=T)
    noisy = apply_depth_noise(res, intrinsics=K, rng=np.random.default_rng(0))
    pts_world = back_project(noisy, K, T_world_cam=T)      # (N, 3) float32 metres

Costs (2 cores, 640 x 480, ~7k triangles): ray cast ~15-25 ms, noise ~30 ms (see fea.md §4).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from virdo_est.errors import ConfigError, VirdoError

FloatArray = npt.NDArray[np.floating]
MeshLike = tuple[npt.ArrayLike, npt.ArrayLike]

__all__ = [
    "CameraIntrinsics",
    "DepthNoiseConfig",
    "RenderError",
    "RenderResult",
    "apply_depth_noise",
    "back_project",
    "decode_16uc1_mm",
    "encode_16uc1_mm",
    "look_at",
    "overlay",
    "projected_roi",
    "render_depth",
    "render_partial_view",
    "transform_points",
]


class RenderError(VirdoError, ValueError):
    """Bad input to the renderer (array shape, non-finite pose, empty mesh)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted depth camera (plumb_bob with D = 0).

    ``cx``, ``cy`` are in the ROS/OpenCV convention: pixel centres at integer coordinates, so the image
    centre of a 640-wide image is 319.5.
    """

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point column, pixels."""
    cy: float
    """Principal point row, pixels."""

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ConfigError(f"camera intrinsics: width and height must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(f"camera intrinsics: {name} is not finite ({getattr(self, name)})")
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"camera intrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> npt.NDArray[np.float64]:  # noqa: N802 (the conventional name)
        """The (3, 3) float64 intrinsic matrix (row-major, as ``CameraInfo.k``)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @classmethod
    def from_K(cls, K: npt.ArrayLike, *, width: int, height: int) -> CameraIntrinsics:  # noqa: N802
        """Build from a (3, 3) intrinsic matrix (skew must be zero)."""
        m = np.asarray(K, dtype=np.float64)
        if m.shape != (3, 3):
            raise RenderError(f"intrinsic matrix K must have shape (3, 3), got {m.shape}")
        if abs(m[0, 1]) > 1e-9:
            raise RenderError(f"intrinsic matrix K has skew {m[0, 1]}; only zero skew is supported")
        return cls(
            width=int(width),
            height=int(height),
            fx=float(m[0, 0]),
            fy=float(m[1, 1]),
            cx=float(m[0, 2]),
            cy=float(m[1, 2]),
        )

    @classmethod
    def d435_like(cls, *, width: int = 640, height: int = 480, focal_px: float = 615.0) -> CameraIntrinsics:
        """A RealSense-D435-like depth camera: 640 x 480, f = 615 px, centred principal point."""
        return cls(width=width, height=height, fx=focal_px, fy=focal_px, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Active-stereo (D435-like) depth noise and dropout (research note fea.md §4)."""

    baseline_m: float = 0.050
    """Stereo baseline, metres (axial noise sigma_z = z^2 * subpixel_px / (f * baseline))."""
    subpixel_px: float = 0.08
    """Disparity noise, pixels (1 sigma)."""
    grazing_start_deg: float = 70.0
    """Incidence angle (ray vs surface normal) where dropout starts."""
    grazing_end_deg: float = 85.0
    """Incidence angle beyond which every pixel drops out (probability ramps linearly in between)."""
    edge_jump_m: float = 0.02
    """A depth jump larger than this between 4-neighbours marks a depth discontinuity, metres."""
    edge_dropout: float = 0.5
    """Dropout probability on the (1-pixel dilated) discontinuity edges."""
    speckle: float = 0.002
    """Fraction of pixels randomly invalid."""
    min_depth_m: float = 0.10
    """Nearest valid depth, metres."""
    max_depth_m: float = 6.0
    """Farthest valid depth, metres."""

    def __post_init__(self) -> None:
        if self.baseline_m <= 0 or self.subpixel_px < 0:
            raise ConfigError(
                f"depth noise: baseline_m must be > 0 and subpixel_px >= 0 (got {self.baseline_m}, {self.subpixel_px})"
            )
        if not 0.0 <= self.grazing_start_deg < self.grazing_end_deg <= 90.0:
            raise ConfigError(
                f"depth noise: need 0 <= grazing_start_deg < grazing_end_deg <= 90 "
                f"(got {self.grazing_start_deg}, {self.grazing_end_deg})"
            )
        for name in ("edge_dropout", "speckle"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"depth noise: {name} must be a probability in [0, 1], got {v}")
        if not 0.0 <= self.min_depth_m < self.max_depth_m:
            raise ConfigError(
                f"depth noise: need 0 <= min_depth_m < max_depth_m (got {self.min_depth_m}, {self.max_depth_m})"
            )

    @classmethod
    def none(cls) -> DepthNoiseConfig:
        """No noise and no dropout (only the range limits stay)."""
        return cls(subpixel_px=0.0, grazing_start_deg=89.9, grazing_end_deg=90.0, edge_dropout=0.0, speckle=0.0)


@dataclass(frozen=True)
class RenderResult:
    """A noiseless rendered depth image and what each pixel sees."""

    depth_m: npt.NDArray[np.float32]
    """(H, W) float32 z-depth, metres, camera optical frame; NaN where no mesh is hit."""
    mesh_id: npt.NDArray[np.int32]
    """(H, W) int32 index of the hit mesh in the list given to :func:`render_depth`; -1: nothing hit."""
    cos_incidence: npt.NDArray[np.float32]
    """(H, W) float32 |cos| of the angle between ray and hit triangle normal; 0 where nothing is hit."""
    T_world_cam: npt.NDArray[np.float64] = field(repr=False)
    """(4, 4) float64 camera pose the image was rendered from."""


def _as_pose(T: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise RenderError(f"{name} must be a (4, 4) homogeneous transform, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise RenderError(f"{name} contains non-finite values")
    R = m[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise RenderError(f"{name} rotation block is not a proper rotation")
    return m


def _as_points(p: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise RenderError(f"{name} must have shape (N, 3), got {a.shape}")
    return a


def transform_points(T: npt.ArrayLike, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Apply a (4, 4) rigid transform to (N, 3) points; returns (N, 3) float64 in the target frame."""
    m = _as_pose(T, "T")
    p = _as_points(points, "points")
    out: npt.NDArray[np.float64] = p @ m[:3, :3].T + m[:3, 3]
    return out


def look_at(
    *, eye: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0.0, 0.0, 1.0)
) -> npt.NDArray[np.float64]:
    """Pose ``T_world_cam`` (4, 4) float64 of an optical-frame camera at ``eye`` looking at ``target``.

    ``eye``, ``target``, ``up`` (3,) in world coordinates, metres. The camera z axis points at the target,
    its y axis (image down) is as close to ``-up`` as possible.
    """
    e = np.asarray(eye, dtype=np.float64).reshape(3)
    t = np.asarray(target, dtype=np.float64).reshape(3)
    u = np.asarray(up, dtype=np.float64).reshape(3)
    z = t - e
    if np.linalg.norm(z) < 1e-9:
        raise RenderError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:
        raise RenderError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, e
    return T


def _camera_rays(intrinsics: CameraIntrinsics) -> npt.NDArray[np.float64]:
    """(H, W, 3) float64 ray directions in the camera frame with z = 1 (pixel centres at integer u, v)."""
    u = (np.arange(intrinsics.width, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    d = np.empty((intrinsics.height, intrinsics.width, 3), dtype=np.float64)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d


_RAY_CACHE: dict[CameraIntrinsics, tuple[npt.NDArray[np.float64], npt.NDArray[np.float32]]] = {}


def _cached_rays_and_inv_norm(intrinsics: CameraIntrinsics) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32]]:
    """Camera-frame rays (H, W, 3) float64 (z = 1) and 1 / their lengths (H, W) float32, cached."""
    hit = _RAY_CACHE.get(intrinsics)
    if hit is None:
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        rays = _camera_rays(intrinsics)
        hit = (rays, (1.0 / np.linalg.norm(rays, axis=-1)).astype(np.float32))
        _RAY_CACHE[intrinsics] = hit
    return hit


def _cached_rays(intrinsics: CameraIntrinsics) -> npt.NDArray[np.float64]:
    return _cached_rays_and_inv_norm(intrinsics)[0]


def render_depth(
    meshes: Sequence[MeshLike],
    *,
    intrinsics: CameraIntrinsics,
    T_world_cam: npt.ArrayLike,
    roi: tuple[int, int, int, int] | None = None,
) -> RenderResult:
    """Ray-cast the meshes (all in the world frame) from a pinhole camera; noiseless.

    ``meshes``: a sequence of ``(vertices (V, 3) metres, world frame, faces (F, 3) int)``; the mesh id of a
    pixel is the position of its mesh in this sequence. ``roi`` ``(u0, v0, u1, v1)`` (pixels, half-open) casts
    only the rays of that window (the rest of the image reads "no hit"); see :func:`projected_roi`. Returns a
    full-size :class:`RenderResult` (z-depth, mesh id, incidence).
    """
    import open3d as o3d

    T = _as_pose(T_world_cam, "T_world_cam")
    if len(meshes) == 0:
        raise RenderError("render_depth: no meshes given")
    scene = o3d.t.geometry.RaycastingScene()
    geometry_ids: list[int] = []
    for i, (verts, faces) in enumerate(meshes):
        V = _as_points(verts, f"meshes[{i}] vertices")
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
            raise RenderError(f"meshes[{i}] faces must have shape (F, 3) with F > 0, got {F.shape}")
        if not np.issubdtype(F.dtype, np.integer):
            raise RenderError(f"meshes[{i}] faces must be integers, got dtype {F.dtype}")
        if F.min() < 0 or F.max() >= V.shape[0]:
            raise RenderError(f"meshes[{i}] faces index outside 0..{V.shape[0] - 1}")
        if not np.all(np.isfinite(V)):
            raise RenderError(f"meshes[{i}] vertices contain non-finite values")
        gid = scene.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(V, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(F, dtype=np.uint32)),
        )
        geometry_ids.append(int(gid))

    d_cam, inv_norm = _cached_rays_and_inv_norm(intrinsics)
    H, W = intrinsics.height, intrinsics.width
    u0, v0, u1, v1 = (0, 0, W, H) if roi is None else roi
    if not (0 <= u0 <= u1 <= W and 0 <= v0 <= v1 <= H):
        raise RenderError(f"roi {roi} is not a window of the {W}x{H} image (u0, v0, u1, v1 half-open)")
    depth = np.full((H, W), np.nan, dtype=np.float32)
    mesh_id = np.full((H, W), -1, dtype=np.int32)
    cos = np.zeros((H, W), dtype=np.float32)
    if u1 == u0 or v1 == v0:
        return RenderResult(depth_m=depth, mesh_id=mesh_id, cos_incidence=cos, T_world_cam=T)
    R = T[:3, :3]
    rays = np.empty((v1 - v0, u1 - u0, 6), dtype=np.float32)
    rays[..., :3] = T[:3, 3]
    np.matmul(d_cam[v0:v1, u0:u1], R.T, out=rays[..., 3:], casting="same_kind")
    ans = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=0)
    t_hit = ans["t_hit"].numpy()
    gids = ans["geometry_ids"].numpy()
    normals = ans["primitive_normals"].numpy()

    hit = np.isfinite(t_hit)
    depth[v0:v1, u0:u1] = np.where(hit, t_hit, np.float32(np.nan))
    lut = np.full(max(geometry_ids) + 1, -1, dtype=np.int32)
    lut[np.asarray(geometry_ids)] = np.arange(len(geometry_ids), dtype=np.int32)
    ids = np.full(t_hit.shape, -1, dtype=np.int32)
    ids[hit] = lut[gids[hit].astype(np.int64)]
    mesh_id[v0:v1, u0:u1] = ids
    dots = np.einsum("hwc,hwc->hw", rays[..., 3:], normals)
    cos[v0:v1, u0:u1] = np.where(hit, np.abs(dots) * inv_norm[v0:v1, u0:u1], np.float32(0.0))
    return RenderResult(depth_m=depth, mesh_id=mesh_id, cos_incidence=cos, T_world_cam=T)


def projected_roi(
    points_world: npt.ArrayLike, *, intrinsics: CameraIntrinsics, T_world_cam: npt.ArrayLike, margin_px: int = 2
) -> tuple[int, int, int, int] | None:
    """The image window ``(u0, v0, u1, v1)`` (half-open, clipped) that holds every projected point, widened
    by ``margin_px``; None when a point is behind (or within 1 mm of) the camera plane, so the whole image
    must be cast. ``points_world`` (N, 3) metres: e.g. a mesh's vertices (a convex hull of the triangles).
    """
    P = transform_points(np.linalg.inv(_as_pose(T_world_cam, "T_world_cam")), points_world)
    if len(P) == 0:
        return (0, 0, 0, 0)
    if np.any(P[:, 2] < 1e-3):
        return None
    u = intrinsics.fx * P[:, 0] / P[:, 2] + intrinsics.cx
    v = intrinsics.fy * P[:, 1] / P[:, 2] + intrinsics.cy
    W, H = intrinsics.width, intrinsics.height
    u0 = int(np.clip(np.floor(u.min()) - margin_px, 0, W))
    u1 = int(np.clip(np.ceil(u.max()) + 1 + margin_px, 0, W))
    v0 = int(np.clip(np.floor(v.min()) - margin_px, 0, H))
    v1 = int(np.clip(np.ceil(v.max()) + 1 + margin_px, 0, H))
    return (u0, v0, max(u0, u1), max(v0, v1))


def overlay(back: RenderResult, front: RenderResult, *, id_offset: int = 0) -> RenderResult:
    """Compose two renders of the same camera: per pixel the nearer hit wins (opaque surfaces).

    Equal to rendering both mesh lists together (``back``'s meshes first), with ``front``'s mesh ids shifted
    by ``id_offset`` (the number of meshes in ``back``). Use it to render a static background once per session
    and only the moving meshes (in a :func:`projected_roi` window) per frame.
    """
    if back.depth_m.shape != front.depth_m.shape:
        raise RenderError(f"overlay: image shapes differ ({back.depth_m.shape} vs {front.depth_m.shape})")
    if not np.allclose(back.T_world_cam, front.T_world_cam, atol=1e-12):
        raise RenderError("overlay: the two renders come from different camera poses")
    zb = np.where(np.isfinite(back.depth_m), back.depth_m, np.inf)
    zf = np.where(np.isfinite(front.depth_m), front.depth_m, np.inf)
    take = zf < zb
    return RenderResult(
        depth_m=np.where(take, front.depth_m, back.depth_m).astype(np.float32),
        mesh_id=np.where(take, front.mesh_id + np.int32(id_offset), back.mesh_id).astype(np.int32),
        cos_incidence=np.where(take, front.cos_incidence, back.cos_incidence).astype(np.float32),
        T_world_cam=back.T_world_cam,
    )


def _discontinuity_edges(depth: npt.NDArray[np.float32], jump_m: float) -> npt.NDArray[np.bool_]:
    """(H, W) bool: pixels next to a depth jump > jump_m (or a hit/no-hit border), dilated by one pixel."""
    z = np.where(np.isfinite(depth), depth, np.float32(1e6))
    edge = np.zeros(depth.shape, dtype=bool)
    dx = np.abs(np.diff(z, axis=1)) > jump_m
    dy = np.abs(np.diff(z, axis=0)) > jump_m
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    grown = edge.copy()
    grown[1:, :] |= edge[:-1, :]
    grown[:-1, :] |= edge[1:, :]
    grown[:, 1:] |= edge[:, :-1]
    grown[:, :-1] |= edge[:, 1:]
    return grown


def apply_depth_noise(
    result: RenderResult,
    *,
    intrinsics: CameraIntrinsics,
    config: DepthNoiseConfig | None = None,
    rng: np.random.Generator,
) -> npt.NDArray[np.float32]:
    """A noisy, holed depth image from a noiseless render; (H, W) float32 metres, NaN = invalid.

    Axial Gaussian noise sigma_z = z^2 * subpixel / (f * b) with f = ``intrinsics.fx``; dropout ramping from
    ``grazing_start_deg`` to ``grazing_end_deg`` incidence; ``edge_dropout`` on depth discontinuities; random
    ``speckle``; out-of-range depths invalid. Deterministic for a given ``rng`` state.
    """
    cfg = config or DepthNoiseConfig()
    z = result.depth_m
    if z.shape != (intrinsics.height, intrinsics.width):
        raise RenderError(
            f"depth image shape {z.shape} does not match the intrinsics ({intrinsics.height}, {intrinsics.width})"
        )
    valid = np.isfinite(z)
    f32 = np.float32
    z0 = np.where(valid, z, f32(0.0))
    noisy = z0 + (z0 * z0) * f32(cfg.subpixel_px / (intrinsics.fx * cfg.baseline_m)) * rng.standard_normal(
        z.shape, dtype=np.float32
    )

    # survival probability = product over the independent dropout causes; one uniform draw per pixel
    cos = result.cos_incidence
    keep_p = np.full(z.shape, f32(1.0 - cfg.speckle), dtype=np.float32)
    grazing = valid & (cos < np.cos(np.deg2rad(cfg.grazing_start_deg)))
    if grazing.any():
        # dropout probability: 0 below grazing_start_deg, 1 beyond grazing_end_deg, linear in the angle
        ang = np.rad2deg(np.arccos(np.clip(cos[grazing], f32(0.0), f32(1.0))))
        keep_p[grazing] *= f32(1.0) - np.clip(
            (ang - f32(cfg.grazing_start_deg)) / f32(cfg.grazing_end_deg - cfg.grazing_start_deg), f32(0.0), f32(1.0)
        )
    if cfg.edge_dropout > 0.0:
        keep_p[_discontinuity_edges(z, cfg.edge_jump_m)] *= f32(1.0 - cfg.edge_dropout)
    drop = rng.random(z.shape, dtype=np.float32) >= keep_p
    keep = valid & ~drop & (noisy >= f32(cfg.min_depth_m)) & (noisy <= f32(cfg.max_depth_m))
    return np.where(keep, noisy, f32(np.nan)).astype(np.float32, copy=False)


def back_project(
    depth_m: npt.ArrayLike,
    intrinsics: CameraIntrinsics,
    *,
    T_world_cam: npt.ArrayLike | None = None,
    mask: npt.ArrayLike | None = None,
) -> npt.NDArray[np.float32]:
    """Points (N, 3) float32, metres, of the valid pixels of a depth image (row-major pixel order).

    ``depth_m`` (H, W) z-depth in metres (NaN, inf or <= 0 = invalid). Points are in the camera optical
    frame, or in the world frame when ``T_world_cam`` is given. ``mask`` (H, W) bool restricts the pixels
    used.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    if z.shape != (intrinsics.height, intrinsics.width):
        raise RenderError(
            f"depth image shape {z.shape} does not match the intrinsics ({intrinsics.height}, {intrinsics.width})"
        )
    valid = np.isfinite(z) & (z > 0)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != z.shape:
            raise RenderError(f"mask shape {m.shape} does not match the depth image {z.shape}")
        valid &= m
    rays = _cached_rays(intrinsics)
    pts = rays[valid] * z[valid][:, None]
    if T_world_cam is not None:
        pts = transform_points(T_world_cam, pts)
    return pts.astype(np.float32)


def render_partial_view(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    *,
    intrinsics: CameraIntrinsics,
    T_mesh_cam: npt.ArrayLike,
    noise: DepthNoiseConfig | None = None,
    rng: np.random.Generator | None = None,
    occluders: Sequence[MeshLike] = (),
) -> npt.NDArray[np.float32]:
    """The partial point cloud (N, 3) float32 a depth camera sees of one mesh, in the mesh frame, metres.

    ``vertices`` (V, 3) metres and ``faces`` (F, 3) of the mesh, ``T_mesh_cam`` (4, 4) the camera
    optical-frame pose in the mesh frame, ``occluders`` further meshes (mesh frame) that hide parts of it but
    are not returned.
    With ``noise`` (needs ``rng``) the depth gets the sensor noise and dropout first.
    """
    res = render_depth([(vertices, faces), *occluders], intrinsics=intrinsics, T_world_cam=T_mesh_cam)
    depth = res.depth_m
    if noise is not None:
        if rng is None:
            raise RenderError("render_partial_view: noise needs an rng (np.random.Generator)")
        depth = apply_depth_noise(res, intrinsics=intrinsics, config=noise, rng=rng)
    return back_project(depth, intrinsics, T_world_cam=T_mesh_cam, mask=res.mesh_id == 0)


def encode_16uc1_mm(depth_m: npt.ArrayLike) -> npt.NDArray[np.uint16]:
    """(H, W) depth in metres (NaN = invalid) to 16UC1 millimetres (0 = invalid, rounded; > 65.535 m: 0)."""
    z = np.asarray(depth_m, dtype=np.float64)
    mm = np.where(np.isfinite(z) & (z > 0), np.rint(z * 1000.0), 0.0)
    mm = np.where(mm > 65535, 0.0, mm)
    return mm.astype(np.uint16)


def decode_16uc1_mm(depth_mm: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """(H, W) 16UC1 millimetres (0 = invalid) to float32 metres (NaN = invalid)."""
    a = np.asarray(depth_mm)
    if a.dtype != np.uint16:
        raise RenderError(f"16UC1 depth must be uint16, got {a.dtype}")
    return np.where(a > 0, a.astype(np.float32) / np.float32(1000.0), np.float32(np.nan)).astype(np.float32)
