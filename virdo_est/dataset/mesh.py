"""Tetrahedral meshing with gmsh (OpenCASCADE kernel), deterministic, with a quality guard.

A geometry is described by a *builder*: a callable that adds one or more OCC volumes to the current gmsh
model (``gmsh.model.occ``) and returns nothing. :func:`mesh_geometry` runs it, meshes with the settings of
:class:`MeshConfig` (Delaunay + Netgen optimiser, one thread: the same mesh on every run), drops the CAD
nodes no tetrahedron uses, orients every tetrahedron positively and checks the quality (minimum scaled
inverse condition number, minSICN). Thin plates can leave slivers that no optimiser moves; the guard then
retries with the mesh size scaled by 0.95, 1.05, 0.9, 1.1, ... (see ``MeshConfig.retry_factors``).

:func:`mesh_surface_file` meshes the inside of a closed triangle surface (a user's STL/OBJ/PLY, already
checked for watertightness by :mod:`virdo_est.dataset.spec`) the same way.

Returned arrays (:class:`TetMesh`): ``nodes`` (N, 3) float64 metres in the object frame, ``tets`` (M, 4) int64
(linear tetrahedra, positive volume); the quadratic (P2) nodes are added by :mod:`virdo_est.dataset.fem`.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.errors import DatasetError

Builder = Callable[[], None]

_GMSH_LOCK = threading.Lock()


@dataclass(frozen=True)
class MeshConfig:
    """Settings of the tetrahedral mesher."""

    size_m: float = 0.003
    """Target (maximum) element size, metres. 3 mm gives 1–2 quadratic elements through a 2 mm blade."""
    min_size_factor: float = 0.25
    """Smallest element size as a fraction of ``size_m`` (for curvature refinement)."""
    curvature_points: int = 12
    """Elements per 2π of curvature (gmsh ``Mesh.MeshSizeFromCurvature``); 0 disables."""
    min_quality: float = 0.1
    """Reject a mesh whose worst tetrahedron has minSICN below this (slivers make K near-singular)."""
    retry_factors: tuple[float, ...] = (1.0, 0.95, 1.05, 0.9, 1.1, 0.85, 1.15, 0.8, 1.2)
    """Mesh-size multipliers tried in order until the quality guard passes."""


@dataclass(frozen=True)
class TetMesh:
    """A linear tetrahedral mesh.

    ``nodes`` (N, 3) float64, metres, object frame; ``tets`` (M, 4) int64 node indices with positive
    orientation; ``size_m`` the element size actually used; ``min_quality`` the worst minSICN.
    """

    nodes: NDArray[np.float64]
    tets: NDArray[np.int64]
    size_m: float
    min_quality: float


@contextlib.contextmanager
def gmsh_session() -> Iterator[object]:
    """Initialise gmsh quietly (no signal handler, no terminal output), yield the module, finalise."""
    import faulthandler

    import gmsh

    with _GMSH_LOCK:
        fault = faulthandler.is_enabled()
        gmsh.initialize(interruptible=False)
        _restore_signals(fault)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.Verbosity", 1)
            gmsh.clear()
            yield gmsh
        finally:
            gmsh.finalize()


def _restore_signals(faulthandler_was_enabled: bool) -> None:
    """Undo what ``gmsh.initialize`` does to the process's signals (measured with strace: it sets SIGPIPE,
    SIGSEGV, SIGFPE, SIGILL, SIGBUS and SIGHUP to their defaults at the OS level, behind Python's back). With
    SIGPIPE at its default a write to a closed pipe kills the whole process instead of raising BrokenPipeError —
    the replay's writer pipe, after a simulation in the same process. Python's own handlers are re-installed
    (main thread only: elsewhere Python cannot set them) and faulthandler re-enabled if it was."""
    import faulthandler
    import signal
    import sys

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGPIPE, signal.SIGINT, signal.SIGHUP):
            handler = signal.getsignal(sig)
            if handler is not None:
                signal.signal(sig, handler)
    if faulthandler_was_enabled:  # best effort: a crash reporter, on the real stderr if sys.stderr has no fd
        for file in (sys.stderr, sys.__stderr__):
            if file is None:
                continue
            try:
                faulthandler.enable(file=file)
                break
            except (AttributeError, ValueError, OSError, RuntimeError):  # no fileno (captured output)
                continue


def _apply_options(gmsh: object, size_m: float, config: MeshConfig) -> None:
    opts = {
        "Mesh.MeshSizeMax": size_m,
        "Mesh.MeshSizeMin": size_m * config.min_size_factor,
        "Mesh.MeshSizeFromCurvature": float(config.curvature_points),
        "Mesh.Algorithm": 6.0,
        "Mesh.Algorithm3D": 1.0,
        "General.NumThreads": 1.0,
        "Mesh.Optimize": 1.0,
        "Mesh.OptimizeNetgen": 1.0,
        "Mesh.ElementOrder": 1.0,
    }
    for key, value in opts.items():
        gmsh.option.setNumber(key, value)  # type: ignore[attr-defined]


def _extract(gmsh: object) -> tuple[NDArray[np.float64], NDArray[np.int64], float]:
    model = gmsh.model  # type: ignore[attr-defined]
    tags, xyz, _ = model.mesh.getNodes()
    etypes, etags, enodes = model.mesh.getElements(3)
    conn_list = [np.asarray(n, dtype=np.int64).reshape(-1, 4) for t, n in zip(etypes, enodes, strict=True) if t == 4]
    tag_list = [np.asarray(g, dtype=np.int64) for t, g in zip(etypes, etags, strict=True) if t == 4]
    if not conn_list:
        raise DatasetError("gmsh produced no tetrahedra (is the geometry a closed volume?)")
    conn = np.concatenate(conn_list)
    elem_tags = np.concatenate(tag_list)
    quality = np.asarray(model.mesh.getElementQualities(elem_tags, "minSICN"), dtype=np.float64)
    tags = np.asarray(tags, dtype=np.int64)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lookup[tags] = np.arange(tags.size)
    tets_global = lookup[conn]
    used = np.unique(tets_global)  # drop CAD nodes that no tet uses
    remap = np.full(tags.size, -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    nodes = xyz[used]
    tets = remap[tets_global]
    return nodes, tets, float(quality.min())


def orient_tets(nodes: NDArray[np.float64], tets: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Swap two nodes of every negatively oriented tet; return the tets and their volumes (M,) m³."""
    tets = tets.copy()
    p = nodes[tets]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0
    neg = vol < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets, np.abs(vol)


def _mesh_with_retries(gmsh: object, setup: Callable[[], None], config: MeshConfig, what: str) -> TetMesh:
    """Each try rebuilds the model with ``setup`` (a cleared discrete surface cannot be remeshed) and meshes."""
    last_q = 0.0
    last_err = ""
    for factor in config.retry_factors:
        size = config.size_m * factor
        gmsh.clear()  # type: ignore[attr-defined]
        gmsh.model.add(what)  # type: ignore[attr-defined]
        setup()
        _apply_options(gmsh, size, config)
        try:
            gmsh.model.mesh.generate(3)  # type: ignore[attr-defined]
            nodes, tets, q = _extract(gmsh)
        except (Exception, DatasetError) as exc:  # gmsh raises a bare Exception with its last error
            last_q, last_err = 0.0, str(exc)
            continue
        last_q = q
        tets, vol = orient_tets(nodes, tets)
        if q >= config.min_quality and float(vol.min()) > 0.0:
            return TetMesh(nodes=nodes, tets=tets, size_m=size, min_quality=q)
    if last_err:
        raise DatasetError(f"gmsh failed to mesh {what}: {last_err}")
    raise DatasetError(
        f"could not mesh {what} with minSICN >= {config.min_quality} (best last try {last_q:.3g}); "
        "try another mesh size"
    )


def mesh_geometry(builder: Builder, config: MeshConfig | None = None, *, name: str = "geometry") -> TetMesh:
    """Run ``builder`` in a fresh gmsh model (OCC kernel) and return its quality-checked tet mesh."""
    config = config or MeshConfig()
    with gmsh_session() as gmsh:

        def setup() -> None:
            builder()
            occ = gmsh.model.occ  # type: ignore[attr-defined]
            occ.removeAllDuplicates()
            occ.synchronize()
            if not gmsh.model.getEntities(3):  # type: ignore[attr-defined]
                raise DatasetError(f"the builder of {name} made no volume")

        return _mesh_with_retries(gmsh, setup, config, name)


def mesh_surface_file(
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    config: MeshConfig | None = None,
    *,
    name: str = "mesh",
) -> TetMesh:
    """Tet-mesh the inside of a closed, consistently wound triangle surface.

    ``vertices`` (V, 3) metres, ``faces`` (F, 3) int. The surface is re-parametrised by gmsh
    (``classifySurfaces`` with a 40° feature angle + ``createGeometry``) and remeshed at ``config.size_m``.
    """
    import trimesh

    config = config or MeshConfig()
    with tempfile.TemporaryDirectory() as tmp:
        stl = os.path.join(tmp, "surface.stl")
        trimesh.Trimesh(vertices=vertices, faces=faces, process=False).export(stl)
        with gmsh_session() as gmsh:

            def setup() -> None:
                g: Any = gmsh
                g.merge(stl)
                g.model.mesh.classifySurfaces(np.deg2rad(40.0), True, True, np.pi)
                g.model.mesh.createGeometry()
                surfaces = [t for _, t in g.model.getEntities(2)]
                loop = g.model.geo.addSurfaceLoop(surfaces)
                g.model.geo.addVolume([loop])
                g.model.geo.synchronize()

            return _mesh_with_retries(gmsh, setup, config, name)


def boundary_faces(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """Faces used by exactly one tet, wound so their normals point out of the volume.

    ``tets`` (M, 4) positively oriented; returns (F, 3) int64 indices into the tet nodes.
    """
    # faces opposite node 3, 2, 1, 0, wound outward for a positively oriented tet
    local = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return faces[once]
