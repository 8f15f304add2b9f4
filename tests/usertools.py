"""Two users' own tools, unlike the built-ins, written as an STL file + a spec TOML (the README's format).

* :func:`write_blade` — a wide, thick blade on a short square-ish handle (other proportions than the spatula:
  90 × 18 × 8 mm handle, 150 × 44 × 3 mm blade, HDPE-like), clamped over its first 50 mm; every load in the spec
  lies in the x–z plane (the blade pushed up and some along it: every ``force`` has y = 0), the load set that
  made the per-axis force normalisation blow up (issue 14).
* :func:`write_fork` — a three-tined serving fork (handle, neck, cross bar and three 80 mm tines; a union of boxes),
  polypropylene, clamped over its first 60 mm; loads in all three directions (up, down, sideways on the outer
  tines, along the tines), 0.35–0.75 N.

Both surfaces are exact unions of axis-aligned boxes, built with :func:`union_of_boxes` (the boundary faces of the
occupied cells of the grid the boxes' bounds span: watertight by construction, no boolean engine needed) and
written with trimesh. The tool frame is the mesh frame: handle along +x from x = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class UserTool:
    """A written user tool: its files, its name and what the tests check against."""

    name: str
    mesh: Path
    spec: Path
    fixture: tuple[float, ...]
    """[xmin, ymin, zmin, xmax, ymax, zmax] of the spec's fixture box, metres."""
    forces: np.ndarray
    """(L, 3) the spec's load forces, N, in [[load]] order."""


def union_of_boxes(boxes: list[Box]) -> trimesh.Trimesh:
    """The closed surface of a union of axis-aligned boxes (metres), outward winding, vertices merged.

    Boxes that touch only along an edge would make a non-manifold surface: let them overlap instead."""
    axes = [np.unique(np.concatenate([[b[0][a], b[1][a]] for b in boxes])) for a in range(3)]
    centres = np.meshgrid(*[0.5 * (g[1:] + g[:-1]) for g in axes], indexing="ij")
    filled = np.zeros(centres[0].shape, dtype=bool)
    for lo, hi in boxes:
        filled |= np.all([(centres[a] > lo[a]) & (centres[a] < hi[a]) for a in range(3)], axis=0)
    occ = np.pad(filled, 1).astype(np.int8)
    grid = [np.concatenate([[g[0]], g, [g[-1]]]) for g in axes]  # padded cell i spans grid[i] .. grid[i+1]
    quads: list[np.ndarray] = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        step = np.diff(occ, axis=a)  # -1: filled -> empty going +a (face with normal +a), +1: the reverse
        for sign in (-1, 1):
            for idx in np.argwhere(step == sign):
                plane = grid[a][idx[a] + 1]
                lo_b, hi_b = grid[b][idx[b]], grid[b][idx[b] + 1]
                lo_c, hi_c = grid[c][idx[c]], grid[c][idx[c] + 1]
                corners = []
                for ub, uc in ((lo_b, lo_c), (hi_b, lo_c), (hi_b, hi_c), (lo_b, hi_c)):
                    p = np.zeros(3)
                    p[a], p[b], p[c] = plane, ub, uc
                    corners.append(p)
                q = np.array(corners)
                quads.append(q if sign == -1 else q[::-1])  # counter-clockwise seen from outside
    tris = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads])
    mesh = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(len(tris) * 3).reshape(-1, 3), process=True)
    mesh.merge_vertices()
    if not (mesh.is_watertight and mesh.volume > 0):
        raise ValueError("union_of_boxes: the boxes do not make a closed solid")
    return mesh


def _spec_text(name: str, material: tuple[float, float, float], fixture: tuple[float, ...],
               loads: list[tuple[tuple[float, ...], tuple[float, float, float]]], mesh_size_m: float) -> str:
    E, nu, rho = material
    out = [f'name = "{name}"', "[material]", f"E = {E}", f"nu = {nu}", f"density = {rho}", "[fixture]",
           f"box = {list(fixture)}", "[mesh]", f"size = {mesh_size_m}"]
    for box, force in loads:
        out += ["[[load]]", f"box = {list(box)}", f"force = {list(force)}"]
    return "\n".join(out) + "\n"


def _write(tmp: Path, name: str, boxes: list[Box], material: tuple[float, float, float], fixture: tuple[float, ...],
           loads: list[tuple[tuple[float, ...], tuple[float, float, float]]], mesh_size_m: float) -> UserTool:
    tmp.mkdir(parents=True, exist_ok=True)
    stl = tmp / f"{name}.stl"
    union_of_boxes(boxes).export(stl)
    spec = tmp / f"{name}.toml"
    spec.write_text(_spec_text(name, material, fixture, loads, mesh_size_m))
    return UserTool(name, stl, spec, fixture, np.array([f for _, f in loads], dtype=np.float64))


def write_blade(tmp: Path, *, mesh_size_m: float = 0.003) -> UserTool:
    """The wide blade (see the module docstring); loads on its underside, all with y = 0."""
    boxes: list[Box] = [((0.0, -0.009, -0.004), (0.090, 0.009, 0.004)),  # handle
                        ((0.085, -0.022, -0.0015), (0.235, 0.022, 0.0015))]  # blade
    fixture = (-0.001, -0.05, -0.05, 0.050, 0.05, 0.05)
    loads = []
    for k, (x, y, fz, fx) in enumerate([(0.130, 0.0, 0.9, 0.0), (0.150, 0.010, 0.8, 0.15), (0.170, -0.010, 0.7, 0.3),
                                        (0.190, 0.0, 0.6, 0.1), (0.205, 0.012, 0.55, 0.2), (0.180, -0.004, 0.75, 0.05),
                                        (0.220, -0.012, 0.5, 0.0), (0.225, 0.0, 0.45, 0.25)]):
        del k
        loads.append(((x - 0.008, y - 0.008, -0.01, x + 0.008, y + 0.008, -0.001), (fx, 0.0, fz)))
    return _write(tmp, "wide_blade", boxes, (1.1e9, 0.42, 950.0), fixture, loads, mesh_size_m)


def write_fork(tmp: Path, *, mesh_size_m: float = 0.003) -> UserTool:
    """The three-tined serving fork (see the module docstring)."""
    tine_y = (-0.012, 0.0, 0.012)
    boxes: list[Box] = [((0.0, -0.008, -0.0035), (0.130, 0.008, 0.0035)),  # handle
                        ((0.125, -0.005, -0.002), (0.150, 0.005, 0.002)),  # neck
                        ((0.145, -0.016, -0.002), (0.160, 0.016, 0.002))]  # cross bar
    boxes += [((0.155, y - 0.002, -0.0015), (0.235, y + 0.002, 0.0015)) for y in tine_y]
    fixture = (-0.001, -0.05, -0.05, 0.060, 0.05, 0.05)

    def under(x: float, y: float) -> tuple[float, ...]:
        return (x - 0.01, y - 0.0025, -0.01, x + 0.01, y + 0.0025, -0.001)

    loads = [
        (under(0.215, 0.0), (0.0, 0.0, 0.6)),
        (under(0.215, -0.012), (0.0, 0.0, 0.5)),
        (under(0.215, 0.012), (0.0, 0.0, 0.55)),
        ((0.205, -0.0025, 0.001, 0.225, 0.0025, 0.01), (0.0, 0.0, -0.5)),  # the middle tine pressed down
        ((0.20, 0.0135, -0.01, 0.225, 0.02, 0.01), (0.0, -0.4, 0.2)),  # the +y outer tine pushed sideways
        (under(0.19, 0.0), (0.0, 0.0, 0.7)),
        ((0.231, -0.02, -0.01, 0.24, 0.02, 0.01), (-0.6, 0.0, 0.15)),  # the tips pushed along the tines
        ((0.20, -0.02, -0.01, 0.225, -0.0135, 0.01), (0.0, 0.35, 0.25)),  # the -y outer tine pushed sideways
        (under(0.20, -0.012), (0.0, 0.0, 0.75)),
    ]
    return _write(tmp, "serving_fork", boxes, (1.5e9, 0.42, 905.0), fixture, loads, mesh_size_m)
