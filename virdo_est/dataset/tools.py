"""Procedural, watertight, life-size elastic tools, their materials and fixtures.

Every built-in tool is built in metres in its **object frame**: the handle lies along +x starting at x = 0,
the tool is roughly symmetric about the x–z plane, and flat blades lie in the x–y plane (thin along z).
``build_tool(name)`` meshes it with gmsh (see :mod:`virdo_est.dataset.mesh`) and returns a :class:`Tool`:

* ``tool.surface_vertices_m`` (S, 3) float64 metres, object frame — the FEM surface nodes, which are also
  the vertices of the surface triangle mesh ``tool.surface_faces`` (F, 3) int32 (outward winding);
* ``tool.fixture`` — the default clamp box on the handle (every FEM node inside is fixed);
* ``tool.material`` — E (Pa), ν, density (kg/m³);
* ``tool.load_region`` / ``tool.contact_axis`` — where the built-in boundary conditions put contacts.

Built-in names (``BUILTIN_TOOLS``):
``spatula``, ``slotted_turner``, ``ruler``, ``pole``, ``spoon``, ``paddle``.
``cantilever_strip(...)`` builds a clamped rectangular strip (the analytic test case).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from virdo_est.dataset.mesh import Builder, MeshConfig, TetMesh, boundary_faces, mesh_geometry
from virdo_est.errors import DatasetError


@dataclass(frozen=True)
class Material:
    """An isotropic linear-elastic material."""

    name: str
    E_Pa: float
    """Young's modulus, pascals."""
    nu: float
    """Poisson's ratio (dimensionless, 0 <= ν < 0.5)."""
    density_kg_m3: float
    """Mass density, kg/m³ (used for the tool's weight and mass, not by the static solve)."""

    def __post_init__(self) -> None:
        if not (self.E_Pa > 0 and np.isfinite(self.E_Pa)):
            raise DatasetError(f"material {self.name!r}: E must be a positive number of pascals, got {self.E_Pa}")
        if not (0.0 <= self.nu < 0.5):
            raise DatasetError(f"material {self.name!r}: nu must be in [0, 0.5), got {self.nu}")
        if not (self.density_kg_m3 > 0 and np.isfinite(self.density_kg_m3)):
            raise DatasetError(f"material {self.name!r}: density must be positive, got {self.density_kg_m3}")

    def to_dict(self) -> dict[str, float | str]:
        """JSON-ready form: ``{"name", "E_Pa", "nu", "density_kg_m3"}``."""
        return {"name": self.name, "E_Pa": self.E_Pa, "nu": self.nu, "density_kg_m3": self.density_kg_m3}


MATERIALS: dict[str, Material] = {
    "polypropylene": Material("polypropylene", 1.5e9, 0.42, 905.0),
    "nylon6": Material("nylon6", 2.5e9, 0.39, 1140.0),
    "hdpe": Material("hdpe", 1.0e9, 0.42, 950.0),
    "tpu95a": Material("tpu95a", 30e6, 0.45, 1200.0),
    "silicone30a": Material("silicone30a", 1e6, 0.47, 1100.0),
    "steel": Material("steel", 193e9, 0.30, 7900.0),
}


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in metres (object frame); a point on the boundary counts as inside."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.lo) != 3 or len(self.hi) != 3:
            raise DatasetError(f"a box needs 3 lower and 3 upper bounds, got {self.lo}, {self.hi}")
        if any(not np.isfinite(v) for v in (*self.lo, *self.hi)) or any(
            a > b for a, b in zip(self.lo, self.hi, strict=True)
        ):
            raise DatasetError(f"a box needs finite bounds with min <= max, got lo={self.lo} hi={self.hi}")

    @classmethod
    def from_list(cls, values: list[float] | tuple[float, ...], *, what: str = "box") -> Box:
        """From ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (metres)."""
        try:
            v = [float(x) for x in values]
        except (TypeError, ValueError):
            raise DatasetError(
                f"{what} must be 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {values!r}"
            ) from None
        if len(v) != 6:
            raise DatasetError(f"{what} must be 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {values!r}")
        return cls((v[0], v[1], v[2]), (v[3], v[4], v[5]))

    @classmethod
    def around(cls, center: NDArray[np.float64] | tuple[float, float, float], half_size_m: float) -> Box:
        """A cube of half-edge ``half_size_m`` centred on ``center`` (3,) metres."""
        c = np.asarray(center, dtype=np.float64)
        return cls(tuple(c - half_size_m), tuple(c + half_size_m))

    def contains(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Mask (N,) of the points (N, 3) metres inside the box."""
        p = np.asarray(points, dtype=np.float64)
        return np.all((p >= np.asarray(self.lo)) & (p <= np.asarray(self.hi)), axis=1)

    def to_list(self) -> list[float]:
        """``[xmin, ymin, zmin, xmax, ymax, zmax]``."""
        return [*self.lo, *self.hi]


@dataclass(frozen=True)
class Tool:
    """A meshed tool: geometry (metres, object frame), material and default fixture.

    ``tet_mesh`` holds the linear tetrahedra; ``surface_node_ids`` (S,) int64 are the indices of the surface
    nodes in ``tet_mesh.nodes``; ``surface_faces`` (F, 3) int32 index
    ``surface_vertices_m`` (outward winding).
    ``length_m`` is the extent along x (used to size the built-in loads).
    """

    name: str
    material: Material
    fixture: Box
    tet_mesh: TetMesh
    surface_node_ids: NDArray[np.int64]
    surface_faces: NDArray[np.int32]
    load_region: Box
    """Where built-in contact patches may be centred (metres, object frame)."""
    contact_axis: int | None = 2
    """Surface normals of built-in contacts are kept near ±this axis (2 = z for flat blades); None = any."""
    info: dict[str, float] = field(default_factory=dict)

    @property
    def surface_vertices_m(self) -> NDArray[np.float64]:
        """(S, 3) float64 metres, object frame: the FEM surface nodes = surface-mesh vertices."""
        return self.tet_mesh.nodes[self.surface_node_ids]

    @property
    def length_m(self) -> float:
        """Extent of the tool along x, metres."""
        x = self.tet_mesh.nodes[:, 0]
        return float(x.max() - x.min())

    def surface_normals(self) -> NDArray[np.float64]:
        """(S, 3) unit outward vertex normals (area-weighted face normals) of the nominal surface."""
        return vertex_normals(self.surface_vertices_m, self.surface_faces)

    def with_fixture(self, fixture: Box) -> Tool:
        """The same tool clamped by another box."""
        return Tool(
            self.name,
            self.material,
            fixture,
            self.tet_mesh,
            self.surface_node_ids,
            self.surface_faces,
            self.load_region,
            self.contact_axis,
            dict(self.info),
        )

    def with_material(self, material: Material) -> Tool:
        """The same tool made of another material."""
        return Tool(
            self.name,
            material,
            self.fixture,
            self.tet_mesh,
            self.surface_node_ids,
            self.surface_faces,
            self.load_region,
            self.contact_axis,
            dict(self.info),
        )


def vertex_normals(vertices: NDArray[np.float64], faces: NDArray[np.integer]) -> NDArray[np.float64]:
    """Unit outward vertex normals (V, 3) from area-weighted face normals of a closed, outward-wound mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 × area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-300)


def tool_from_tet_mesh(
    name: str,
    tet_mesh: TetMesh,
    *,
    material: Material,
    fixture: Box,
    load_region: Box | None = None,
    contact_axis: int | None = None,
) -> Tool:
    """Wrap a tet mesh (metres, object frame) as a :class:`Tool`; the surface is its boundary faces."""
    faces = boundary_faces(tet_mesh.tets)
    ids, inverse = np.unique(faces, return_inverse=True)
    surface_faces = inverse.reshape(-1, 3).astype(np.int32)
    if load_region is None:
        lo = tet_mesh.nodes.min(axis=0)
        hi = tet_mesh.nodes.max(axis=0)
        load_region = Box(tuple(lo), tuple(hi))
    return Tool(name, material, fixture, tet_mesh, ids.astype(np.int64), surface_faces, load_region, contact_axis)


# --- procedural geometry (gmsh OCC) ---------------------------------------------------------------


def _occ() -> object:
    import gmsh

    return gmsh.model.occ


def _fuse_all(occ: object, tags: list[int]) -> None:
    if len(tags) > 1:
        occ.fuse([(3, tags[0])], [(3, t) for t in tags[1:]])  # type: ignore[attr-defined]


def _blade_plate(occ: object, x0: float, *, length: float, width: float, thick: float, radius: float) -> int:
    """A flat plate with rounded corners in the x–y plane, centred on y = 0 and z = 0."""
    surf = occ.addRectangle(x0, -width / 2, -thick / 2, length, width, roundedRadius=radius)  # type: ignore[attr-defined]
    out = occ.extrude([(2, surf)], 0, 0, thick)  # type: ignore[attr-defined]
    return next(t for d, t in out if d == 3)


def _spatula(slots: int) -> Builder:
    def build() -> None:
        occ = _occ()
        handle = occ.addBox(0.0, -0.011, -0.005, 0.121, 0.022, 0.010)  # type: ignore[attr-defined]
        neck = occ.addBox(0.120, -0.006, -0.002, 0.032, 0.012, 0.004)  # type: ignore[attr-defined]
        blade = _blade_plate(occ, 0.150, length=0.100, width=0.070, thick=0.002, radius=0.012)
        if slots:
            cutters = [
                (3, occ.addBox(0.175, y - 0.002, -0.002, 0.055, 0.004, 0.004))  # type: ignore[attr-defined]
                for y in np.linspace(-0.016, 0.016, slots)
            ]
            out, _ = occ.cut([(3, blade)], cutters)  # type: ignore[attr-defined]
            blade = out[0][1]
        _fuse_all(occ, [handle, neck, blade])

    return build


def _ruler() -> None:
    occ = _occ()
    occ.addBox(0.0, -0.015, -0.0015, 0.300, 0.030, 0.003)  # type: ignore[attr-defined]


def _pole() -> None:
    occ = _occ()
    occ.addCylinder(0.0, 0.0, 0.0, 0.400, 0.0, 0.0, 0.006)  # type: ignore[attr-defined]


def _spoon() -> None:
    occ = _occ()
    handle = occ.addBox(0.0, -0.006, -0.0015, 0.160, 0.012, 0.003)  # type: ignore[attr-defined]
    xc = 0.185
    outer = occ.addSphere(xc, 0, 0, 1.0)  # type: ignore[attr-defined]
    occ.dilate([(3, outer)], xc, 0, 0, 0.035, 0.022, 0.012)  # type: ignore[attr-defined]
    inner = occ.addSphere(xc, 0, 0, 1.0)  # type: ignore[attr-defined]
    occ.dilate([(3, inner)], xc, 0, 0, 0.033, 0.020, 0.010)  # type: ignore[attr-defined]
    shell, _ = occ.cut([(3, outer)], [(3, inner)])  # type: ignore[attr-defined]
    top = occ.addBox(xc - 0.07, -0.05, 0.0015, 0.14, 0.1, 0.03)  # type: ignore[attr-defined]
    bowl, _ = occ.cut(shell, [(3, top)])  # type: ignore[attr-defined]
    occ.fuse([(3, handle)], bowl)  # type: ignore[attr-defined]


def _paddle() -> None:
    occ = _occ()
    handle = occ.addCylinder(0.0, 0.0, 0.0, 0.160, 0.0, 0.0, 0.008)  # type: ignore[attr-defined]
    x0, x1, t0, t1, w = 0.150, 0.350, 0.006, 0.002, 0.060
    pts = [
        occ.addPoint(x0, -w / 2, -t0 / 2),  # type: ignore[attr-defined]
        occ.addPoint(x1, -w / 2, -t1 / 2),  # type: ignore[attr-defined]
        occ.addPoint(x1, -w / 2, t1 / 2),  # type: ignore[attr-defined]
        occ.addPoint(x0, -w / 2, t0 / 2),  # type: ignore[attr-defined]
    ]
    lines = [occ.addLine(pts[i], pts[(i + 1) % 4]) for i in range(4)]  # type: ignore[attr-defined]
    loop = occ.addCurveLoop(lines)  # type: ignore[attr-defined]
    surf = occ.addPlaneSurface([loop])  # type: ignore[attr-defined]
    out = occ.extrude([(2, surf)], 0, w, 0)  # type: ignore[attr-defined]
    blade = next(t for d, t in out if d == 3)
    occ.fuse([(3, handle)], [(3, blade)])  # type: ignore[attr-defined]


@dataclass(frozen=True)
class ToolRecipe:
    """How a built-in tool is made: geometry builder, default material, fixture and contact region."""

    builder: Builder
    material: str
    fixture: Box
    load_region: Box
    contact_axis: int | None
    description: str


_BIG = 0.2
BUILTIN_TOOLS: dict[str, ToolRecipe] = {
    "spatula": ToolRecipe(
        _spatula(0),
        "nylon6",
        Box((-0.001, -_BIG, -_BIG), (0.080, _BIG, _BIG)),
        Box((0.165, -0.032, -0.01), (0.248, 0.032, 0.01)),
        2,
        "turner: 120x22x10 mm handle, 30x12x4 mm neck, 100x70x2 mm blade (R12 corners), nylon 6",
    ),
    "slotted_turner": ToolRecipe(
        _spatula(3),
        "nylon6",
        Box((-0.001, -_BIG, -_BIG), (0.080, _BIG, _BIG)),
        Box((0.165, -0.032, -0.01), (0.248, 0.032, 0.01)),
        2,
        "slotted turner: the spatula with three 55x4 mm slots, nylon 6",
    ),
    "ruler": ToolRecipe(
        _ruler,
        "polypropylene",
        Box((-0.001, -_BIG, -_BIG), (0.060, _BIG, _BIG)),
        Box((0.120, -0.014, -0.01), (0.298, 0.014, 0.01)),
        2,
        "ruler strip 300x30x3 mm, polypropylene",
    ),
    "pole": ToolRecipe(
        _pole,
        "polypropylene",
        Box((-0.001, -_BIG, -_BIG), (0.080, _BIG, _BIG)),
        Box((0.200, -0.01, -0.01), (0.398, 0.01, 0.01)),
        None,
        "flexible pole, 12 mm diameter x 400 mm, polypropylene",
    ),
    "spoon": ToolRecipe(
        _spoon,
        "polypropylene",
        Box((-0.001, -_BIG, -_BIG), (0.070, _BIG, _BIG)),
        Box((0.120, -0.02, -0.02), (0.215, 0.02, 0.02)),
        2,
        "spoon: 160x12x3 mm handle and an ellipsoidal shell bowl 70x44x12 mm (2 mm wall), polypropylene",
    ),
    "paddle": ToolRecipe(
        _paddle,
        "hdpe",
        Box((-0.001, -_BIG, -_BIG), (0.100, _BIG, _BIG)),
        Box((0.200, -0.027, -0.01), (0.348, 0.027, 0.01)),
        2,
        "paddle: 16 mm round handle and a 200x60 mm blade tapering 6 -> 2 mm, HDPE",
    ),
}


def build_tool(name: str, *, mesh: MeshConfig | None = None, material: Material | None = None) -> Tool:
    """Build and tet-mesh a built-in tool (``BUILTIN_TOOLS``) in metres, object frame.

    ``mesh`` sets the element size (default 3 mm); ``material`` overrides the default material.
    """
    if name not in BUILTIN_TOOLS:
        raise DatasetError(f"unknown built-in tool {name!r}; known: {', '.join(BUILTIN_TOOLS)}")
    recipe = BUILTIN_TOOLS[name]
    tet = mesh_geometry(recipe.builder, mesh, name=name)
    return tool_from_tet_mesh(
        name,
        tet,
        material=material or MATERIALS[recipe.material],
        fixture=recipe.fixture,
        load_region=recipe.load_region,
        contact_axis=recipe.contact_axis,
    )


def cantilever_strip(
    *, length_m: float, width_m: float, thickness_m: float, material: Material, mesh: MeshConfig | None = None
) -> Tool:
    """A rectangular strip [0, L] × [−W/2, W/2] × [−T/2, T/2] clamped on its end face x = 0."""

    def build() -> None:
        occ: Callable[..., int] = _occ().addBox  # type: ignore[attr-defined]
        occ(0.0, -width_m / 2, -thickness_m / 2, length_m, width_m, thickness_m)

    tet = mesh_geometry(build, mesh, name="strip")
    eps = 1e-9
    fixture = Box((-eps, -_BIG, -_BIG), (eps, _BIG, _BIG))
    return tool_from_tet_mesh("strip", tet, material=material, fixture=fixture, contact_axis=2)
