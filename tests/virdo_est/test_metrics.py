"""Oracle tests of the Table I metrics (virdo_est.metrics).

The sphere oracle: for a sphere of radius r and a copy shifted by d < r, a point r·n of the first sphere is
at distance | ‖r·n − d·e‖ − r | from the second. With t = n·e uniform on [−1, 1] (area-uniform points),

    E[(√(r² + d² − 2rdt) − r)²] = r² + d² − 2r·E[√(r² + d² − 2rdt)] + r²,
    E[√(r² + d² − 2rdt)] = ((r + d)³ − (r − d)³) / (6rd) = r + d²/(3r),

so the one-sided mean squared distance is d²/3, the same the other way round by symmetry, and the paper's
bidirectional Chamfer distance is 2d²/3. Finite samples add a small density bias, measured at d = 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from virdo_est import meshing, metrics
from virdo_est.errors import VirdoError

R_SPHERE = 0.5


def sphere_points(n: int, rng: np.random.Generator, *, center: tuple[float, float, float] = (0.0, 0.0, 0.0)):
    g = rng.normal(size=(n, 3))
    return R_SPHERE * g / np.linalg.norm(g, axis=1, keepdims=True) + np.asarray(center)


def sphere_sdf(center: np.ndarray):
    def sdf(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - center, axis=1) - R_SPHERE

    return sdf


def test_nearest_sq_dists_matches_brute_force():
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, size=(300, 3))
    b = rng.uniform(-1, 1, size=(170, 3))
    brute = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min(axis=1)
    np.testing.assert_allclose(metrics.nearest_sq_dists(a, b), brute, rtol=1e-12, atol=1e-15)
    cd = metrics.chamfer_distance(a, b)
    brute_b = ((b[:, None, :] - a[None, :, :]) ** 2).sum(-1).min(axis=1)
    assert cd == pytest.approx(brute.mean() + brute_b.mean(), rel=1e-12)
    assert metrics.chamfer_distance(b, a) == pytest.approx(cd, rel=1e-12)
    assert metrics.chamfer_one_sided(a, b) == pytest.approx(brute.mean(), rel=1e-12)


def test_chamfer_of_point_clouds_on_shifted_spheres_matches_closed_form():
    rng = np.random.default_rng(2)
    gt = sphere_points(20_000, rng)
    same = sphere_points(20_000, rng)
    bias2 = metrics.chamfer_distance(same, gt)
    bias1 = metrics.chamfer_one_sided(gt, same)
    assert bias2 < 2e-4
    for d in (0.05, 0.15, 0.3):
        rec = sphere_points(20_000, rng, center=(0.0, d, 0.0))
        assert metrics.chamfer_distance(rec, gt) - bias2 == pytest.approx(2 * d * d / 3, rel=0.03)
        assert metrics.chamfer_one_sided(gt, rec) - bias1 == pytest.approx(d * d / 3, rel=0.03)


@pytest.mark.parametrize("mode", ["vertices", "area"])
def test_chamfer_of_analytic_sdf_reconstruction_on_sphere(mode: str):
    """The whole evaluation path: analytic SDF → narrow-band grid → marching cubes → surface samples → CD."""
    rng = np.random.default_rng(3)
    gt = sphere_points(20_000, rng)
    values2, values1 = {}, {}
    for d in (0.0, 0.05, 0.1, 0.2):
        mesh, _ = meshing.reconstruct(sphere_sdf(np.array([0.0, 0.0, d])), resolution=128)
        rec = meshing.sample_surface(mesh, 20_000, rng=rng, mode=mode)  # type: ignore[arg-type]
        values2[d] = metrics.chamfer_distance(rec, gt)
        values1[d] = metrics.chamfer_one_sided(gt, rec)
    assert values2[0.0] < 2e-4  # ~0: only the sampling density of 20k points
    assert values1[0.0] < 1e-4
    for d in (0.05, 0.1, 0.2):
        assert values2[d] - values2[0.0] == pytest.approx(2 * d * d / 3, rel=0.03)
        assert values1[d] - values1[0.0] == pytest.approx(d * d / 3, rel=0.03)


def test_one_sided_ignores_extra_reconstruction_but_bidirectional_does_not():
    rng = np.random.default_rng(4)
    gt = sphere_points(5000, rng)
    rec = sphere_points(5000, rng)
    junk = rng.uniform(0.9, 1.0, size=(500, 3))  # a spurious blob far from the surface
    both = np.vstack([rec, junk])
    assert metrics.chamfer_one_sided(gt, both) == pytest.approx(metrics.chamfer_one_sided(gt, rec), rel=1e-9)
    assert metrics.chamfer_distance(both, gt) > metrics.chamfer_distance(rec, gt) + 0.01


def test_l1_sdf_on_and_off_surface():
    rng = np.random.default_rng(5)
    true = rng.uniform(-0.5, 0.5, size=1000)
    on = rng.random(1000) < 0.3
    true[on] = 0.0
    err = rng.uniform(-0.1, 0.1, size=1000)
    res = metrics.l1_sdf(true + err, true, on)
    assert res.surface == pytest.approx(np.abs(err[on]).mean())
    assert res.off == pytest.approx(np.abs(err[~on]).mean())
    exact = metrics.l1_sdf(true, true, on)
    assert exact.surface == 0.0
    assert exact.off == 0.0
    assert math.isnan(metrics.l1_sdf(true, true, np.zeros(1000, bool)).surface)


def test_shape_metrics_scales_to_metres():
    rng = np.random.default_rng(6)
    gt = sphere_points(3000, rng)
    rec = sphere_points(3000, rng, center=(0.1, 0.0, 0.0))
    sdf_true = np.zeros(100)
    on = np.zeros(100, bool)
    on[:40] = True
    sdf_pred = sdf_true + 0.02
    sdf_pred[40:] -= 0.05
    scale = 0.17
    m = metrics.shape_metrics(rec, gt, sdf_pred, sdf_true, on, scale_m=scale, correspondence_norm=0.01)
    assert m.cd == pytest.approx(metrics.chamfer_distance(rec, gt))
    assert m.cd_one_sided == pytest.approx(metrics.chamfer_one_sided(gt, rec))
    assert m.cd_m2 == pytest.approx(m.cd * scale**2)
    assert m.l1_surface == pytest.approx(0.02)
    assert m.l1_off == pytest.approx(0.03)
    assert m.l1_surface_m == pytest.approx(0.02 * scale)
    assert m.l1_off_m == pytest.approx(0.03 * scale)
    assert m.correspondence_err_m == pytest.approx(0.01 * scale)
    d = m.to_dict()
    assert list(d) == [
        "cd",
        "cd_one_sided",
        "cd_m2",
        "l1_surface",
        "l1_off",
        "l1_surface_m",
        "l1_off_m",
        "correspondence_err_m",
    ]
    assert "correspondence_err_m" not in metrics.shape_metrics(rec, gt, sdf_pred, sdf_true, on, scale_m=scale).to_dict()
    none = metrics.shape_metrics(None, gt, sdf_pred, sdf_true, on, scale_m=scale)
    assert none.cd is None
    assert none.cd_m2 is None


def test_mean_metrics_skips_missing_values():
    a = metrics.ShapeMetrics(1.0, 0.5, 2.0, 0.1, 0.2, 0.01, 0.02, None)
    b = metrics.ShapeMetrics(None, None, None, 0.3, 0.4, 0.03, 0.04, None)
    c = metrics.ShapeMetrics(3.0, 1.5, 6.0, 0.2, 0.3, 0.02, 0.03, None)
    m = metrics.mean_metrics([a, b, c])
    assert m.cd == pytest.approx(2.0)
    assert m.l1_surface == pytest.approx(0.2)
    assert m.correspondence_err_m is None
    assert metrics.metrics_from_dict(m.to_dict()) == m


def test_correspondence_error():
    rng = np.random.default_rng(7)
    p = rng.normal(size=(50, 3))
    shift = rng.normal(size=(50, 3))
    shift = 0.02 * shift / np.linalg.norm(shift, axis=1, keepdims=True)
    assert metrics.correspondence_error(p + shift, p) == pytest.approx(0.02)
    with pytest.raises(metrics.MetricsError, match="differ in shape"):
        metrics.correspondence_error(p, p[:10])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: metrics.chamfer_distance(np.zeros((3, 2)), np.zeros((3, 3))), r"\(N, 3\)"),
        (lambda: metrics.chamfer_distance(np.zeros((0, 3)), np.zeros((3, 3))), "empty"),
        (lambda: metrics.chamfer_one_sided(np.full((2, 3), np.nan), np.zeros((3, 3))), "NaN"),
        (lambda: metrics.l1_sdf(np.zeros(3), np.zeros(4), np.zeros(3, bool)), "same length"),
        (lambda: metrics.l1_sdf(np.zeros(3), np.zeros(3), np.zeros(3)), "bool"),
        (lambda: metrics.mean_metrics([]), "no shapes"),
        (
            lambda: metrics.shape_metrics(
                np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(2), np.zeros(2), np.zeros(2, bool), scale_m=-1.0
            ),
            "scale_m",
        ),
    ],
)
def test_bad_input_raises_a_domain_error(call, match):
    with pytest.raises(VirdoError, match=match):
        call()
