"""SDF grids, marching cubes and surface sampling, in the normalised frame (model space, ``[-1, 1]³``).

An SDF is any callable ``sdf(points) -> values`` taking ``(N, 3)`` float32 points in the normalised frame
and returning ``(N,)`` SDF values in normalised units (negative inside); :func:`torch_sdf` wraps a torch
function (evaluated under ``torch.no_grad``). The grid is a proper ``meshgrid(indexing="ij")`` over ``[lo,
hi]³`` with ``resolution`` samples per axis: ``values[i, j, k]`` is the SDF at ``(lo + i·h, lo + j·h, lo +
k·h)``, ``h = (hi − lo) / (resolution − 1)`` (no DeepSDF-style integer-division shear).

Narrow-band evaluation (the default, :class:`GridConfig.narrow_band`): the grid is evaluated coarse to fine.
The coarsest level (stride ``S = 2^L`` fine cells, at least ``coarse_cells`` cells per axis) is evaluated
everywhere; at each finer level (stride halves) only the cells whose parent cell was *near the surface* are
evaluated, where near means the corners change sign or one corner has ``|s| < band_margin · cell diagonal``.
Everywhere else a value is copied from a corner of the coarser cell it lies in (correct sign, approximate
magnitude), so marching cubes sees exact values in every fine cell the surface can cross. This is exact for
any SDF whose Lipschitz constant is below ``2 · band_margin`` (a true distance field has constant 1; the
default margin 1.0 allows 2): every point of a cell is within half a diagonal of a corner, so a cell whose
corners share a sign and all have ``|s| ≥ margin · diagonal`` holds no zero. A learned SDF much steeper than
a distance field can lose features thinner than a coarse cell — set ``narrow_band=False`` to evaluate every
point. The cost drops from ``R³`` to roughly ``area · R²`` evaluations (see benchmarks/evaluate.py).

Marching cubes (:func:`marching_cubes`): scikit-image (default; Lewiner) or Open3D's Flying Edges, both
returning vertices in the normalised frame and triangles wound outward (counter-clockwise seen from
outside).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from virdo_est.errors import VirdoError
from virdo_est.files import atomic_write

__all__ = [
    "GridConfig",
    "MeshingError",
    "SdfFn",
    "SdfGrid",
    "SurfaceMesh",
    "evaluate_sdf_grid",
    "grid_axis",
    "marching_cubes",
    "reconstruct",
    "sample_surface",
    "torch_sdf",
    "write_ply",
]

SdfFn = Callable[[np.ndarray], np.ndarray]
"""``sdf(points (N, 3) float32, normalised frame) -> (N,) SDF values, normalised units, negative inside``."""


class MeshingError(VirdoError):
    """Bad meshing input: a resolution out of range, an SDF returning the wrong shape or non-finite values."""


@dataclass(frozen=True)
class GridConfig:
    """How an SDF is sampled on a regular grid."""

    resolution: int = 256
    """Samples per axis (the paper uses 400; ≥ 8)."""
    lo: float = -1.0
    """Lower grid bound on every axis, normalised units."""
    hi: float = 1.0
    """Upper grid bound on every axis, normalised units."""
    chunk_points: int = 1 << 14
    """Points per SDF call. Small enough that a hypo-network's activations stay in cache: 16k points ran an
    H=96 MLP 2.4× faster per point than 131k on this CPU."""
    narrow_band: bool = True
    """Evaluate coarse to fine, only near the surface (see the module docstring); False: every grid point."""
    coarse_cells: int = 32
    """Minimum number of cells per axis at the coarsest narrow-band level."""
    band_margin: float = 1.0
    """Refine a cell when a corner has ``|s| < band_margin × cell diagonal`` (or the corners change sign)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.resolution, int) and 8 <= self.resolution <= 2048):
            raise MeshingError(f"resolution must be an integer in [8, 2048], got {self.resolution!r}")
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.hi > self.lo):
            raise MeshingError(f"grid bounds must satisfy lo < hi, got lo={self.lo!r}, hi={self.hi!r}")
        if self.chunk_points < 1:
            raise MeshingError(f"chunk_points must be ≥ 1, got {self.chunk_points!r}")
        if self.coarse_cells < 2:
            raise MeshingError(f"coarse_cells must be ≥ 2, got {self.coarse_cells!r}")
        if not (self.band_margin > 0 and math.isfinite(self.band_margin)):
            raise MeshingError(f"band_margin must be > 0, got {self.band_margin!r}")

    @property
    def spacing(self) -> float:
        """Grid spacing h, normalised units."""
        return (self.hi - self.lo) / (self.resolution - 1)


@dataclass(frozen=True, eq=False)
class SdfGrid:
    """An SDF sampled on a regular grid (see the module docstring for the index ↔ coordinate convention)."""

    values: np.ndarray
    """(R, R, R) float32 SDF values, normalised units; ``values[i, j, k]`` at ``origin + (i, j, k)·h``."""
    origin: float
    """Coordinate of index 0 on every axis, normalised units."""
    spacing: float
    """Grid spacing h, normalised units."""
    n_evaluated: int
    """How many SDF evaluations filled it (``R³`` without narrow band)."""

    @property
    def resolution(self) -> int:
        return int(self.values.shape[0])


@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """A triangle mesh, normalised frame, triangles wound outward."""

    vertices: np.ndarray
    """(V, 3) float32, normalised frame."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices."""

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0

    def triangle_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas, normalised units²."""
        v = self.vertices.astype(np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def signed_volume(self) -> float:
        """Enclosed volume, normalised units³ (positive for an outward-wound closed mesh)."""
        v = self.vertices.astype(np.float64)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def to_metres(self, *, center_m: np.ndarray, scale_m: float) -> SurfaceMesh:
        """The same mesh in the object frame, metres (``x_m = x_norm · scale_m + center_m``)."""
        c = np.asarray(center_m, dtype=np.float64).reshape(3)
        return SurfaceMesh((self.vertices * scale_m + c).astype(np.float32), self.faces)


def torch_sdf(fn: Callable[[Any], Any], *, device: str = "cpu") -> SdfFn:
    """Wrap ``fn(points torch (N, 3) float32) -> torch (N,)`` as a numpy :data:`SdfFn` under ``no_grad``."""
    import torch

    def sdf(points: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = fn(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)).to(device))
        return out.detach().to("cpu").numpy().reshape(-1)

    return sdf


def grid_axis(resolution: int, *, lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
    """(R,) float64 sample coordinates of one grid axis, ``lo`` and ``hi`` included."""
    return np.linspace(lo, hi, resolution)


def _call(sdf: SdfFn, pts: np.ndarray, chunk: int) -> np.ndarray:
    out = np.empty(len(pts), dtype=np.float32)
    for start in range(0, len(pts), chunk):
        part = pts[start : start + chunk]
        val = np.asarray(sdf(part))
        if val.shape not in ((len(part),), (len(part), 1)):
            raise MeshingError(f"the SDF returned shape {val.shape} for {len(part)} points, expected ({len(part)},)")
        val = val.reshape(-1).astype(np.float32, copy=False)
        if not np.isfinite(val).all():
            raise MeshingError("the SDF returned NaN or infinite values on the grid")
        out[start : start + chunk] = val
    return out


def _eval_indices(sdf: SdfFn, idx: tuple[np.ndarray, ...], *, lo: float, step: float, chunk: int) -> np.ndarray:
    """SDF at grid indices ``idx`` (three int arrays) of a grid with origin ``lo`` and spacing ``step``."""
    n = len(idx[0])
    out = np.empty(n, dtype=np.float32)
    for start in range(0, n, chunk):
        sl = slice(start, start + chunk)
        pts = np.stack([lo + idx[a][sl] * step for a in range(3)], axis=1).astype(np.float32)
        out[sl] = _call(sdf, pts, chunk)
    return out


def _upsample2(v: np.ndarray) -> np.ndarray:
    """×2 refinement (n, n, n) → (2n − 1)³ by nearest-lower fill: fine index i takes coarse index i // 2.

    The old samples land on the even indices. Every other fine value lies in a coarse cell and takes one of
    its corners' values, so inside a coarse cell whose corners share a sign the fill keeps that sign — all
    that marching cubes needs where the narrow band does not evaluate. One allocation, eight strided copies.
    """
    n = v.shape[0]
    out = np.empty((2 * n - 1,) * 3, dtype=v.dtype)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                out[a::2, b::2, c::2] = v[: n - a, : n - b, : n - c]
    return out


_CORNERS = np.array([(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.int64)
# the 19 points of a refined cell (offsets 0..2 in fine units) that are not corners of the coarse cell
_NEW_POINTS = np.array(
    [(a, b, c) for a in range(3) for b in range(3) for c in range(3) if (a % 2, b % 2, c % 2) != (0, 0, 0)],
    dtype=np.int64,
)


def _near_cells(v: np.ndarray, band: float) -> np.ndarray:
    """(n−1)³ bool: cells whose 8 corners change sign or include one with |s| < band."""
    m = v.shape[0] - 1
    cs = [v[a : a + m, b : b + m, c : c + m] for a, b, c in _CORNERS]
    mn = cs[0].copy()
    mx = cs[0].copy()
    mabs = np.abs(cs[0])
    for c in cs[1:]:
        np.minimum(mn, c, out=mn)
        np.maximum(mx, c, out=mx)
        np.minimum(mabs, np.abs(c), out=mabs)
    return ((mn <= 0) & (mx >= 0)) | (mabs < band)


def _near_listed(v: np.ndarray, cells: np.ndarray, band: float) -> np.ndarray:
    """The same test for the listed cells only: cells (K, 3) int lower-corner indices → (K,) bool."""
    vals = np.stack([v[cells[:, 0] + a, cells[:, 1] + b, cells[:, 2] + c] for a, b, c in _CORNERS], axis=1)
    return ((vals.min(axis=1) <= 0) & (vals.max(axis=1) >= 0)) | (np.abs(vals).min(axis=1) < band)


def evaluate_sdf_grid(sdf: SdfFn, config: GridConfig | None = None, **overrides: Any) -> SdfGrid:
    """Sample ``sdf`` on the regular grid of ``config`` (fields overridable by keyword, e.g. resolution=64).

    Returns:
        An :class:`SdfGrid` of shape (R, R, R), float32, normalised units.
    """
    cfg = config or GridConfig()
    if overrides:
        cfg = GridConfig(**{**cfg.__dict__, **overrides})
    R, h, lo = cfg.resolution, cfg.spacing, cfg.lo
    stride = 1
    if cfg.narrow_band:
        while math.ceil((R - 1) / (stride * 2)) >= cfg.coarse_cells:
            stride *= 2
    if stride == 1:
        axis = np.arange(R)
        idx = tuple(a.reshape(-1) for a in np.meshgrid(axis, axis, axis, indexing="ij"))
        vals = _eval_indices(sdf, idx, lo=lo, step=h, chunk=cfg.chunk_points)
        return SdfGrid(values=vals.reshape(R, R, R), origin=lo, spacing=h, n_evaluated=R**3)

    # cells per axis at the coarsest level; the padded grid has n_top·stride + 1 ≥ R points per axis
    n_top = math.ceil((R - 1) / stride)
    axis = np.arange(n_top + 1)
    idx = tuple(a.reshape(-1) for a in np.meshgrid(axis, axis, axis, indexing="ij"))
    v = _eval_indices(sdf, idx, lo=lo, step=stride * h, chunk=cfg.chunk_points).reshape((n_top + 1,) * 3)
    n_eval = v.size
    cells = np.argwhere(_near_cells(v, cfg.band_margin * math.sqrt(3.0) * stride * h))  # (K, 3) near cells
    s = stride
    while s > 1 and len(cells):
        s //= 2
        v = _upsample2(v)
        # every point of a near cell, on the finer level, that the coarser level did not sample
        pts = (2 * cells[:, None, :] + _NEW_POINTS[None, :, :]).reshape(-1, 3)
        lin = np.unique(np.ravel_multi_index((pts[:, 0], pts[:, 1], pts[:, 2]), v.shape))
        sel = np.unravel_index(lin, v.shape)
        v[sel] = _eval_indices(sdf, sel, lo=lo, step=s * h, chunk=cfg.chunk_points)
        n_eval += len(lin)
        if s > 1:
            children = (2 * cells[:, None, :] + _CORNERS[None, :, :]).reshape(-1, 3)
            cells = children[_near_listed(v, children, cfg.band_margin * math.sqrt(3.0) * s * h)]
    while s > 1:  # no cell was near the surface: finish the fill (the grid has no zero crossing)
        s //= 2
        v = _upsample2(v)
    values = np.ascontiguousarray(v[:R, :R, :R])
    return SdfGrid(values=values, origin=lo, spacing=h, n_evaluated=int(n_eval))


def marching_cubes(
    grid: SdfGrid, *, level: float = 0.0, method: Literal["skimage", "open3d"] = "skimage"
) -> SurfaceMesh:
    """The ``level`` iso-surface of ``grid`` (an empty mesh when the grid never crosses it).

    Returns:
        A :class:`SurfaceMesh`, vertices (V, 3) float32 in the normalised frame, faces (F, 3) int32 wound
        outward (for an SDF negative inside).
    """
    vals = grid.values
    if vals.ndim != 3 or min(vals.shape) < 2:
        raise MeshingError(f"marching_cubes: expected an (R, R, R) grid, got shape {vals.shape}")
    empty = SurfaceMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
    if not (vals.min() < level < vals.max()):
        return empty
    h, o = grid.spacing, grid.origin
    if method == "skimage":
        from skimage import measure

        verts, faces, _, _ = measure.marching_cubes(vals, level=level, spacing=(h, h, h))
        verts = verts + o
    elif method == "open3d":
        import open3d as o3d

        tm = o3d.t.geometry.TriangleMesh.create_isosurfaces(
            o3d.core.Tensor(np.ascontiguousarray(vals, dtype=np.float32)),  # type: ignore[call-overload]
            [float(level)],
        )
        # Open3D reads the volume as [z, y, x] and winds triangles inward for negative-inside fields;
        # swapping the x and z columns back is a reflection, which also reverses the winding, so the faces
        # stay as given.
        verts = tm.vertex.positions.numpy()[:, ::-1] * h + o
        faces = tm.triangle.indices.numpy()
    else:
        raise MeshingError(f"marching_cubes: unknown method {method!r} (expected 'skimage' or 'open3d')")
    if len(faces) == 0:
        return empty
    return SurfaceMesh(np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(faces, np.int32))


def reconstruct(
    sdf: SdfFn,
    config: GridConfig | None = None,
    *,
    method: Literal["skimage", "open3d"] = "skimage",
    **overrides: Any,
) -> tuple[SurfaceMesh, SdfGrid]:
    """Grid + marching cubes in one call: ``(mesh, grid)`` of the zero level set of ``sdf``."""
    grid = evaluate_sdf_grid(sdf, config, **overrides)
    return marching_cubes(grid, method=method), grid


def sample_surface(
    mesh: SurfaceMesh,
    n: int,
    *,
    rng: np.random.Generator,
    mode: Literal["vertices", "area"] = "vertices",
) -> np.ndarray:
    """``n`` points on ``mesh`` (normalised frame), (min(n, V), 3) or (n, 3) float32.

    ``mode="vertices"``: a random subset of ``n`` distinct vertices (all of them when there are fewer), as
    the public notebook does; ``mode="area"``: ``n`` area-uniform samples (``trimesh.sample.sample_surface``:
    triangle by area, then uniform barycentric), drawn from ``rng``.
    """
    if n < 1:
        raise MeshingError(f"sample_surface: n must be ≥ 1, got {n}")
    if mesh.is_empty:
        raise MeshingError("sample_surface: the mesh is empty")
    if mode == "vertices":
        V = len(mesh.vertices)
        if n >= V:
            return mesh.vertices.copy()
        return mesh.vertices[np.sort(rng.choice(V, size=n, replace=False))]
    if mode == "area":
        import trimesh

        tm = trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.faces, process=False, validate=False)
        if not tm.area > 0:
            raise MeshingError("sample_surface: the mesh has zero area")
        pts, _ = trimesh.sample.sample_surface(tm, n, seed=rng)  # draws from ``rng`` itself
        return np.asarray(pts, dtype=np.float32)
    raise MeshingError(f"sample_surface: unknown mode {mode!r} (expected 'vertices' or 'area')")


def write_ply(path: str | os.PathLike[str], mesh: SurfaceMesh, *, comment: str = "") -> Path:
    """Write ``mesh`` as a binary little-endian PLY (trimesh's exporter: float32 x y z, uchar/int faces),
    atomically (:func:`virdo_est.files.atomic_write`).

    The coordinates are written as they are (normalised frame unless converted with
    :meth:`SurfaceMesh.to_metres`); ``comment`` (one line) goes into the header to say which frame.
    """
    import trimesh

    if "\n" in comment or "\r" in comment or not comment.isascii():
        raise MeshingError(f"write_ply: the comment must be one line of ASCII, got {comment!r}")
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, validate=False)
    data = trimesh.exchange.ply.export_ply(tm, encoding="binary", vertex_normal=False, include_attributes=False)
    if comment:  # trimesh's exporter takes no comment: one header line after the format line
        fmt = b"format binary_little_endian 1.0\n"
        data = data.replace(fmt, fmt + f"comment {comment}\n".encode("ascii"), 1)
    return atomic_write(path, data)


SHAPE_MAX_VERTICES = 600
"""Default vertex budget of the per-frame shape mesh (``ShapeConfig.max_vertices``)."""
SHAPE_MAX_EDGE_M = 0.03
"""Default longest edge of the per-frame shape mesh, metres (``ShapeConfig.max_edge_m``)."""


def shape_mesh(
    vertices: np.ndarray, faces: np.ndarray, max_vertices: int | None, *, max_edge: float
) -> tuple[np.ndarray, np.ndarray]:
    """The nominal mesh (V, 3) float32 / (F, 3) int32 for the estimator's per-frame shape: decimated by open3d's
    quadric decimation to about ``max_vertices`` vertices where it has more (a closed mesh has ~2 faces per
    vertex), then every edge longer than ``max_edge`` (normalised units) split by trimesh, so that it can bend
    everywhere; the input itself where that is not smaller (or ``max_vertices`` is None)."""
    if max_vertices is None or len(vertices) <= max_vertices or len(faces) == 0:
        return vertices, faces
    import open3d as o3d
    import trimesh

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices.astype(np.float64)), o3d.utility.Vector3iVector(faces)
    )
    small = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * int(max_vertices))
    small.remove_unreferenced_vertices()
    v = np.asarray(small.vertices, dtype=np.float64)
    f = np.asarray(small.triangles, dtype=np.int64)
    if len(v) < 4 or len(f) == 0:  # a degenerate result: keep the model's mesh
        return vertices, faces
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=float(max_edge))
    if len(v) >= len(vertices):  # no smaller than the model's own: keep that
        return vertices, faces
    return np.asarray(v, dtype=np.float32), np.asarray(f, dtype=np.int32)
