"""Static elasticity of a clamped tool with quadratic (P2) tetrahedra: factorise once, solve many loads.

Public API (everything in metres, newtons, the tool's object frame)::

    from virdo_est.dataset import build_tool, ElasticModel, Box
    tool = build_tool("spatula")                 # gmsh tet mesh, surface mesh, material, default fixture
    solver = ElasticModel(tool)                  # P2 stiffness assembled and factorised ONCE (a few s at 3 mm)
    sol = solver.solve(Box((0.23, -0.01, -0.01), (0.25, 0.01, 0.0)), np.array([0.0, 0.0, 2.0]))
    sol.surface_displacement_m                   # (S, 3) displacement of tool.surface_vertices_m
    sol.deformed_surface_m                       # (S, 3) = tool.surface_vertices_m + the above
    sol.reaction_N                               # (3,) force of the fixture on the tool (= -load, checked)
    sol.reaction_moment_about(p)                 # (3,) moment of the fixture on the tool about p, N·m

* ``solve(load_box, force_N)``: the surface nodes inside ``load_box`` that are not clamped share ``force_N``
  (total, newtons) equally, as nodal (MATLAB "Vertex") loads. ``solve_nodes(surface_ids, force_N)`` does the
  same for explicit indices into ``tool.surface_vertices_m``; ``solve_loads([...])`` superposes several
  patches; ``solve_batch(...)`` solves many load cases in one back-substitution. Every further load case is
  a back-substitution (tens of ms at 3 mm), and the linear model is exactly linear: the response to
  ``a·F1 + b·F2`` is ``a·u1 + b·u2`` (``unit_responses`` gives the three unit-force responses of a patch).
* Every solve computes the fixture reaction from ``K u − f`` on the clamped DOFs and checks
  ``|reaction + load| <= 1e-6 |load|`` (a near-singular K shows up there, not as an exception); a violation
  raises :class:`~virdo_est.errors.DatasetError`.
* ``solve_nonlinear([Load(surface_ids, force_N), ...], model="neo-hookean" | "svk", steps=5)``:
  total-Lagrangian Newton with load steps for a St Venant–Kirchhoff or compressible neo-Hookean material,
  for soft tools or large rotations (slow: one factorisation per Newton iteration; the neo-Hookean model
  needs ν > 0).
* Indices: ``tool.surface_node_ids`` (S,) maps surface nodes to FEM vertices (``tool.tet_mesh.nodes``);
  ``tool.surface_faces`` (F, 3) triangulates ``tool.surface_vertices_m`` (outward), so
  ``(sol.deformed_surface_m, tool.surface_faces)`` is the deformed surface mesh; ``sol.loaded_surface_ids``
  are the surface nodes that carried the load; ``sol.displacement_m`` (Nv, 3) covers every FEM vertex.
* ``solver.mass_kg``, ``solver.center_of_mass_m`` (3,) and ``solver.volume_m3`` give the tool's weight for
  an F/T model (the static solve itself ignores gravity); ``solver.timings_s`` the set-up costs.

A fixture (a :class:`~virdo_est.dataset.tools.Box`) clamps every FEM node inside it (vertex and edge nodes,
all three components). A fixture that clamps no node, or a load patch that holds no free surface node, raises
:class:`~virdo_est.errors.DatasetError` naming the box.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from virdo_est.dataset.tools import Box, Material, Tool
from virdo_est.errors import DatasetError

EQUILIBRIUM_RTOL = 1e-6
"""Relative tolerance of the reaction–load balance checked on every solve."""
REFINE_RTOL = 1e-7
"""A back-substitution whose relative residual exceeds this gets one step of iterative refinement."""

_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
_QA, _QB = 0.5854101966249685, 0.1381966011250105
_QUAD_L = np.array([[_QA, _QB, _QB, _QB], [_QB, _QA, _QB, _QB], [_QB, _QB, _QA, _QB], [_QB, _QB, _QB, _QA]])
"""Barycentric coordinates of the 4-point, degree-2 exact tetrahedron rule (weights vol/4)."""


def lame(material: Material) -> tuple[float, float]:
    """Lamé parameters (λ, μ) in pascals."""
    E, nu = material.E_Pa, material.nu
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


@dataclass(frozen=True)
class P2Mesh:
    """Quadratic tetrahedra built on a linear tet mesh.

    ``nodes`` (N2, 3) metres: the Nv linear vertices first (same order as the tet mesh), then one node per
    edge midpoint; ``elements`` (M, 10) int64: 4 vertices then edges 01, 02, 03, 12, 13, 23;
    ``grads`` (M, 4, 10, 3) shape-function gradients (1/m) at the quadrature points; ``weights`` (M, 4) m³.
    """

    nodes: NDArray[np.float64]
    elements: NDArray[np.int64]
    n_vertices: int
    grads: NDArray[np.float64]
    weights: NDArray[np.float64]


def p2_mesh(nodes: NDArray[np.float64], tets: NDArray[np.int64]) -> P2Mesh:
    """Add edge-midpoint nodes to a positively oriented linear tet mesh and precompute P2 gradients."""
    nv = nodes.shape[0]
    edges = np.sort(tets[:, _EDGES].reshape(-1, 2), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    mids = 0.5 * (nodes[uniq[:, 0]] + nodes[uniq[:, 1]])
    elements = np.concatenate([tets, nv + inv.reshape(-1, 6)], axis=1)
    p = nodes[tets]  # (M, 4, 3)
    J = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # columns = edges
    det = np.linalg.det(J)
    if np.any(det <= 0):
        raise DatasetError(f"{int(np.sum(det <= 0))} tetrahedra have zero or negative volume")
    Jinv = np.linalg.inv(J)  # rows = grad of barycentrics 1..3
    gL = np.concatenate([-Jinv.sum(axis=1, keepdims=True), Jinv], axis=1)  # (M, 4, 3)
    G = np.empty((tets.shape[0], 4, 10, 3))
    for q in range(4):
        L = _QUAD_L[q]
        G[:, q, :4] = (4 * L[:, None] - 1)[None] * gL
        for k, (i, j) in enumerate(_EDGES):
            G[:, q, 4 + k] = 4 * (L[i] * gL[:, j] + L[j] * gL[:, i])
    w = np.repeat((det / 6.0 / 4.0)[:, None], 4, axis=1)
    return P2Mesh(np.concatenate([nodes, mids]), elements, nv, G, w)


def _element_stiffness(mesh: P2Mesh, lam: float, mu: float) -> NDArray[np.float64]:
    """Linear-elastic element matrices (M, 30, 30), local DOF = 3·node + component.

    K_(ia)(jb) = Σ_q w_q [λ ∂_a N_i ∂_b N_j + μ (δ_ab ∇N_i·∇N_j + ∂_b N_i ∂_a N_j)], computed as one batched
    matrix product A = Gᵀ W G (the (ia)(jb) table) and its transposes.
    """
    G, w = mesh.grads, mesh.weights
    m = G.shape[0]
    Gw = (G * np.sqrt(w)[:, :, None, None]).transpose(0, 2, 3, 1).reshape(m, 30, 4)  # rows (i, a), cols q
    A = np.matmul(Gw, Gw.transpose(0, 2, 1)).reshape(m, 10, 3, 10, 3)  # Σ_q w ∂_a N_i ∂_b N_j
    GG = np.einsum("eiaja->eij", A)  # ∇N_i·∇N_j
    Ke = lam * A + mu * A.transpose(0, 1, 4, 3, 2)
    Ke += mu * GG[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]
    return Ke.reshape(m, 30, 30)


def _element_dofs(mesh: P2Mesh) -> NDArray[np.int64]:
    return (3 * mesh.elements[:, :, None] + np.arange(3)[None, None, :]).reshape(-1, 30)


def _assemble(mesh: P2Mesh, Ke: NDArray[np.float64]) -> sp.csr_matrix:
    """Sum element matrices (M, 30, 30) into the global CSR stiffness, block-wise (3×3 per node pair)."""
    n_nodes = mesh.nodes.shape[0]
    el = mesh.elements
    rows = np.repeat(el, 10, axis=1).ravel()  # node pairs (i, j) of every element, i-major
    cols = np.tile(el, (1, 10)).ravel()
    keys, inverse = np.unique(rows * n_nodes + cols, return_inverse=True)
    blocks = Ke.reshape(-1, 10, 3, 10, 3).transpose(0, 1, 3, 2, 4).reshape(-1, 9)
    summed = np.empty((keys.size, 9))
    for k in range(9):
        summed[:, k] = np.bincount(inverse.ravel(), weights=blocks[:, k], minlength=keys.size)
    brow = keys // n_nodes
    indptr = np.searchsorted(brow, np.arange(n_nodes + 1))
    K = sp.bsr_matrix((summed.reshape(-1, 3, 3), keys % n_nodes, indptr), shape=(3 * n_nodes, 3 * n_nodes))
    return K.tocsr()


def _factorise(A: sp.spmatrix) -> spla.SuperLU:
    return spla.splu(
        sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )


@dataclass(frozen=True)
class Load:
    """One contact patch: indices into the tool's surface nodes sharing a total force ``force_N`` (3,) N."""

    surface_ids: NDArray[np.int64]
    force_N: NDArray[np.float64]  # noqa: N815 (unit suffix, docs/interfaces.md)


@dataclass(frozen=True)
class Solution:
    """The static response to one load case (metres, newtons, object frame).

    ``displacement_m`` (Nv, 3): every linear tet-mesh node (``tool.tet_mesh.nodes`` order);
    ``p2_displacement_m`` (N2, 3): every P2 node (vertices then edge midpoints);
    ``surface_displacement_m`` (S, 3) and ``deformed_surface_m`` (S, 3): the surface nodes
    (``tool.surface_vertices_m`` order); ``load_N`` (3,) total applied load; ``reaction_N`` (3,) force of the
    fixture on the tool; ``reaction_moment_origin_Nm`` (3,) its moment about the object-frame origin;
    ``loaded_surface_ids`` (Q,) the loaded surface nodes; ``max_deflection_m`` max |u| over the surface;
    ``equilibrium_error`` |reaction + load| / |load|; ``solve_time_s`` wall time of the solve.
    """

    displacement_m: NDArray[np.float64]
    p2_displacement_m: NDArray[np.float64]
    surface_displacement_m: NDArray[np.float64]
    deformed_surface_m: NDArray[np.float64]
    load_N: NDArray[np.float64]  # noqa: N815 (unit suffix, docs/interfaces.md)
    reaction_N: NDArray[np.float64]  # noqa: N815 (unit suffix, docs/interfaces.md)
    reaction_moment_origin_Nm: NDArray[np.float64]  # noqa: N815 (unit suffix, docs/interfaces.md)
    loaded_surface_ids: NDArray[np.int64]
    max_deflection_m: float
    equilibrium_error: float
    solve_time_s: float
    info: dict[str, float] = field(default_factory=dict)

    def reaction_moment_about(self, point_m: NDArray[np.float64] | Sequence[float]) -> NDArray[np.float64]:
        """Moment (3,) N·m of the fixture's force on the tool about ``point_m`` (3,) metres, object frame."""
        p = np.asarray(point_m, dtype=np.float64)
        return self.reaction_moment_origin_Nm - np.cross(p, self.reaction_N)


NonlinearModel = Literal["neo-hookean", "svk"]


class ElasticModel:
    """A tool clamped by its fixture: P2 linear elasticity, factorised once (see the module docstring).

    ``tool``: a :class:`~virdo_est.dataset.tools.Tool`; ``fixture`` overrides ``tool.fixture``;
    ``material`` overrides ``tool.material``.
    """

    def __init__(self, tool: Tool, *, fixture: Box | None = None, material: Material | None = None) -> None:
        t0 = time.perf_counter()
        self.tool = tool
        self.fixture = fixture or tool.fixture
        self.material = material or tool.material
        self.mesh = p2_mesh(tool.tet_mesh.nodes, tool.tet_mesh.tets)
        n_nodes = self.mesh.nodes.shape[0]
        self.n_dofs = 3 * n_nodes
        clamped = self.fixture.contains(self.mesh.nodes)
        if not clamped.any():
            raise DatasetError(
                f"fixture box {self.fixture.to_list()} clamps no node of {tool.name!r} "
                f"(the tool spans {tool.tet_mesh.nodes.min(0).round(4).tolist()} .. "
                f"{tool.tet_mesh.nodes.max(0).round(4).tolist()} m)"
            )
        if clamped.all():
            raise DatasetError(f"fixture box {self.fixture.to_list()} clamps every node of {tool.name!r}")
        self.clamped_nodes = np.nonzero(clamped)[0]
        fixed = np.zeros(self.n_dofs, dtype=bool)
        fixed[(3 * self.clamped_nodes[:, None] + np.arange(3)).ravel()] = True
        self.fixed_dofs = np.nonzero(fixed)[0]
        self.free_dofs = np.nonzero(~fixed)[0]
        self._fixed_mask = fixed
        surface_ids = tool.surface_node_ids
        self._surface_free = ~clamped[surface_ids]
        lam, mu = lame(self.material)
        t1 = time.perf_counter()
        self.K = _assemble(self.mesh, _element_stiffness(self.mesh, lam, mu))
        self._Kff = self.K[self.free_dofs][:, self.free_dofs].tocsc()
        self._Kcf = self.K[self.fixed_dofs].tocsr()
        t2 = time.perf_counter()
        self._lu = _factorise(self._Kff)
        t3 = time.perf_counter()
        vol = self.mesh.weights.sum(axis=1)
        centroids = tool.tet_mesh.nodes[tool.tet_mesh.tets].mean(axis=1)
        self.volume_m3 = float(vol.sum())
        self.mass_kg = self.volume_m3 * self.material.density_kg_m3
        self.center_of_mass_m = (centroids * vol[:, None]).sum(axis=0) / self.volume_m3
        self.timings_s = {"setup": t1 - t0, "assemble": t2 - t1, "factorise": t3 - t2}

    # --- loads -------------------------------------------------------------------------------------

    def patch(self, load_box: Box) -> NDArray[np.int64]:
        """Indices (Q,) into the surface nodes of the free surface nodes inside ``load_box``."""
        inside = load_box.contains(self.tool.surface_vertices_m)
        ids = np.nonzero(inside & self._surface_free)[0]
        if ids.size == 0:
            why = "only clamped ones" if inside.any() else "none"
            raise DatasetError(
                f"load patch {load_box.to_list()} touches no free surface node of {self.tool.name!r} ({why} inside)"
            )
        return ids

    def _check_ids(self, surface_ids: NDArray[np.int64]) -> NDArray[np.int64]:
        ids = np.unique(np.asarray(surface_ids, dtype=np.int64).ravel())
        n = self.tool.surface_node_ids.size
        if ids.size == 0:
            raise DatasetError("a load patch holds no surface node")
        if ids.min() < 0 or ids.max() >= n:
            raise DatasetError(f"surface node index out of range 0..{n - 1}")
        ids = ids[self._surface_free[ids]]
        if ids.size == 0:
            raise DatasetError(f"the load patch on {self.tool.name!r} holds only clamped surface nodes")
        return ids

    def load_vector(self, loads: Sequence[Load]) -> NDArray[np.float64]:
        """Global force vector (n_dofs,) N: each patch's force shared equally by its nodes."""
        f = np.zeros(self.n_dofs)
        for load in loads:
            force = np.asarray(load.force_N, dtype=np.float64)
            if force.shape != (3,) or not np.all(np.isfinite(force)):
                raise DatasetError(f"a load force must be 3 finite newtons, got {load.force_N!r}")
            ids = self._check_ids(load.surface_ids)
            nodes = self.tool.surface_node_ids[ids]
            for c in range(3):
                np.add.at(f, 3 * nodes + c, force[c] / ids.size)
        return f

    # --- linear solves -----------------------------------------------------------------------------

    def _solve_free(self, f_free: NDArray[np.float64]) -> NDArray[np.float64]:
        u = self._lu.solve(f_free)
        r = f_free - self._Kff @ u
        scale = np.linalg.norm(f_free, axis=0)
        if np.any(np.linalg.norm(r, axis=0) > REFINE_RTOL * np.maximum(scale, 1e-300)):
            u = u + self._lu.solve(r)  # one step of iterative refinement
        return np.asarray(u)

    def _solution(
        self,
        u_full: NDArray[np.float64],
        f: NDArray[np.float64],
        loaded: NDArray[np.int64],
        t0: float,
        *,
        info: dict[str, float] | None = None,
        r_full: NDArray[np.float64] | None = None,
    ) -> Solution:
        r_fixed = self._Kcf @ u_full - f[self.fixed_dofs] if r_full is None else r_full[self.fixed_dofs]
        comps = self.fixed_dofs % 3
        reaction = np.array([r_fixed[comps == c].sum() for c in range(3)])
        pos = self.mesh.nodes[self.fixed_dofs // 3]
        rvec = np.zeros((self.fixed_dofs.size, 3))
        rvec[np.arange(self.fixed_dofs.size), comps] = r_fixed
        moment = np.cross(pos, rvec).sum(axis=0)
        load = f.reshape(-1, 3).sum(axis=0)
        err = float(np.linalg.norm(reaction + load) / max(float(np.linalg.norm(load)), 1e-300))
        if np.linalg.norm(load) > 0 and err > EQUILIBRIUM_RTOL:
            raise DatasetError(
                f"equilibrium check failed on {self.tool.name!r}: reaction {reaction.round(6).tolist()} N "
                f"vs load {load.round(6).tolist()} N (relative error {err:.2e}); "
                "the stiffness matrix is near-singular"
            )
        U = u_full.reshape(-1, 3)
        surf = U[self.tool.surface_node_ids]
        return Solution(
            displacement_m=U[: self.mesh.n_vertices].copy(),
            p2_displacement_m=U,
            surface_displacement_m=surf,
            deformed_surface_m=self.tool.surface_vertices_m + surf,
            load_N=load,
            reaction_N=reaction,
            reaction_moment_origin_Nm=moment,
            loaded_surface_ids=loaded,
            max_deflection_m=float(np.linalg.norm(surf, axis=1).max()),
            equilibrium_error=err,
            solve_time_s=time.perf_counter() - t0,
            info=dict(info or {}),
        )

    def solve_loads(self, loads: Sequence[Load]) -> Solution:
        """Superpose several patches (linear model); returns one :class:`Solution`."""
        t0 = time.perf_counter()
        f = self.load_vector(loads)
        u = np.zeros(self.n_dofs)
        u[self.free_dofs] = self._solve_free(f[self.free_dofs])
        loaded = np.unique(np.concatenate([self._check_ids(ld.surface_ids) for ld in loads]))
        return self._solution(u, f, loaded, t0)

    def solve_nodes(self, surface_ids: NDArray[np.int64], force_N: NDArray[np.float64] | Sequence[float]) -> Solution:
        """Total force ``force_N`` (3,) N shared by the given surface nodes (indices into the surface)."""
        return self.solve_loads([Load(np.asarray(surface_ids, dtype=np.int64), np.asarray(force_N, dtype=float))])

    def solve(self, load_box: Box, force_N: NDArray[np.float64] | Sequence[float]) -> Solution:
        """Total force ``force_N`` (3,) N shared by the free surface nodes inside ``load_box``."""
        return self.solve_nodes(self.patch(load_box), force_N)

    def solve_batch(self, loads: Sequence[Load]) -> list[Solution]:
        """One :class:`Solution` per load, all from one multi-right-hand-side back-substitution."""
        t0 = time.perf_counter()
        F = np.stack([self.load_vector([ld]) for ld in loads], axis=1)
        U = np.zeros_like(F)
        U[self.free_dofs] = self._solve_free(F[self.free_dofs])
        return [self._solution(U[:, k], F[:, k], self._check_ids(ld.surface_ids), t0) for k, ld in enumerate(loads)]

    def unit_responses(self, surface_ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """Surface displacements (3, S, 3) m/N for a unit total force along x, y, z on the patch.

        For the linear model the response to a force F on that patch is ``np.einsum("c,csk->sk", F, R)``.
        """
        ids = np.asarray(surface_ids, dtype=np.int64)
        sols = self.solve_batch([Load(ids, np.eye(3)[c]) for c in range(3)])
        return np.stack([s.surface_displacement_m for s in sols])

    def _damped_update(
        self, u: NDArray[np.float64], du: NDArray[np.float64], lam: float, mu: float, model: NonlinearModel
    ) -> NDArray[np.float64]:
        """``u + α du`` on the free DOFs with the largest α in 1, 1/2, 1/4, ... that inverts no element."""
        alpha = 1.0
        while True:
            trial = u.copy()
            trial[self.free_dofs] += alpha * du
            if model == "svk":
                return trial  # SVK is defined for any F
            try:
                _hyperelastic(self.mesh, trial, lam, mu, model, tangent=False)
            except _InvertedElementError:
                alpha /= 2
                if alpha < 1e-4:
                    raise DatasetError(
                        f"nonlinear solve of {self.tool.name!r}: every Newton step inverts an element; "
                        "use more load steps or a smaller load"
                    ) from None
                continue
            return trial

    # --- geometrically nonlinear solve -------------------------------------------------------------

    def solve_nonlinear(
        self,
        loads: Sequence[Load],
        *,
        model: NonlinearModel = "neo-hookean",
        steps: int = 5,
        tol: float = 1e-8,
        max_iter: int = 40,
    ) -> Solution:
        """Large-deformation static solve (total Lagrangian, dead loads, ``steps`` load increments, Newton).

        ``model``: ``"neo-hookean"`` (P = μ(F − F⁻ᵀ) + λ ln J F⁻ᵀ) or ``"svk"`` (P = F(λ tr E I + 2μE)).
        Converged when the free residual norm is below ``tol`` × the load norm; raises
        :class:`~virdo_est.errors.DatasetError` if Newton fails.
        """
        if model not in ("neo-hookean", "svk"):
            raise DatasetError(f"unknown nonlinear model {model!r}; use 'neo-hookean' or 'svk'")
        if steps < 1:
            raise DatasetError(f"steps must be >= 1, got {steps}")
        if model == "neo-hookean" and self.material.nu <= 0.0:
            raise DatasetError(
                f"the neo-Hookean model needs nu > 0 (material {self.material.name!r} has nu = "
                f"{self.material.nu}: no bulk stiffness, Newton diverges); use 'svk'"
            )
        t0 = time.perf_counter()
        lam, mu = lame(self.material)
        f = self.load_vector(loads)
        loaded = np.unique(np.concatenate([self._check_ids(ld.surface_ids) for ld in loads]))
        u = np.zeros(self.n_dofs)
        free = self.free_dofs
        fnorm = max(float(np.linalg.norm(f)), 1e-300)
        total_iter = 0
        for step in range(1, steps + 1):
            fs = f * (step / steps)
            for _ in range(max_iter):
                r_int, Kt = _hyperelastic(self.mesh, u, lam, mu, model, tangent=True)
                res = r_int - fs
                if np.linalg.norm(res[free]) <= tol * fnorm or Kt is None:
                    break
                du = _factorise(Kt[free][:, free]).solve(-res[free])
                u = self._damped_update(u, du, lam, mu, model)
                total_iter += 1
            else:
                raise DatasetError(
                    f"nonlinear solve of {self.tool.name!r} did not converge in {max_iter} Newton "
                    f"iterations at load step {step}/{steps}; use more steps or a smaller load"
                )
        r_int, _ = _hyperelastic(self.mesh, u, lam, mu, model, tangent=False)
        return self._solution(u, f, loaded, t0, info={"newton_iterations": float(total_iter)}, r_full=r_int - f)


class _InvertedElementError(DatasetError):
    """A trial displacement folds an element (J <= 0)."""


def _hyperelastic(
    mesh: P2Mesh, u: NDArray[np.float64], lam: float, mu: float, model: NonlinearModel, *, tangent: bool
) -> tuple[NDArray[np.float64], sp.csr_matrix | None]:
    """Internal force vector (n_dofs,) and (optionally) tangent stiffness for displacement ``u``."""
    G, w = mesh.grads, mesh.weights
    Ue = u.reshape(-1, 3)[mesh.elements]  # (M, 10, 3)
    F = np.eye(3) + np.einsum("eia,eqiB->eqaB", Ue, G)  # deformation gradient (M, 4, 3, 3)
    I3 = np.eye(3)
    if model == "neo-hookean":
        J = np.linalg.det(F)
        if np.any(J <= 0):
            raise _InvertedElementError("nonlinear solve inverted an element (J <= 0); use more load steps")
        Finv = np.linalg.inv(F)
        FinvT = np.swapaxes(Finv, -1, -2)
        lnJ = np.log(J)
        P = mu * (F - FinvT) + lam * lnJ[..., None, None] * FinvT
        A = None
        if tangent:
            # dP_aB/dF_cD = μ δac δBD + (μ − λ lnJ) Finv_Bc Finv_Da + λ Finv_Ba Finv_Dc
            A = (
                mu * np.einsum("ac,BD->aBcD", I3, I3)[None, None]
                + (mu - lam * lnJ)[..., None, None, None, None] * np.einsum("eqBc,eqDa->eqaBcD", Finv, Finv)
                + lam * np.einsum("eqBa,eqDc->eqaBcD", Finv, Finv)
            )
    else:
        E = 0.5 * (np.einsum("eqaB,eqaD->eqBD", F, F) - I3)
        S = lam * np.trace(E, axis1=-2, axis2=-1)[..., None, None] * I3 + 2 * mu * E
        P = np.einsum("eqaB,eqBD->eqaD", F, S)
        A = None
        if tangent:
            # dP_aB/dF_cD = δac S_BD + λ F_aB F_cD + μ F_aD F_cB + μ (F Fᵀ)_ac δBD
            A = (
                np.einsum("ac,eqBD->eqaBcD", I3, S)
                + lam * np.einsum("eqaB,eqcD->eqaBcD", F, F)
                + mu * np.einsum("eqaD,eqcB->eqaBcD", F, F)
                + mu * np.einsum("eqaE,eqcE,BD->eqaBcD", F, F, I3)
            )
    fe = np.einsum("eq,eqaB,eqiB->eia", w, P, G).reshape(-1, 30)
    dofs = _element_dofs(mesh)
    r = np.bincount(dofs.ravel(), weights=fe.ravel(), minlength=3 * mesh.nodes.shape[0]).astype(np.float64)
    if not tangent or A is None:
        return r, None
    T = np.einsum("eqiB,eqaBcD->eqiacD", G, A)
    Ke = np.einsum("eq,eqiacD,eqjD->eiajc", w, T, G).reshape(-1, 30, 30)
    return r, _assemble(mesh, Ke)
