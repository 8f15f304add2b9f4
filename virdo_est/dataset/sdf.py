"""Ground-truth signed-distance samples of a closed triangle mesh (open3d ``RaycastingScene``).

Sampling (fractions of :class:`SdfConfig`), all drawn from a seeded ``numpy.random.Generator``:

* on-surface (default 50 %): area-weighted points on the triangles; ``sdf = 0`` exactly, ``on_surface``
  true, ``normal`` = the triangle's unit outward normal;
* near-surface (40 %): surface points plus isotropic Gaussian offsets (σ = 2 mm for half, 10 mm for the
  other half), true signed distance;
* uniform (10 %): uniform in the mesh's bounding box padded by 2 cm, true signed distance.

Off-surface normals are zero (docs/interfaces.md). Signed distances are exact point–triangle distances
(open3d), negative inside, the sign from ``nsamples`` (odd) parity rays. Everything is returned in the
**normalised frame** ``x_norm = (x_m - center_m) / scale_m`` (distances divided by ``scale_m``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.errors import DatasetError


@dataclass(frozen=True)
class SdfConfig:
    """How many SDF query points to draw and where."""

    n_points: int = 25_000
    """Query points per shape."""
    on_surface_fraction: float = 0.5
    """Share of points on the surface (sdf = 0, with normals)."""
    near_fraction: float = 0.4
    """Share of points near the surface (Gaussian offsets)."""
    near_sigmas_m: tuple[float, float] = (0.002, 0.010)
    """Standard deviations of the near-surface offsets, metres (each used for half the near points)."""
    pad_m: float = 0.02
    """Padding of the bounding box for the uniform points, metres."""
    ray_samples: int = 3
    """Parity rays for the inside test (odd)."""
    threads: int = 1
    """open3d threads (1: the dataset build already runs one process per core)."""


def sample_surface(
    vertices_m: NDArray[np.float64], faces: NDArray[np.integer], n: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``n`` area-weighted points (n, 3) metres on a triangle mesh and their face normals (n, 3) unit."""
    v = np.asarray(vertices_m, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    if not np.all(np.isfinite(area2)) or area2.sum() <= 0:
        raise DatasetError("cannot sample a surface with zero area")
    fid = rng.choice(f.shape[0], size=n, p=area2 / area2.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    pts = w0[:, None] * a[fid] + w1[:, None] * b[fid] + w2[:, None] * c[fid]
    normals = cross[fid] / np.maximum(area2[fid], 1e-300)[:, None]
    return pts, normals


def signed_distance(
    vertices_m: NDArray[np.float64],
    faces: NDArray[np.integer],
    points_m: NDArray[np.float64],
    *,
    ray_samples: int = 3,
    threads: int = 1,
) -> NDArray[np.float64]:
    """Exact signed distance (P,) metres from ``points_m`` (P, 3) to a closed mesh; negative inside."""
    import open3d as o3d

    if ray_samples % 2 != 1:
        raise DatasetError(f"ray_samples must be odd, got {ray_samples}")
    scene = o3d.t.geometry.RaycastingScene()
    tensor: Any = o3d.core.Tensor
    scene.add_triangles(
        tensor(np.ascontiguousarray(vertices_m, dtype=np.float32)),
        tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    q = tensor(np.ascontiguousarray(points_m, dtype=np.float32))
    d = scene.compute_signed_distance(q, nthreads=threads, nsamples=ray_samples)
    return np.asarray(d.numpy(), dtype=np.float64)


def sample_sdf(
    vertices_m: NDArray[np.float64],
    faces: NDArray[np.integer],
    *,
    center_m: NDArray[np.float64],
    scale_m: float,
    rng: np.random.Generator,
    config: SdfConfig | None = None,
) -> dict[str, NDArray[np.generic]]:
    """SDF samples of one shape, normalised frame.

    ``vertices_m`` (V, 3) metres object frame, ``faces`` (F, 3) outward winding; ``center_m`` (3,) and
    ``scale_m`` the object's normalisation. Returns ``query_points`` (P, 3) float32 norm, ``query_sdf`` (P,)
    float32 norm units, ``query_on_surface`` (P,) bool, ``query_normals`` (P, 3) float32 (zero off-surface).
    """
    cfg = config or SdfConfig()
    if cfg.n_points < 3:
        raise DatasetError(f"n_points must be >= 3, got {cfg.n_points}")
    if not scale_m > 0:
        raise DatasetError(f"scale_m must be positive, got {scale_m}")
    n_on = round(cfg.n_points * cfg.on_surface_fraction)
    n_near = round(cfg.n_points * cfg.near_fraction)
    n_uni = cfg.n_points - n_on - n_near
    if n_uni < 0 or n_on < 0 or n_near < 0:
        raise DatasetError("SDF sampling fractions must be non-negative and sum to at most 1")
    v = np.asarray(vertices_m, dtype=np.float64)
    on_pts, on_n = sample_surface(v, faces, n_on, rng)
    base, _ = sample_surface(v, faces, n_near, rng)
    sig = np.where(np.arange(n_near) < n_near // 2, cfg.near_sigmas_m[0], cfg.near_sigmas_m[1])
    near = base + rng.normal(size=(n_near, 3)) * sig[:, None]
    lo = v.min(axis=0) - cfg.pad_m
    hi = v.max(axis=0) + cfg.pad_m
    uni = lo + rng.random((n_uni, 3)) * (hi - lo)
    off = np.concatenate([near, uni])
    d_off = signed_distance(v, faces, off, ray_samples=cfg.ray_samples, threads=cfg.threads)
    center = np.asarray(center_m, dtype=np.float64)
    pts = np.concatenate([on_pts, off])
    sdf = np.concatenate([np.zeros(n_on), d_off])
    on = np.zeros(pts.shape[0], dtype=bool)
    on[:n_on] = True
    normals = np.zeros_like(pts)
    normals[:n_on] = on_n
    return {
        "query_points": ((pts - center) / scale_m).astype(np.float32),
        "query_sdf": (sdf / scale_m).astype(np.float32),
        "query_on_surface": on,
        "query_normals": normals.astype(np.float32),
    }
