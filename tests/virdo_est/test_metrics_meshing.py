"""Tests of the SDF grid, narrow-band evaluation, marching cubes and surface sampling (virdo_est.meshing)."""

from __future__ import annotations

import numpy as np
import pytest

from virdo_est import meshing
from virdo_est.errors import VirdoError

SEMI = np.array([0.6, 0.35, 0.2])
CENTER = np.array([0.1, -0.2, 0.3])


def ellipsoid_sdf(p: np.ndarray) -> np.ndarray:
    """An approximate SDF of an off-centre, axis-aligned ellipsoid (exact sign, first-order magnitude)."""
    q = (p - CENTER) / SEMI
    k0 = np.linalg.norm(q, axis=1)
    k1 = np.linalg.norm(q / SEMI, axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def thin_plate_sdf(p: np.ndarray) -> np.ndarray:
    """A box 1.2 × 0.8 × 0.012 (thinner than a coarse cell at 32 cells), tilted about x, as a blade."""
    c, s = np.cos(0.3), np.sin(0.3)
    y = c * p[:, 1] + s * p[:, 2]
    z = -s * p[:, 1] + c * p[:, 2]
    q = np.abs(np.stack([p[:, 0] - 0.05, y, z], axis=1)) - np.array([0.6, 0.4, 0.006])
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def test_grid_is_a_proper_meshgrid():
    seen: list[np.ndarray] = []

    def record(p: np.ndarray) -> np.ndarray:
        seen.append(p.copy())
        return p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2]

    grid = meshing.evaluate_sdf_grid(record, resolution=9, narrow_band=False, chunk_points=100)
    ax = meshing.grid_axis(9)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    np.testing.assert_allclose(grid.values, X + 10 * Y + 100 * Z, atol=1e-4)
    assert grid.n_evaluated == 9**3
    assert max(len(p) for p in seen) <= 100
    assert all(p.dtype == np.float32 for p in seen)
    assert grid.spacing == pytest.approx(0.25)


@pytest.mark.parametrize("sdf", [ellipsoid_sdf, thin_plate_sdf])
@pytest.mark.parametrize("resolution", [97, 128])
def test_narrow_band_gives_the_same_mesh_as_the_full_grid(sdf, resolution):
    full = meshing.evaluate_sdf_grid(sdf, resolution=resolution, narrow_band=False)
    band = meshing.evaluate_sdf_grid(sdf, resolution=resolution, coarse_cells=16)
    assert band.values.shape == (resolution,) * 3
    assert band.n_evaluated < 0.5 * full.n_evaluated
    m_full = meshing.marching_cubes(full)
    m_band = meshing.marching_cubes(band)
    assert not m_full.is_empty
    np.testing.assert_array_equal(m_full.faces, m_band.faces)
    np.testing.assert_allclose(m_full.vertices, m_band.vertices, atol=1e-6)
    # the signs agree everywhere, the values wherever they were evaluated exactly near the surface
    assert np.array_equal(full.values < 0, band.values < 0)


def test_a_wider_band_covers_a_steeper_sdf():
    # A field 10x steeper than a distance field needs band_margin > 5 (Lipschitz < 2 · margin).
    steep = lambda p: 10.0 * thin_plate_sdf(p)  # noqa: E731
    full = meshing.marching_cubes(meshing.evaluate_sdf_grid(steep, resolution=65, narrow_band=False))
    assert not full.is_empty
    loose_grid = meshing.evaluate_sdf_grid(steep, resolution=65, band_margin=10.0, coarse_cells=8)
    loose = meshing.marching_cubes(loose_grid)
    np.testing.assert_array_equal(full.faces, loose.faces)


@pytest.mark.parametrize("method", ["skimage", "open3d"])
def test_marching_cubes_frame_orientation_and_volume(method):
    mesh, grid = meshing.reconstruct(ellipsoid_sdf, resolution=96, method=method)
    v = mesh.vertices
    assert v.dtype == np.float32
    assert mesh.faces.dtype == np.int32
    np.testing.assert_allclose(v.min(axis=0), CENTER - SEMI, atol=1.5 * grid.spacing)
    np.testing.assert_allclose(v.max(axis=0), CENTER + SEMI, atol=1.5 * grid.spacing)
    true_volume = 4.0 / 3.0 * np.pi * SEMI.prod()
    assert mesh.signed_volume() == pytest.approx(true_volume, rel=0.01)  # positive: wound outward
    # outward winding: each face normal points away from the centre
    a, b, c = (v[mesh.faces[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    assert ((normals * ((a + b + c) / 3 - CENTER)).sum(axis=1) > 0).mean() > 0.99


def test_the_two_marching_cubes_agree():
    grid = meshing.evaluate_sdf_grid(ellipsoid_sdf, resolution=64)
    a = meshing.marching_cubes(grid, method="skimage")
    b = meshing.marching_cubes(grid, method="open3d")
    assert abs(len(a.vertices) - len(b.vertices)) <= 0.01 * len(a.vertices)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(a.vertices).query(b.vertices)
    assert d.max() < 1e-4


def test_no_surface_gives_an_empty_mesh():
    grid = meshing.evaluate_sdf_grid(lambda p: np.full(len(p), 0.5), resolution=16)
    assert meshing.marching_cubes(grid).is_empty
    with pytest.raises(meshing.MeshingError, match="empty"):
        meshing.sample_surface(meshing.marching_cubes(grid), 10, rng=np.random.default_rng(0))


def test_sample_surface_modes():
    rng = np.random.default_rng(0)
    mesh, _ = meshing.reconstruct(ellipsoid_sdf, resolution=64)
    verts = meshing.sample_surface(mesh, 500, rng=rng, mode="vertices")
    assert verts.shape == (500, 3)
    assert len(np.unique(verts, axis=0)) == 500
    all_v = meshing.sample_surface(mesh, 10**7, rng=rng, mode="vertices")
    assert len(all_v) == len(mesh.vertices)
    area = meshing.sample_surface(mesh, 4000, rng=rng, mode="area")
    assert area.shape == (4000, 3)
    # area samples lie on the surface: |sdf| within the grid's discretisation error
    assert np.abs(ellipsoid_sdf(area.astype(np.float64))).max() < 0.01
    # area-uniform: the fraction of samples with z above the centre matches the mesh area fraction there
    up = (mesh.vertices[mesh.faces].mean(axis=1)[:, 2]) > CENTER[2]
    frac_area = mesh.triangle_areas()[up].sum() / mesh.triangle_areas().sum()
    assert (area[:, 2] > CENTER[2]).mean() == pytest.approx(frac_area, abs=0.03)


def test_torch_sdf_wrapper_runs_without_grad():
    import torch

    w = torch.ones(3, requires_grad=True)

    def fn(p: torch.Tensor) -> torch.Tensor:
        assert not torch.is_grad_enabled()
        return (p * w).sum(dim=1)

    sdf = meshing.torch_sdf(fn)
    out = sdf(np.ones((4, 3), np.float32))
    np.testing.assert_allclose(out, 3.0)


def test_write_ply_roundtrip(tmp_path):
    import trimesh

    mesh, _ = meshing.reconstruct(ellipsoid_sdf, resolution=32)
    path = meshing.write_ply(tmp_path / "sub" / "m.ply", mesh, comment="frame normalised")
    back = trimesh.load(path, process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temp file left behind
    # the writer is trimesh's: read it back with another library too, and find the comment in the header
    import open3d as o3d

    o3 = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_allclose(np.asarray(o3.vertices), mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(o3.triangles), mesh.faces)
    header = path.read_bytes().split(b"end_header\n", 1)[0].decode("ascii").splitlines()
    assert header[:3] == ["ply", "format binary_little_endian 1.0", "comment frame normalised"]
    with pytest.raises(meshing.MeshingError, match="one line"):
        meshing.write_ply(tmp_path / "bad.ply", mesh, comment="two\nlines")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"resolution": 4}, "resolution"),
        ({"resolution": 16, "lo": 1.0, "hi": -1.0}, "lo < hi"),
        ({"resolution": 16, "band_margin": 0.0}, "band_margin"),
    ],
)
def test_bad_grid_config(kwargs, match):
    with pytest.raises(VirdoError, match=match):
        meshing.evaluate_sdf_grid(ellipsoid_sdf, **kwargs)


def test_bad_sdf_output():
    with pytest.raises(meshing.MeshingError, match="shape"):
        meshing.evaluate_sdf_grid(lambda p: np.zeros((len(p), 2)), resolution=16)
    with pytest.raises(meshing.MeshingError, match="NaN"):
        meshing.evaluate_sdf_grid(lambda p: np.full(len(p), np.nan), resolution=16)
