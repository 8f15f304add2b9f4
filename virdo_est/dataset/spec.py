"""A user's own tool: a surface mesh (STL/OBJ/PLY) plus a TOML spec of material, fixture and load cases.

The spec format (metres, newtons, pascals, in the mesh's own frame)::

    name = "my_spatula"          # optional; default: the mesh file's stem
    [material]
    E = 1.5e9                    # Pa
    nu = 0.42
    density = 905.0              # kg/m^3
    [fixture]
    box = [xmin, ymin, zmin, xmax, ymax, zmax]   # every FEM node inside is clamped
    [[load]]                     # one boundary condition per [[load]] table, any number of them
    box = [xmin, ymin, zmin, xmax, ymax, zmax]   # contact patch: the free surface nodes inside share the force
    force = [fx, fy, fz]                          # newtons, total over the patch
    split = "test"               # optional: "train" (default) or "test"
    [mesh]                       # optional
    size = 0.003                 # target tet size, metres (default 3 mm)
    curvature_points = 0         # elements per 2π of surface curvature (default 0: size alone decides;
                                 # gmsh's curvature estimate on a re-parametrised STL over-refines flat faces)
    [solver]                     # optional
    model = "linear"             # "linear" (default), "neo-hookean" or "svk"
    steps = 5                    # load steps of the nonlinear solve

If no load says ``split``, and there are at least 5 loads, every sixth load (indices 5, 11, ...) is held out
as the test split. Unknown keys are refused (a typo must not silently do nothing).

:func:`load_surface_mesh` reads the mesh with trimesh, merges duplicate vertices, fixes the winding and
fills small holes; a mesh that is still not watertight is refused with the number of open edges.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.dataset.mesh import MeshConfig, mesh_surface_file
from virdo_est.dataset.tools import Box, Material, Tool, tool_from_tet_mesh
from virdo_est.errors import DatasetError

SOLVER_MODELS = ("linear", "neo-hookean", "svk")


@dataclass(frozen=True)
class LoadCase:
    """One ``[[load]]`` table: patch box (metres), total force (3,) N, split."""

    box: Box
    force_N: tuple[float, float, float]  # noqa: N815 (unit suffix)
    split: str


@dataclass(frozen=True)
class ToolSpec:
    """A parsed spec file."""

    path: Path
    name: str
    material: Material
    fixture: Box
    loads: tuple[LoadCase, ...]
    mesh_size_m: float
    solver: str
    steps: int
    curvature_points: int = 0


def _check_keys(table: dict[str, Any], allowed: set[str], where: str, path: Path) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise DatasetError(f"{path}: unknown key(s) {', '.join(unknown)} in {where} (allowed: {sorted(allowed)})")


def _number(table: dict[str, Any], key: str, where: str, path: Path) -> float:
    if key not in table:
        raise DatasetError(f"{path}: {where} lacks the key {key!r}")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise DatasetError(f"{path}: {where}.{key} must be a finite number, got {value!r}")
    return float(value)


def load_spec(path: str | os.PathLike[str], *, default_name: str = "user_tool") -> ToolSpec:
    """Parse and validate a spec file (see the module docstring); errors name the file and the key."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"spec file {p} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise DatasetError(f"cannot read spec file {p}: {exc}") from None
    _check_keys(data, {"name", "material", "fixture", "load", "mesh", "solver"}, "the top level", p)
    for key in ("material", "fixture", "load"):
        if key not in data:
            raise DatasetError(f"{p}: the spec lacks the [{key}] table" + ("s ([[load]])" if key == "load" else ""))
    name = str(data.get("name", default_name))
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise DatasetError(f"{p}: name {name!r} is not usable as a directory name")
    mat = data["material"]
    if not isinstance(mat, dict):
        raise DatasetError(f"{p}: [material] must be a table")
    _check_keys(mat, {"E", "nu", "density", "name"}, "[material]", p)
    material = Material(
        str(mat.get("name", "user")),
        _number(mat, "E", "[material]", p),
        _number(mat, "nu", "[material]", p),
        _number(mat, "density", "[material]", p),
    )
    fix = data["fixture"]
    if not isinstance(fix, dict) or "box" not in fix:
        raise DatasetError(f"{p}: [fixture] needs box = [xmin, ymin, zmin, xmax, ymax, zmax]")
    _check_keys(fix, {"box"}, "[fixture]", p)
    fixture = Box.from_list(fix["box"], what=f"{p}: [fixture].box")
    raw_loads = data["load"]
    if not isinstance(raw_loads, list) or not raw_loads:
        raise DatasetError(f"{p}: give at least one [[load]] table")
    loads: list[LoadCase] = []
    any_split = any(isinstance(ld, dict) and "split" in ld for ld in raw_loads)
    for k, ld in enumerate(raw_loads):
        where = f"[[load]] #{k}"
        if not isinstance(ld, dict):
            raise DatasetError(f"{p}: {where} must be a table")
        _check_keys(ld, {"box", "force", "split"}, where, p)
        if "box" not in ld or "force" not in ld:
            raise DatasetError(f"{p}: {where} needs box = [...] and force = [fx, fy, fz]")
        box = Box.from_list(ld["box"], what=f"{p}: {where}.box")
        force = ld["force"]
        if (
            not isinstance(force, list)
            or len(force) != 3
            or any(isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) for v in force)
        ):
            raise DatasetError(f"{p}: {where}.force must be 3 finite numbers (newtons), got {force!r}")
        if any_split:
            split = str(ld.get("split", "train"))
        else:
            split = "test" if len(raw_loads) >= 5 and k % 6 == 5 else "train"
        if split not in ("train", "test"):
            raise DatasetError(f"{p}: {where}.split must be 'train' or 'test', got {split!r}")
        loads.append(LoadCase(box, (float(force[0]), float(force[1]), float(force[2])), split))
    mesh_t = data.get("mesh", {})
    if not isinstance(mesh_t, dict):
        raise DatasetError(f"{p}: [mesh] must be a table")
    _check_keys(mesh_t, {"size", "curvature_points"}, "[mesh]", p)
    curv = mesh_t.get("curvature_points", 0)
    if isinstance(curv, bool) or not isinstance(curv, int) or curv < 0:
        raise DatasetError(f"{p}: [mesh].curvature_points must be a non-negative integer, got {curv!r}")
    size = _number(mesh_t, "size", "[mesh]", p) if "size" in mesh_t else MeshConfig().size_m
    if not size > 0:
        raise DatasetError(f"{p}: [mesh].size must be positive metres, got {size}")
    solver_t = data.get("solver", {})
    if not isinstance(solver_t, dict):
        raise DatasetError(f"{p}: [solver] must be a table")
    _check_keys(solver_t, {"model", "steps"}, "[solver]", p)
    solver = str(solver_t.get("model", "linear"))
    if solver not in SOLVER_MODELS:
        raise DatasetError(f"{p}: [solver].model must be one of {SOLVER_MODELS}, got {solver!r}")
    steps = solver_t.get("steps", 5)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise DatasetError(f"{p}: [solver].steps must be a positive integer, got {steps!r}")
    return ToolSpec(p, name, material, fixture, tuple(loads), size, solver, steps, curv)


def load_surface_mesh(path: str | os.PathLike[str]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Read a closed triangle surface (STL/OBJ/PLY): vertices (V, 3) float64 metres, faces (F, 3) int64.

    Duplicate vertices are merged, the winding made consistent and outward, small holes filled; a mesh
    that is still not watertight is a DatasetError naming the file and the number of open edges.
    """
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"mesh file {p} does not exist")
    try:
        loaded = trimesh.load(p, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for bad files
        raise DatasetError(f"cannot read mesh file {p}: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise DatasetError(f"mesh file {p} holds no triangles")
    mesh = loaded
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    if not mesh.is_watertight:
        edges = mesh.edges_sorted
        _, counts = np.unique(edges, axis=0, return_counts=True)
        open_edges = int(np.sum(counts == 1))
        raise DatasetError(
            f"mesh file {p} is not watertight ({open_edges} open edge(s)) and could not be repaired; "
            "close the surface before meshing"
        )
    trimesh.repair.fix_winding(mesh)
    if not mesh.is_winding_consistent:
        raise DatasetError(f"mesh file {p} has inconsistent face winding (non-manifold?)")
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.volume > 0:
        raise DatasetError(f"mesh file {p} encloses no volume")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def user_tool(mesh_path: str | os.PathLike[str], spec: ToolSpec) -> Tool:
    """Tet-mesh a user's surface and wrap it as a :class:`Tool` with the spec's material and fixture.

    The fixture is checked here (it must clamp at least one FEM vertex), so a bad spec fails before any
    solve; the load patches are checked per BC by :class:`~virdo_est.dataset.fem.ElasticModel`.
    """
    vertices, faces = load_surface_mesh(mesh_path)
    config = MeshConfig(size_m=spec.mesh_size_m, curvature_points=spec.curvature_points)
    tet = mesh_surface_file(vertices, faces, config, name=spec.name)
    tool = tool_from_tet_mesh(spec.name, tet, material=spec.material, fixture=spec.fixture, contact_axis=None)
    if not spec.fixture.contains(tet.nodes).any():
        raise DatasetError(
            f"{spec.path}: [fixture].box {spec.fixture.to_list()} clamps no node of the mesh "
            f"(the mesh spans {tet.nodes.min(0).round(4).tolist()} .. {tet.nodes.max(0).round(4).tolist()} m)"
        )
    surf = tool.surface_vertices_m
    for k, ld in enumerate(spec.loads):
        if not ld.box.contains(surf).any():
            raise DatasetError(f"{spec.path}: [[load]] #{k} box {ld.box.to_list()} touches no surface node of the mesh")
    return tool
