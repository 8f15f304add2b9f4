"""The tool of a simulated session and its contact load: FEM load stations along a path (a built-in tool) or at a
user's load cases, and the load's time profile (see :mod:`replay.simulate`)."""

# ruff: noqa: N815  (unit suffixes: force_N, as in docs/interfaces.md)
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from replay.simulate.config import F64, SessionConfig, SimulationError
from virdo_est.errors import ConfigError


@dataclass(frozen=True)
class ContactLoad:
    """Stations and the time profile of the contact load."""

    station_ids: list[npt.NDArray[np.int64]]
    """Surface-node indices of each station's patch."""
    station_points: F64
    """(K, 3) nominal patch centroids, tool frame."""
    responses: F64
    """(K, 3, S, 3) surface displacement per unit force along x, y, z at each station, m/N."""
    reactions: F64
    """(K, 3, 3) FEM fixture reaction per unit force: reactions[k, :, c] for a unit force along c."""
    reaction_moments: F64
    """(K, 3, 3) FEM reaction moment about the object origin per unit force (tool frame axes)."""
    direction: F64
    peak_N: float
    t_static: float
    t_ramp: float
    t_move: float
    t_release: float
    station_forces: F64 | None = None
    """(K, 3) a user's tool: the force each station carries at full load (its load case's), tool frame; None: the
    built-in path (one ``direction`` × ``peak_N`` everywhere)."""
    station_cases: tuple[int, ...] = ()
    """A user's tool: the load case (spec ``[[load]]`` index / dataset BC) of each station."""

    def parts(self, mag: float, s: float) -> list[tuple[int, float, F64]]:
        """(station, weight, force (3,) N on that station's patch) of the load at magnitude ``mag`` (N; a
        fraction of full load for a user's tool) and station coordinate ``s``."""
        ws = self.weights(s)
        if self.station_forces is None:
            f = mag * self.direction
            return [(k, w, w * f) for k, w in ws]
        return [(k, w, (mag * w) * self.station_forces[k]) for k, w in ws]

    def at(self, tau: npt.NDArray[np.float64]) -> tuple[F64, F64]:
        """Load magnitude (n,) N and station coordinate s (n,) in [0, K-1] at normalised times tau (n,)."""
        tau = np.asarray(tau, dtype=np.float64)
        K = len(self.station_ids)

        def smooth(x: F64) -> F64:
            x = np.clip(x, 0.0, 1.0)
            out: F64 = x * x * (3.0 - 2.0 * x)
            return out

        up = smooth((tau - self.t_static) / (self.t_ramp - self.t_static))
        down = 1.0 - smooth((tau - self.t_move) / (self.t_release - self.t_move))
        mag = self.peak_N * np.minimum(up, down)
        mag = np.where(tau < self.t_static, 0.0, mag)
        if self.t_move > self.t_ramp:
            s = smooth((tau - self.t_ramp) / (self.t_move - self.t_ramp)) * (K - 1)
        else:
            s = np.where(tau >= self.t_ramp, float(K - 1), 0.0)
        return mag, s

    def weights(self, s: float) -> list[tuple[int, float]]:
        """The (station, weight) pairs that share the load at station coordinate s."""
        K = len(self.station_ids)
        k = min(int(np.floor(s)), K - 1)
        a = s - k
        if k >= K - 1 or a <= 0.0:
            return [(k, 1.0)]
        return [(k, 1.0 - a), (k + 1, a)]



def _phase_times(cfg: SessionConfig) -> tuple[float, float, float, float]:
    """(t_static, t_ramp, t_move, t_release): the ends of the load's phases as fractions of the session."""
    ld = cfg.load
    n = cfg.frames
    duration_s = n / cfg.camera.rate_hz
    static = ld.static_frac if ld.static_s is None else ld.static_s / duration_s
    ramp = ld.ramp_frac if ld.ramp_s is None else ld.ramp_s / duration_s
    t_static = max(static, (ld.min_static_frames - 0.5) / n)
    t_ramp = t_static + ramp
    t_move = t_ramp + ld.move_frac
    t_release = t_move + ld.release_frac
    if t_release > 1.0 + 1e-9:
        raise ConfigError(
            f"with {n} frames ({duration_s:.2f} s) the {ld.min_static_frames} static frames and the load phases "
            f"(static {t_static * duration_s:.2f} s, ramp {ramp * duration_s:.2f} s, move "
            f"{ld.move_frac * duration_s:.2f} s, release {ld.release_frac * duration_s:.2f} s) do not fit; use more "
            "frames or shorter phases"
        )
    return t_static, t_ramp, t_move, t_release


def _station_basis(solver: Any, V0: F64, station_ids: list[npt.NDArray[np.int64]]) -> tuple[F64, F64, F64, F64]:
    """Unit-force solves at each station: surface responses (K, 3, S, 3), reactions (K, 3, 3), reaction moments
    about the origin (K, 3, 3), patch centroids (K, 3)."""
    from virdo_est.dataset.fem import Load

    K = len(station_ids)
    loads = [Load(ids, np.eye(3)[c]) for ids in station_ids for c in range(3)]
    sols = solver.solve_batch(loads)
    S = V0.shape[0]
    responses = np.stack([s.surface_displacement_m for s in sols]).reshape(K, 3, S, 3)
    reactions = np.stack([s.reaction_N for s in sols]).reshape(K, 3, 3).transpose(0, 2, 1)
    moments = np.stack([s.reaction_moment_origin_Nm for s in sols]).reshape(K, 3, 3).transpose(0, 2, 1)
    points = np.stack([V0[ids].mean(axis=0) for ids in station_ids])
    return responses, reactions, moments, points


@dataclass(frozen=True)
class LoadCase:
    """A load case of a user's tool: its index, patch (surface-node ids), force (3,) N (tool frame), split."""

    index: int
    ids: npt.NDArray[np.int64]
    force_N: F64
    split: str


def _default_cases(cases: list[LoadCase], tool: Any) -> list[LoadCase]:
    """The training cases of the largest group within 30° of one direction, ordered out from the fixture."""
    pool = [c for c in cases if c.split == "train" and np.linalg.norm(c.force_N) > 0] or [
        c for c in cases if np.linalg.norm(c.force_N) > 0
    ]
    if not pool:
        raise SimulationError(f"every load case of {tool.name!r} has a zero force: nothing to load the session with")
    d = np.stack([c.force_N / np.linalg.norm(c.force_N) for c in pool])
    near = d @ d.T >= np.cos(np.deg2rad(30.0))
    best = int(np.argmax(near.sum(axis=1)))  # ties: the first
    group = [c for c, keep in zip(pool, near[best], strict=True) if keep]
    V0 = tool.surface_vertices_m
    held = tool.fixture.contains(V0)
    grip = V0[held].mean(axis=0) if held.any() else V0.mean(axis=0)
    return sorted(group, key=lambda c: (float(np.linalg.norm(V0[c.ids].mean(axis=0) - grip)), c.index))


def make_user_load(cfg: SessionConfig, tool: Any, solver: Any, cases: list[LoadCase]) -> ContactLoad:
    """Stations at the chosen load cases' patches, each with its case's force."""
    ld = cfg.load
    if ld.spec_loads is not None:
        by_index = {c.index: c for c in cases}
        bad = [k for k in ld.spec_loads if k not in by_index]
        if bad:
            raise ConfigError(
                f"load.spec_loads: {tool.name!r} has no load case {bad[0]} (its cases are {sorted(by_index)})"
            )
        chosen = [by_index[k] for k in ld.spec_loads]
    else:
        chosen = _default_cases(cases, tool)
    forces = np.stack([np.asarray(c.force_N, dtype=np.float64) for c in chosen])
    if ld.peak_force_N is not None:
        norms = np.linalg.norm(forces, axis=1)
        if np.any(norms == 0):
            raise ConfigError("load.peak_force_N cannot scale a load case whose force is zero")
        forces = forces * (float(ld.peak_force_N) / norms)[:, None]
    station_ids = [c.ids.astype(np.int64) for c in chosen]
    responses, reactions, moments, points = _station_basis(solver, tool.surface_vertices_m, station_ids)
    t_static, t_ramp, t_move, t_release = _phase_times(cfg)
    mean_dir = forces.sum(axis=0)
    norm = float(np.linalg.norm(mean_dir))
    direction = mean_dir / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    return ContactLoad(
        station_ids, points, responses, reactions, moments, direction, 1.0, t_static, t_ramp, t_move, t_release,
        station_forces=forces, station_cases=tuple(c.index for c in chosen),
    )


def make_load(cfg: SessionConfig, tool: Any, solver: Any) -> ContactLoad:
    ld = cfg.load
    V0 = tool.surface_vertices_m
    normals = tool.surface_normals()
    region = tool.load_region
    direction = np.asarray(ld.direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    lo, hi = np.asarray(region.lo), np.asarray(region.hi)
    K = ld.stations
    fr = np.linspace(ld.path_start_frac, ld.path_end_frac, K) if K > 1 else np.array([ld.path_end_frac])
    xs = lo[0] + fr * (hi[0] - lo[0])
    yc = 0.5 * (lo[1] + hi[1])
    ys = yc + ld.lateral_amplitude_m * np.sin(np.pi * (np.arange(K) / max(K - 1, 1)))
    clamped = tool.fixture.contains(V0)
    station_ids: list[npt.NDArray[np.int64]] = []
    # the loaded side: outward normals against the push direction (the tool's underside for +z)
    facing = normals @ direction < -0.5
    for k in range(K):
        r = ld.patch_radius_m
        ids = np.zeros(0, dtype=np.int64)
        for _ in range(4):
            d = np.hypot(V0[:, 0] - xs[k], V0[:, 1] - ys[k])
            ids = np.nonzero((d <= r) & facing & ~clamped)[0]
            if ids.size >= 3:
                break
            r *= 1.6
        if ids.size == 0:
            raise SimulationError(
                f"no surface node of {tool.name!r} faces the load near x={xs[k]:.3f} "
                f"y={ys[k]:.3f} m (load station {k}); change load.direction or the path"
            )
        # keep the lowest layer along the push direction (a shell has two faces within the radius)
        h = V0[ids] @ direction
        ids = ids[h <= h.min() + 0.004]
        station_ids.append(ids.astype(np.int64))
    responses, reactions, moments, points = _station_basis(solver, V0, station_ids)
    if ld.peak_force_N is not None:
        peak = float(ld.peak_force_N)
    else:
        per_newton = max(
            float(np.linalg.norm(np.einsum("c,csk->sk", direction, responses[k]), axis=1).max()) for k in range(K)
        )
        peak = ld.max_deflection_frac * tool.length_m / max(per_newton, 1e-12)
    t_static, t_ramp, t_move, t_release = _phase_times(cfg)
    return ContactLoad(
        station_ids, points, responses, reactions, moments, direction, peak, t_static, t_ramp, t_move, t_release
    )


def user_tool_and_cases(cfg: SessionConfig) -> tuple[Any, list[LoadCase]]:
    """A user's tool (mesh + spec, or a dataset's object) and its load cases."""
    from virdo_est.dataset.tools import Box, tool_from_tet_mesh

    if cfg.dataset is not None:
        from virdo_est.dataset.mesh import TetMesh
        from virdo_est.dataset.store import load_dataset, read_npz
        from virdo_est.errors import DatasetError

        ds = load_dataset(cfg.dataset)
        entry = ds.object(cfg.object)
        box = entry.meta.get("fixture_box_m")
        if box is None:
            raise DatasetError(f"{ds.path}: object {entry.name!r} has no fixture_box_m in the manifest (rebuild it)")
        mpath = ds.path / entry.name / "fem_mesh.npz"
        if not mpath.is_file():
            raise DatasetError(f"missing dataset file {mpath} (the FEM mesh of {entry.name!r})")
        arr = read_npz(mpath, ("nodes", "tets", "size_m", "min_quality"))
        tet = TetMesh(arr["nodes"].astype(np.float64), arr["tets"].astype(np.int64), float(arr["size_m"]),
                      float(arr["min_quality"]))
        tool = tool_from_tet_mesh(entry.name, tet, material=entry.material,
                                  fixture=Box.from_list(box, what=f"{ds.path}: {entry.name}.fixture_box_m"))
        S = tool.surface_vertices_m.shape[0]
        cases = []
        for b in ds.bcs:
            if b.object != entry.name or "blend_of" in b.meta:  # a blend is two of the spec's cases at once
                continue
            with np.load(b.path, allow_pickle=False) as z:
                if "contact_ids" not in z.files:
                    raise DatasetError(f"{b.path}: no contact_ids array")
                ids = np.asarray(z["contact_ids"], dtype=np.int64)
            if ids.size == 0 or ids.min() < 0 or ids.max() >= S:
                raise DatasetError(f"{b.path}: contact_ids do not index the {S} surface nodes of {mpath}")
            cases.append(LoadCase(b.bc, ids, np.asarray(b.load_N, dtype=np.float64), b.split))
        if not cases:
            raise DatasetError(f"{ds.path}: object {entry.name!r} has no boundary condition")
        return tool, cases
    from dataclasses import replace as _replace

    from virdo_est.dataset.build import _safe_name, plan_user
    from virdo_est.dataset.spec import load_spec, user_tool

    assert cfg.mesh_file is not None
    assert cfg.spec_file is not None
    spec = load_spec(cfg.spec_file, default_name=_safe_name(Path(cfg.mesh_file).stem))
    tool = user_tool(cfg.mesh_file, _replace(spec, mesh_size_m=cfg.mesh_size_m))
    plans = plan_user(tool, spec)
    return tool, [LoadCase(p.bc, p.surface_ids.astype(np.int64), np.asarray(p.force_N, dtype=np.float64), p.split)
                  for p in plans]
