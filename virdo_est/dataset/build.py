"""Build a dataset directory: built-in tools (and/or a user's mesh + spec) × boundary conditions.

``make_dataset(out, BuildConfig(...))`` runs in two stages on a process pool (``workers``, default 2):

1. per object: mesh (or reuse ``<object>/fem_mesh.npz``), write ``nominal.npz`` (surface + SDF samples);
2. per object (split into chunks when there are fewer objects than workers): assemble and factorise the
   P2 stiffness once, then for each BC one back-substitution, the reaction check, the deformed surface and
   its SDF samples, written atomically to ``<object>/bc_<NNN>.npz``.

A BC file that already exists and reads back is kept, so an interrupted build resumes where it stopped; the
manifest is written last (atomically) from the BC files. ``OUT/build.json`` records the settings; resuming
with other settings is refused.

Built-in boundary conditions (``bcs_per_object``, default 24, of which ``test_per_object`` are the test
split): BC k puts its contact patch (the surface nodes within ``patch_radius_m`` of a centre, on the same
side) at a centre drawn in the k-th of ``bcs_per_object`` slices along x of the tool's load region, on a face
whose normal is near ±``tool.contact_axis`` (so loads bend the blade rather than push in-plane). The force
direction is the inward normal plus a random tangential part (up to ``tangential_max``), and its magnitude is
chosen (the linear model scales exactly) so that the largest surface deflection equals a target drawn
log-uniformly from ``deflection_range`` × the tool length. The test BCs are k = 3, 9, 15, 21, ... (every
sixth): their contact patches are at locations no training BC uses (unseen contact formations).
"""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.dataset.mesh import MeshConfig, TetMesh
from virdo_est.dataset.sdf import SdfConfig, sample_sdf
from virdo_est.dataset.store import (
    FORMAT,
    MANIFEST,
    VERSION,
    Dataset,
    bc_filename,
    load_dataset,
    normalisation,
    read_npz,
    write_json_atomic,
    write_npz_atomic,
)
from virdo_est.dataset.tools import BUILTIN_TOOLS, MATERIALS, Tool, tool_from_tet_mesh, vertex_normals
from virdo_est.errors import DatasetError

QUICK_MESH_SIZE_M = 0.006
QUICK_SDF_POINTS = 5_000


@dataclass(frozen=True)
class LoadPlanConfig:
    """How the built-in boundary conditions are drawn."""

    deflection_range: tuple[float, float] = (0.02, 0.15)
    """Target max deflection as a fraction of the tool length (log-uniform between the two)."""
    patch_radius_m: float = 0.006
    """Radius of a contact patch, metres."""
    tangential_max: float = 0.3
    """Largest tangential share of the force direction (0 = purely normal)."""
    axis_alignment: float = 0.7
    """Patch centres need |n · contact_axis| >= this."""


@dataclass(frozen=True)
class BuildConfig:
    """Settings of a dataset build."""

    objects: tuple[str, ...] = tuple(BUILTIN_TOOLS)
    """Built-in tools to include (empty with a user mesh: only the user's tool)."""
    bcs_per_object: int = 24
    """Boundary conditions per built-in tool."""
    seed: int = 0
    """Seed of the load plan and the SDF sampling."""
    quick: bool = False
    """Coarse mesh (6 mm) and 5k SDF points: for tests and smoke runs."""
    workers: int = 2
    """Processes (1 = run in this process)."""
    nonlinear: str = "linear"
    """"linear", "neo-hookean" or "svk" (nonlinear: the force is sized with the linear model, then solved
    with the nonlinear one, so deflections come out somewhat below the targets)."""
    nonlinear_steps: int = 5
    """Load steps of the nonlinear solve."""
    mesh: MeshConfig = field(default_factory=MeshConfig)
    """Meshing settings (``quick`` overrides the size)."""
    sdf: SdfConfig = field(default_factory=SdfConfig)
    """SDF sampling (``quick`` overrides the count)."""
    plan: LoadPlanConfig = field(default_factory=LoadPlanConfig)
    """The built-in load plan."""
    mesh_file: str | None = None
    """A user's surface mesh (STL/OBJ/PLY) ..."""
    spec_file: str | None = None
    """... and its TOML spec (material, fixture, load cases)."""
    blends: int = 2
    """A user's tool: for each pair of its training loads of one kind (see :func:`blend_plan`), this many load
    cases that share a force between the two patches (weights j/(blends+1)); 0 = the spec's loads only."""

    def resolved_mesh(self) -> MeshConfig:
        """The meshing settings after ``quick``."""
        return dataclasses.replace(self.mesh, size_m=QUICK_MESH_SIZE_M) if self.quick else self.mesh

    def resolved_sdf(self) -> SdfConfig:
        """The SDF settings after ``quick``."""
        return dataclasses.replace(self.sdf, n_points=QUICK_SDF_POINTS) if self.quick else self.sdf

    def test_ids(self) -> set[int]:
        """BC indices of the built-in test split (every sixth, from 3)."""
        return set(range(3, self.bcs_per_object, 6))

    def fingerprint(self) -> dict[str, Any]:
        """Settings that must match for a resumed build (``blends`` only where there is a user's tool)."""
        fp: dict[str, Any] = {
            "bcs_per_object": self.bcs_per_object,
            "seed": self.seed,
            "quick": self.quick,
            "nonlinear": self.nonlinear,
            "mesh": dataclasses.asdict(self.resolved_mesh()),
            "sdf": {k: v for k, v in dataclasses.asdict(self.resolved_sdf()).items() if k != "threads"},
            "plan": dataclasses.asdict(self.plan),
        }
        if self.mesh_file is not None:
            fp["blends"] = self.blends
        return fp


def _validate(config: BuildConfig) -> None:
    unknown = [o for o in config.objects if o not in BUILTIN_TOOLS]
    if unknown:
        raise DatasetError(f"unknown built-in tool(s) {', '.join(unknown)}; known: {', '.join(BUILTIN_TOOLS)}")
    if len(set(config.objects)) != len(config.objects):
        raise DatasetError(f"an object is listed twice in {list(config.objects)}")
    if config.bcs_per_object < 1:
        raise DatasetError(f"bcs per object must be >= 1, got {config.bcs_per_object}")
    if config.workers < 1:
        raise DatasetError(f"workers must be >= 1, got {config.workers}")
    if isinstance(config.blends, bool) or not isinstance(config.blends, int) or not 0 <= config.blends <= 8:
        raise DatasetError(f"blends must be an integer from 0 to 8, got {config.blends!r}")
    if config.nonlinear not in ("linear", "neo-hookean", "svk"):
        raise DatasetError(f"nonlinear must be 'linear', 'neo-hookean' or 'svk', got {config.nonlinear!r}")
    if (config.mesh_file is None) != (config.spec_file is None):
        raise DatasetError("a user mesh needs both --mesh FILE and --spec FILE")
    lo, hi = config.plan.deflection_range
    if not 0 < lo <= hi:
        raise DatasetError(f"deflection_range must satisfy 0 < lo <= hi, got {config.plan.deflection_range}")
    if not config.objects and config.mesh_file is None:
        raise DatasetError("nothing to build: give built-in objects or --mesh FILE --spec FILE")


# --- per-object description that travels to the workers ------------------------------------------


@dataclass(frozen=True)
class _ObjectJob:
    name: str
    source: str  # "builtin" or "user"
    out: str
    config: BuildConfig


def _rng(seed: int, name: str, *extra: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode()), *extra])


def _user_spec(config: BuildConfig) -> Any:
    from virdo_est.dataset.spec import load_spec

    if config.spec_file is None or config.mesh_file is None:
        raise DatasetError("a user mesh needs both --mesh FILE and --spec FILE")
    return load_spec(config.spec_file, default_name=_safe_name(Path(config.mesh_file).stem))


def _safe_name(stem: str) -> str:
    out = "".join(c if c.isalnum() or c in "-_" else "_" for c in stem)
    return out or "user_tool"


def _make_tool(job: _ObjectJob, tet: TetMesh | None) -> Tool:
    """The job's tool; meshed now when ``tet`` is None."""
    cfg = job.config
    if job.source == "builtin":
        recipe = BUILTIN_TOOLS[job.name]
        if tet is None:
            from virdo_est.dataset.mesh import mesh_geometry

            tet = mesh_geometry(recipe.builder, cfg.resolved_mesh(), name=job.name)
        return tool_from_tet_mesh(
            job.name,
            tet,
            material=MATERIALS[recipe.material],
            fixture=recipe.fixture,
            load_region=recipe.load_region,
            contact_axis=recipe.contact_axis,
        )
    spec = _user_spec(cfg)
    if tet is None:
        from virdo_est.dataset.spec import user_tool

        return user_tool(cfg.mesh_file or "", dataclasses.replace(spec, mesh_size_m=_user_size(cfg, spec)))
    return tool_from_tet_mesh(spec.name, tet, material=spec.material, fixture=spec.fixture, contact_axis=None)


def _user_size(cfg: BuildConfig, spec: Any) -> float:
    return QUICK_MESH_SIZE_M if cfg.quick else float(spec.mesh_size_m)


def _mesh_path(job: _ObjectJob) -> Path:
    return Path(job.out) / job.name / "fem_mesh.npz"


def _load_tool(job: _ObjectJob) -> Tool:
    arr = read_npz(_mesh_path(job), ("nodes", "tets", "size_m", "min_quality"))
    tet = TetMesh(
        arr["nodes"].astype(np.float64),
        arr["tets"].astype(np.int64),
        float(arr["size_m"]),
        float(arr["min_quality"]),
    )
    return _make_tool(job, tet)


def _shape_arrays(
    vertices_m: NDArray[np.float64],
    faces: NDArray[np.int32],
    center: NDArray[np.float64],
    scale: float,
    *,
    rng: np.random.Generator,
    sdf: SdfConfig,
) -> dict[str, NDArray[Any]]:
    out: dict[str, NDArray[Any]] = {
        "surface_nodes": ((vertices_m - center) / scale).astype(np.float32),
        "surface_normals": vertex_normals(vertices_m, faces).astype(np.float32),
        "mesh_vertices_m": vertices_m.astype(np.float32),
        "mesh_faces": faces.astype(np.int32),
    }
    out.update(sample_sdf(vertices_m, faces, center_m=center, scale_m=scale, rng=rng, config=sdf))
    return out


def _stage_mesh(job: _ObjectJob) -> dict[str, Any]:
    """Stage 1: mesh the object (or reuse its mesh file) and write nominal.npz; returns its manifest entry."""
    cfg = job.config
    mpath = _mesh_path(job)
    if mpath.is_file():
        tool = _load_tool(job)
    else:
        tool = _make_tool(job, None)
        t = tool.tet_mesh
        write_npz_atomic(
            mpath,
            {
                "nodes": t.nodes,
                "tets": t.tets,
                "size_m": np.asarray(t.size_m, dtype=np.float64),
                "min_quality": np.asarray(t.min_quality, dtype=np.float64),
            },
        )
    surf = tool.surface_vertices_m
    center, scale = normalisation(surf)
    npath = Path(job.out) / job.name / "nominal.npz"
    if not _readable(npath):
        arrays = _shape_arrays(
            surf, tool.surface_faces, center, scale, rng=_rng(cfg.seed, job.name, 10**6), sdf=cfg.resolved_sdf()
        )
        write_npz_atomic(npath, arrays)
    desc = BUILTIN_TOOLS[job.name].description if job.source == "builtin" else f"user mesh {cfg.mesh_file}"
    return {
        "name": tool.name,
        "source": job.source,
        "description": desc,
        "center_m": center.tolist(),
        "scale_m": scale,
        "length_m": tool.length_m,
        "material": tool.material.to_dict(),
        "fixture_box_m": tool.fixture.to_list(),
        "mesh": {
            "size_m": tool.tet_mesh.size_m,
            "min_sicn": tool.tet_mesh.min_quality,
            "vertices": int(tool.tet_mesh.nodes.shape[0]),
            "tets": int(tool.tet_mesh.tets.shape[0]),
            "element": "P2 tetrahedron",
        },
        "surface_nodes": int(surf.shape[0]),
        "surface_faces": int(tool.surface_faces.shape[0]),
        "nominal_file": f"{tool.name}/nominal.npz",
    }


def _readable(path: Path) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return "surface_nodes" in z.files
    except (OSError, ValueError, EOFError, Exception):
        return False


# --- load plans -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedBC:
    """One boundary condition before solving: the patch (surface ids), the direction and the target."""

    bc: int
    split: str
    surface_ids: NDArray[np.int64]
    center_m: NDArray[np.float64]
    direction: NDArray[np.float64]
    """(3,) unit; for a user load case the force itself is given instead (``force_N``)."""
    target_deflection_m: float | None
    force_N: NDArray[np.float64] | None  # noqa: N815
    parts: tuple[tuple[NDArray[np.int64], NDArray[np.float64]], ...] = ()
    """A blended load case: (surface ids, force N) of each patch (``force_N`` is their sum); () otherwise."""
    blend_of: tuple[int, int, float] | None = None
    """A blended load case: (load a, load b, weight of a); None for a spec's or a built-in load."""


def plan_builtin(tool: Tool, config: BuildConfig) -> list[PlannedBC]:
    """The built-in BC plan of a tool (deterministic in ``config.seed`` and the tool name)."""
    pc = config.plan
    rng = _rng(config.seed, tool.name)
    surf = tool.surface_vertices_m
    normals = tool.surface_normals()
    free = ~tool.fixture.contains(surf)
    cand = free & tool.load_region.contains(surf)
    if tool.contact_axis is not None:
        cand &= np.abs(normals[:, tool.contact_axis]) >= pc.axis_alignment
    cand_ids = np.nonzero(cand)[0]
    if cand_ids.size == 0:
        raise DatasetError(f"{tool.name}: no surface node can carry a built-in contact (load region empty)")
    n = config.bcs_per_object
    x = surf[cand_ids, 0]
    edges = np.linspace(x.min(), x.max(), n + 1)
    lo, hi = np.log(pc.deflection_range[0]), np.log(pc.deflection_range[1])
    targets = np.exp(lo + (hi - lo) * (rng.permutation(n) + rng.random(n)) / n) * tool.length_m
    test = config.test_ids()
    plans: list[PlannedBC] = []
    for k in range(n):
        in_bin = cand_ids[(x >= edges[k]) & (x <= edges[k + 1])]
        pool = in_bin if in_bin.size else cand_ids
        c = int(pool[rng.integers(pool.size)])
        nc = normals[c]
        d = np.linalg.norm(surf - surf[c], axis=1)
        ids = np.nonzero((d <= pc.patch_radius_m) & free & (normals @ nc > 0.5))[0]
        if c not in ids:
            ids = np.unique(np.append(ids, c))
        t = rng.normal(size=3)
        t -= (t @ nc) * nc
        t /= max(float(np.linalg.norm(t)), 1e-12)
        direction = -nc + pc.tangential_max * rng.random() * t
        direction /= np.linalg.norm(direction)
        split = "test" if k in test else "train"
        plans.append(PlannedBC(k, split, ids.astype(np.int64), surf[c].copy(), direction, float(targets[k]), None))
    return plans


BLEND_MAX_ANGLE_DEG = 30.0
"""Two training loads are of one kind (and get blended) when their forces are within this angle."""


def blend_plan(spec: Any, blends: int) -> list[tuple[int, int, float]]:
    """The blended load cases of a user's spec: (load a, load b, weight of a), in BC order after its loads.

    A load shared between two patches is itself a load case, and with the linear model an exact one (the
    response is the weighted sum of the two responses): what a recording shows whenever a contact spans two
    of the spec's patches (an object under two tines) or moves from one to the next. Pairs: two *training*
    loads (a held-out load stays unseen) with non-zero forces within :data:`BLEND_MAX_ANGLE_DEG` of each other
    (one kind of load: pushes from one side) and boxes that do not overlap (an overlap is nearly one patch,
    already a spec load); at most two pairs per training load, the nearest box centres first, so the count
    grows linearly with the spec. Each pair gets ``blends`` cases, the force ``w F_a + (1 - w) F_b`` with
    ``w = j / (blends + 1)``, ``w F_a`` on a's patch and the rest on b's. Depends on the spec alone.
    (:func:`plan_user` adds one more per pair, split ``val``, at :func:`validation_weight`.)"""
    if blends <= 0:
        return []
    cos_max = float(np.cos(np.deg2rad(BLEND_MAX_ANGLE_DEG)))
    train = [k for k, ld in enumerate(spec.loads) if ld.split == "train" and np.linalg.norm(ld.force_N) > 0]
    n_train = sum(ld.split == "train" for ld in spec.loads)
    cand: list[tuple[float, int, int]] = []
    for i, a in enumerate(train):
        for b in train[i + 1:]:
            la, lb = spec.loads[a], spec.loads[b]
            fa, fb = np.asarray(la.force_N, dtype=np.float64), np.asarray(lb.force_N, dtype=np.float64)
            if fa @ fb < cos_max * np.linalg.norm(fa) * np.linalg.norm(fb):
                continue
            overlap = all(max(la.box.lo[d], lb.box.lo[d]) < min(la.box.hi[d], lb.box.hi[d]) for d in range(3))
            if overlap:
                continue
            ca = 0.5 * (np.asarray(la.box.lo) + np.asarray(la.box.hi))
            cb = 0.5 * (np.asarray(lb.box.lo) + np.asarray(lb.box.hi))
            cand.append((float(np.linalg.norm(ca - cb)), a, b))
    cand.sort()
    pairs = [(a, b) for _, a, b in cand[: 2 * n_train]]
    return [(a, b, j / (blends + 1)) for a, b in pairs for j in range(1, blends + 1)]


def validation_weight(blends: int) -> float:
    """The weight of a pair's validation blend: midway between its two central training weights (½ for 2)."""
    return ((blends + 1) // 2 + 0.5) / (blends + 1)


def blend_cases(spec: Any, blends: int) -> list[tuple[int, int, float, str]]:
    """Every blended BC of a user's spec, in BC order after its loads: (load a, load b, weight of a, split) —
    :func:`blend_plan`'s training cases, then one ``val`` case per pair at :func:`validation_weight`."""
    train = blend_plan(spec, blends)
    pairs = list(dict.fromkeys((a, b) for a, b, _ in train))
    wv = validation_weight(blends)
    return [(a, b, w, "train") for a, b, w in train] + [(a, b, wv, "val") for a, b in pairs]


def plan_user(tool: Tool, spec: Any, *, blends: int = 0) -> list[PlannedBC]:
    """One BC per ``[[load]]`` of the spec (its box's free surface nodes, its force), then the blended cases of
    :func:`blend_plan` (``blends`` per pair; training split), then one validation blend per pair (split ``val``:
    never trained on; early stopping of the deformation stage watches them, so that a small dataset is not
    trained into a deformation field that only fits its own load cases)."""
    surf = tool.surface_vertices_m
    free = ~tool.fixture.contains(surf)
    plans = []
    for k, ld in enumerate(spec.loads):
        inside = ld.box.contains(surf)
        ids = np.nonzero(inside & free)[0]
        if ids.size == 0:
            why = "only clamped nodes" if inside.any() else "no surface node"
            raise DatasetError(f"{spec.path}: [[load]] #{k} box {ld.box.to_list()} touches {why}")
        f = np.asarray(ld.force_N, dtype=np.float64)
        norm = float(np.linalg.norm(f))
        plans.append(PlannedBC(k, ld.split, ids, surf[ids].mean(axis=0), f / max(norm, 1e-300), None, f))
    for j, (a, b, w, split) in enumerate(blend_cases(spec, blends)):
        pa, pb = plans[a], plans[b]
        fa = w * np.asarray(pa.force_N, dtype=np.float64)
        fb = (1.0 - w) * np.asarray(pb.force_N, dtype=np.float64)
        f = fa + fb
        ids = np.unique(np.concatenate([pa.surface_ids, pb.surface_ids]))
        plans.append(PlannedBC(len(spec.loads) + j, split, ids, w * pa.center_m + (1.0 - w) * pb.center_m,
                               f / max(float(np.linalg.norm(f)), 1e-300), None, f,
                               parts=((pa.surface_ids, fa), (pb.surface_ids, fb)), blend_of=(a, b, w)))
    return plans


def _plans(job: _ObjectJob, tool: Tool) -> list[PlannedBC]:
    if job.source == "builtin":
        return plan_builtin(tool, job.config)
    return plan_user(tool, _user_spec(job.config), blends=job.config.blends)


# --- stage 2: solve -------------------------------------------------------------------------------


def _stage_solve(job: _ObjectJob, bcs: Sequence[int], progress: Any = None) -> list[dict[str, Any]]:
    """Stage 2: factorise once, then solve and write the listed BCs (existing readable files are kept)."""
    from virdo_est.dataset.fem import ElasticModel

    cfg = job.config
    tool = _load_tool(job)
    plans = {p.bc: p for p in _plans(job, tool)}
    center, scale = normalisation(tool.surface_vertices_m)
    todo = [b for b in bcs if not _readable(Path(job.out) / job.name / bc_filename(b))]
    model = ElasticModel(tool) if todo else None
    for b in bcs:
        path = Path(job.out) / job.name / bc_filename(b)
        if b in todo:
            assert model is not None
            _solve_one(model, plans[b], path, center=center, scale=scale, cfg=cfg, solver=_solver(job))
        if progress is not None:
            progress.put(1)
    return [_bc_record(job, plans[b], scale) for b in bcs]


def _solver(job: _ObjectJob) -> tuple[str, int]:
    """(material model, load steps) of a job: the build's, or a user spec's [solver] when the build is linear."""
    cfg = job.config
    if job.source == "user" and cfg.nonlinear == "linear":
        spec = _user_spec(cfg)
        return str(spec.solver), int(spec.steps)
    return cfg.nonlinear, cfg.nonlinear_steps


def _solve_one(
    model: Any,
    plan: PlannedBC,
    path: Path,
    *,
    center: NDArray[np.float64],
    scale: float,
    cfg: BuildConfig,
    solver: tuple[str, int],
) -> None:
    from virdo_est.dataset.fem import Load

    tool = model.tool
    if plan.force_N is not None:
        force = plan.force_N
    else:
        assert plan.target_deflection_m is not None
        unit = model.solve_nodes(plan.surface_ids, plan.direction)
        force = plan.direction * (plan.target_deflection_m / unit.max_deflection_m)
    loads = [Load(ids, f) for ids, f in plan.parts] if plan.parts else [Load(plan.surface_ids, force)]
    if solver[0] == "linear" or not np.any(force):
        sol = model.solve_loads(loads)
    else:
        sol = model.solve_nonlinear(loads, model=solver[0], steps=solver[1])
    deformed = sol.deformed_surface_m
    arrays = _shape_arrays(
        deformed,
        tool.surface_faces,
        center,
        scale,
        rng=_rng(cfg.seed, tool.name, plan.bc),
        sdf=cfg.resolved_sdf(),
    )
    arrays.update(
        {
            "contact_points": ((deformed[sol.loaded_surface_ids] - center) / scale).astype(np.float32),
            "contact_ids": sol.loaded_surface_ids.astype(np.int64),
            "load_N": sol.load_N.astype(np.float64),
            "reaction_N": sol.reaction_N.astype(np.float64),
            "reaction_moment_Nm": sol.reaction_moment_origin_Nm.astype(np.float64),
            "max_deflection_m": np.asarray(sol.max_deflection_m, dtype=np.float64),
            "contact_center_m": plan.center_m.astype(np.float64),
            "solve_time_s": np.asarray(sol.solve_time_s, dtype=np.float64),
            "equilibrium_error": np.asarray(sol.equilibrium_error, dtype=np.float64),
        }
    )
    write_npz_atomic(path, arrays)


def _bc_record(job: _ObjectJob, plan: PlannedBC, scale: float) -> dict[str, Any]:
    path = Path(job.out) / job.name / bc_filename(plan.bc)
    with np.load(path, allow_pickle=False) as z:
        load = z["load_N"].tolist()
        reaction = z["reaction_N"].tolist()
        defl = float(z["max_deflection_m"])
        n_contact = int(z["contact_ids"].shape[0])
        solve_s = float(z["solve_time_s"]) if "solve_time_s" in z.files else float("nan")
        eq = float(z["equilibrium_error"]) if "equilibrium_error" in z.files else float("nan")
    return {
        "object": job.name,
        "bc": plan.bc,
        "split": plan.split,
        "file": f"{job.name}/{bc_filename(plan.bc)}",
        "load_N": load,
        "reaction_N": reaction,
        "max_deflection_m": defl,
        "target_deflection_m": plan.target_deflection_m,
        "contact_center_m": plan.center_m.tolist(),
        "n_contact": n_contact,
        "solver": _solver(job)[0],
        "solve_time_s": solve_s,
        "equilibrium_error": eq,
        **({} if plan.blend_of is None else {"blend_of": {"loads": list(plan.blend_of[:2]),
                                                          "weight": plan.blend_of[2]}}),
    }


# --- orchestration --------------------------------------------------------------------------------


def _worker_init() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _check_build_file(out: Path, config: BuildConfig) -> None:
    bpath = out / "build.json"
    fp = json.loads(json.dumps(config.fingerprint()))  # tuples -> lists, as read back
    if bpath.is_file():
        try:
            old = json.loads(bpath.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"cannot read {bpath}: {exc}") from None
        if old.get("fingerprint") != fp:
            diff = sorted(k for k in fp if old.get("fingerprint", {}).get(k) != fp[k])
            raise DatasetError(
                f"{out} was built with other settings ({', '.join(diff)} differ); use a new directory to rebuild"
            )
    else:
        write_json_atomic(bpath, {"format": FORMAT + "-build", "fingerprint": fp})


def make_dataset(
    out: str | os.PathLike[str],
    config: BuildConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Build (or resume) the dataset directory ``out`` and return it loaded.

    ``progress(done, total)`` is called as BCs finish (the CLI passes a tqdm bar).
    """
    config = config or BuildConfig()
    _validate(config)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    jobs = [_ObjectJob(name, "builtin", str(root), config) for name in config.objects]
    if config.mesh_file is not None:
        spec = _user_spec(config)
        if spec.name in config.objects:
            raise DatasetError(f"the user tool's name {spec.name!r} clashes with a built-in object")
        jobs.append(_ObjectJob(spec.name, "user", str(root), config))
    _check_build_file(root, config)
    _remove_stale_temp_files(root, [j.name for j in jobs])
    n_bcs = {j.name: (config.bcs_per_object if j.source == "builtin" else _n_user_bcs(config)) for j in jobs}
    total = sum(n_bcs.values())
    workers = min(config.workers, max(1, total))
    # chunks: one per object, split further when there are fewer objects than workers
    n_chunks = max(1, -(-workers // len(jobs)))
    chunks: list[tuple[_ObjectJob, list[int]]] = []
    for j in sorted(jobs, key=lambda j: -n_bcs[j.name]):
        ids = list(range(n_bcs[j.name]))
        for c in range(n_chunks):
            part = ids[c::n_chunks]
            if part:
                chunks.append((j, part))
    done = 0
    if workers == 1:
        entries = [_stage_mesh(j) for j in jobs]

        class _Inline:
            def put(self, k: int) -> None:
                nonlocal done
                done += k
                if progress is not None:
                    progress(done, total)

        records = [r for j, part in chunks for r in _stage_solve(j, part, _Inline())]
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as pool:
            entries = [f.result() for f in [pool.submit(_stage_mesh, j) for j in jobs]]
            queue = manager.Queue()
            futures: list[Future[list[dict[str, Any]]]] = [pool.submit(_stage_solve, j, p, queue) for j, p in chunks]
            while True:
                finished = all(f.done() for f in futures)
                while not queue.empty():
                    done += queue.get()
                    if progress is not None:
                        progress(done, total)
                if finished:
                    break
                for f in futures:  # surface a worker's error at once, dropping the work not yet started
                    exc = f.exception() if f.done() else None
                    if exc is not None:
                        for g in futures:
                            g.cancel()
                        raise exc
                _sleep(0.2)
            records = [r for f in futures for r in f.result()]
    records.sort(key=lambda r: ([j.name for j in jobs].index(r["object"]), r["bc"]))
    _annotate_unseen(records)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "units": {
            "length": "m (arrays without the _m suffix are in the normalised frame)",
            "force": "N",
            "moment": "N m",
            "sdf": "normalised units (metres / scale_m), negative inside",
        },
        "frames": {
            "object": "the tool's frame, metres; built-in tools have the handle along +x from x = 0",
            "normalised": "x_norm = (x_m - center_m) / scale_m (per object, from the nominal shape)",
            "reaction_N": "force of the fixture on the tool, object frame (the model input u = -load_N)",
        },
        "objects": entries,
        "bcs": records,
        "split": {
            s: {e["name"]: [r["bc"] for r in records if r["object"] == e["name"] and r["split"] == s] for e in entries}
            for s in ("train", "test", "val")
        },
        "build": {
            **config.fingerprint(),
            "objects": [j.name for j in jobs],
            "mesh_file": config.mesh_file,
            "spec_file": config.spec_file,
        },
    }
    write_json_atomic(root / MANIFEST, manifest)
    return load_dataset(root)


def _n_user_bcs(config: BuildConfig) -> int:
    spec = _user_spec(config)
    return len(spec.loads) + len(blend_cases(spec, config.blends))


def _remove_stale_temp_files(root: Path, names: list[str]) -> None:
    """Delete the ``.<name>.*.tmp`` files an interrupted writer left behind (never a finished file)."""
    for d in [root, *(root / n for n in names)]:
        if d.is_dir():
            for p in d.glob(".*.tmp"):
                p.unlink(missing_ok=True)


def _sleep(seconds: float) -> None:
    import time

    time.sleep(seconds)


def _annotate_unseen(records: list[dict[str, Any]]) -> None:
    """Add ``nearest_train_contact_m`` to every test BC: how far its patch is from any training patch."""
    by_obj: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_obj.setdefault(r["object"], []).append(r)
    for recs in by_obj.values():
        train = np.array([r["contact_center_m"] for r in recs if r["split"] == "train"])
        for r in recs:
            if r["split"] == "test" and train.size:
                r["nearest_train_contact_m"] = float(
                    np.linalg.norm(train - np.asarray(r["contact_center_m"]), axis=1).min()
                )
