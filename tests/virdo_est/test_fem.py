"""FEM oracle tests: Euler–Bernoulli, mesh convergence, equilibrium, superposition, elastica, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from virdo_est.dataset.fem import ElasticModel, Load, _hyperelastic, lame
from virdo_est.dataset.mesh import MeshConfig
from virdo_est.dataset.tools import Box, Material, cantilever_strip
from virdo_est.errors import DatasetError

L, W, T = 0.12, 0.02, 0.003  # metres: a slender strip (L/T = 40)
TIP = Box((L - 1e-9, -1.0, -1.0), (L + 1.0, 1.0, 1.0))


def _strip(nu: float, size_m: float | None = None, E: float = 1.5e9) -> ElasticModel:
    mesh = MeshConfig() if size_m is None else MeshConfig(size_m=size_m)
    tool = cantilever_strip(length_m=L, width_m=W, thickness_m=T, material=Material("test", E, nu, 900.0), mesh=mesh)
    return ElasticModel(tool)


def _tip_deflection(model: ElasticModel, force_z: float) -> tuple[float, np.ndarray]:
    sol = model.solve(TIP, [0.0, 0.0, force_z])
    tip = model.tool.surface_vertices_m[:, 0] > L - 1e-9
    return float(sol.surface_displacement_m[tip, 2].mean()), sol.reaction_N


@pytest.fixture(scope="module")
def strip_nu0() -> ElasticModel:
    return _strip(0.0)


def test_cantilever_matches_euler_bernoulli_at_default_mesh(strip_nu0: ElasticModel) -> None:
    assert strip_nu0.tool.tet_mesh.size_m == pytest.approx(MeshConfig().size_m, rel=0.25)
    F = 0.5
    delta, reaction = _tip_deflection(strip_nu0, F)
    I = W * T**3 / 12
    expected = F * L**3 / (3 * 1.5e9 * I)
    assert abs(delta / expected - 1) < 0.03
    np.testing.assert_allclose(reaction, [0.0, 0.0, -F], atol=1e-6 * F)


def test_cantilever_nu04_converged_against_finer_mesh() -> None:
    coarse, _ = _tip_deflection(_strip(0.4), 0.5)
    fine, _ = _tip_deflection(_strip(0.4, size_m=0.002), 0.5)
    assert abs(coarse / fine - 1) < 0.02
    # and the clamped-root Poisson stiffening is physical: stiffer than the ν = 0 beam, softer than the plate
    I = W * T**3 / 12
    beam = 0.5 * L**3 / (3 * 1.5e9 * I)
    assert beam * (1 - 0.4**2) < fine < beam


def test_superposition_and_batch_are_linear(strip_nu0: ElasticModel) -> None:
    ids_a = strip_nu0.patch(TIP)
    ids_b = strip_nu0.patch(Box((0.06, -1.0, 0.0), (0.07, 1.0, 1.0)))
    fa, fb = np.array([0.1, 0.2, -0.3]), np.array([0.0, -0.1, 0.4])
    both = strip_nu0.solve_loads([Load(ids_a, fa), Load(ids_b, fb)])
    sa, sb = strip_nu0.solve_batch([Load(ids_a, fa), Load(ids_b, fb)])
    np.testing.assert_allclose(
        both.surface_displacement_m, sa.surface_displacement_m + sb.surface_displacement_m, atol=1e-12
    )
    R = strip_nu0.unit_responses(ids_a)
    np.testing.assert_allclose(np.einsum("c,csk->sk", fa, R), sa.surface_displacement_m, atol=1e-12)
    np.testing.assert_allclose(both.reaction_N, -(fa + fb), atol=1e-6 * np.linalg.norm(fa + fb))
    assert both.equilibrium_error < 1e-6


def test_reaction_moment_balances_the_load_moment(strip_nu0: ElasticModel) -> None:
    ids = strip_nu0.patch(TIP)
    F = np.array([0.0, 0.1, 0.5])
    sol = strip_nu0.solve_nodes(ids, F)
    q = strip_nu0.tool.surface_vertices_m[ids]
    load_moment = np.cross(q, F / len(ids)).sum(axis=0)
    np.testing.assert_allclose(sol.reaction_moment_origin_Nm, -load_moment, atol=1e-6)
    # about a point p: M_p = M_0 - p × R
    p = np.array([0.03, 0.0, 0.0])
    np.testing.assert_allclose(sol.reaction_moment_about(p), -np.cross(q - p, F / len(ids)).sum(axis=0), atol=1e-6)


def test_fixture_that_clamps_no_node_is_refused(strip_nu0: ElasticModel) -> None:
    with pytest.raises(DatasetError, match=r"fixture box .* clamps no node"):
        ElasticModel(strip_nu0.tool, fixture=Box((1.0, 1.0, 1.0), (2.0, 2.0, 2.0)))


def test_load_patch_that_touches_no_surface_node_is_refused(strip_nu0: ElasticModel) -> None:
    with pytest.raises(DatasetError, match=r"load patch .* touches no free surface node"):
        strip_nu0.solve(Box((0.5, 0.5, 0.5), (0.6, 0.6, 0.6)), [0.0, 0.0, 1.0])
    with pytest.raises(DatasetError, match="only clamped"):
        strip_nu0.solve(Box((-0.01, -1.0, -1.0), (0.0, 1.0, 1.0)), [0.0, 0.0, 1.0])
    with pytest.raises(DatasetError, match="3 finite newtons"):
        strip_nu0.solve(TIP, [0.0, np.nan, 1.0])


def test_hyperelastic_tangent_matches_finite_differences(strip_nu0: ElasticModel) -> None:
    rng = np.random.default_rng(0)
    lam, mu = lame(Material("soft", 1e6, 0.3, 1000.0))
    u = rng.normal(size=strip_nu0.n_dofs) * 1e-6
    du = rng.normal(size=strip_nu0.n_dofs) * 1e-10
    for model in ("svk", "neo-hookean"):
        _, K = _hyperelastic(strip_nu0.mesh, u, lam, mu, model, tangent=True)
        rp, _ = _hyperelastic(strip_nu0.mesh, u + du, lam, mu, model, tangent=False)
        rm, _ = _hyperelastic(strip_nu0.mesh, u - du, lam, mu, model, tangent=False)
        assert K is not None
        Kdu = K @ du
        assert np.linalg.norm((rp - rm) / 2 - Kdu) < 1e-6 * np.linalg.norm(Kdu)


def test_nonlinear_cantilever_matches_the_elastica() -> None:
    # elastica θ'' = -α cos θ at α = P L² / (E I) = 1: tip v/L = 0.3017, (L - x)/L = 0.0564 (solve_bvp)
    Ln, Wn, Tn, E = 0.1, 0.01, 0.002, 1e6
    tool = cantilever_strip(
        length_m=Ln,
        width_m=Wn,
        thickness_m=Tn,
        material=Material("soft", E, 0.0, 1000.0),
        mesh=MeshConfig(size_m=0.004),
    )
    model = ElasticModel(tool)
    P = E * Wn * Tn**3 / 12 / Ln**2
    ids = model.patch(Box((Ln - 1e-9, -1.0, -1.0), (Ln + 1.0, 1.0, 1.0)))
    sol = model.solve_nonlinear([Load(ids, np.array([0.0, 0.0, P]))], model="svk", steps=3)
    tip = tool.surface_vertices_m[:, 0] > Ln - 1e-9
    u = sol.surface_displacement_m[tip].mean(axis=0) / Ln
    assert u[2] == pytest.approx(0.3017, abs=0.003)
    assert -u[0] == pytest.approx(0.0564, abs=0.002)
    np.testing.assert_allclose(sol.reaction_N, [0.0, 0.0, -P], atol=1e-6 * P)
    linear = model.solve_nodes(ids, [0.0, 0.0, P]).surface_displacement_m[tip, 2].mean() / Ln
    assert linear == pytest.approx(1 / 3, rel=0.01)


def _quadratic_field(x: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """u(x) (N, 3) = A x + quadratic terms: exactly representable by P2 elements."""
    quad = np.stack([x[:, 0] ** 2, x[:, 1] ** 2, x[:, 2] ** 2, x[:, 0] * x[:, 1], x[:, 1] * x[:, 2]], axis=1)
    return x @ coef[:3] + quad @ coef[3:]


def test_stiffness_energy_matches_closed_form_and_scikit_fem() -> None:
    from skfem import Basis, ElementTetP2, ElementVector, MeshTet, asm
    from skfem.models.elasticity import linear_elasticity

    tool = cantilever_strip(
        length_m=0.03,
        width_m=0.01,
        thickness_m=0.004,
        material=Material("m", 1e9, 0.3, 1000.0),
        mesh=MeshConfig(size_m=0.004),
    )
    model = ElasticModel(tool)
    lam, mu = lame(tool.material)
    rng = np.random.default_rng(3)
    # constant strain: energy = V (λ tr(ε)² + 2μ ε:ε)
    A = rng.normal(size=(3, 3)) * 1e-3
    eps = (A + A.T) / 2
    u = (model.mesh.nodes @ A.T).ravel()
    volume = 0.03 * 0.01 * 0.004
    assert u @ (model.K @ u) == pytest.approx(
        volume * (lam * np.trace(eps) ** 2 + 2 * mu * np.sum(eps * eps)), rel=1e-9
    )
    # quadratic fields: same energy as scikit-fem's P2 assembly on the same tets
    mesh = MeshTet(tool.tet_mesh.nodes.T.copy(), tool.tet_mesh.tets.T.copy())
    basis = Basis(mesh, ElementVector(ElementTetP2()), intorder=2)
    K_ref = asm(linear_elasticity(lam, mu), basis)
    comp = np.empty(basis.N, dtype=int)
    comp[basis.nodal_dofs.T.ravel()] = np.tile([0, 1, 2], mesh.p.shape[1])
    comp[basis.edge_dofs.T.ravel()] = np.tile([0, 1, 2], basis.edge_dofs.shape[1])
    for _ in range(3):
        coef = rng.normal(size=(8, 3)) * 1e-2
        mine = _quadratic_field(model.mesh.nodes, coef).ravel()
        ref = _quadratic_field(basis.doflocs.T, coef)[np.arange(basis.N), comp]
        assert mine @ (model.K @ mine) == pytest.approx(ref @ (K_ref @ ref), rel=1e-9)
    # rigid motions carry no energy
    omega = rng.normal(size=3)
    rigid = (np.cross(omega, model.mesh.nodes) + rng.normal(size=3)).ravel()
    assert abs(rigid @ (model.K @ rigid)) < 1e-9 * (u @ (model.K @ u)) / np.sum(A * A) * np.sum(omega * omega)


def test_neo_hookean_without_bulk_stiffness_is_refused(strip_nu0: ElasticModel) -> None:
    ids = strip_nu0.patch(TIP)
    with pytest.raises(DatasetError, match="neo-Hookean model needs nu > 0"):
        strip_nu0.solve_nonlinear([Load(ids, np.array([0.0, 0.0, 0.1]))], model="neo-hookean")
    with pytest.raises(DatasetError, match="unknown nonlinear model"):
        strip_nu0.solve_nonlinear([Load(ids, np.array([0.0, 0.0, 0.1]))], model="mooney")  # type: ignore[arg-type]
