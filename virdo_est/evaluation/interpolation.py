"""Force-code interpolation (paper Fig. 6b, :func:`interpolate`): meshes decoded from codes blended
between two BCs of one object, a PNG strip and a JSON summary.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from virdo_est.errors import ConfigError
from virdo_est.evaluation.figures import _render_strip
from virdo_est.evaluation.inputs import DatasetLike, _array, _deform_params, _load_inputs, _model_index
from virdo_est.evaluation.results import write_json
from virdo_est.meshing import GridConfig, SurfaceMesh, evaluate_sdf_grid, marching_cubes, torch_sdf, write_ply

if TYPE_CHECKING:
    import torch

    from virdo_est.model import HypoParams, VirdoModel


@dataclass(frozen=True)
class InterpolationStep:
    """One decoded force code of an interpolation."""

    t: float
    """Blend parameter: z = (1 − t)·z_A + t·z_B (t < 0 or > 1: extrapolation)."""
    mesh_path: Path | None
    """The PLY written (metres, object frame); None when the SDF had no surface."""
    n_vertices: int
    """Vertices of the marching-cubes mesh."""
    mean_deflection_m: float
    """Mean ‖deformed_positions(p) − p‖ over the nominal surface nodes, metres."""
    max_deflection_m: float
    """Largest such deflection, metres."""


@dataclass(frozen=True)
class InterpolationResult:
    """What :func:`interpolate` wrote."""

    object: str
    bc_a: int
    bc_b: int
    steps: tuple[InterpolationStep, ...]
    png_path: Path
    json_path: Path

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "object": self.object,
            "bc_a": self.bc_a,
            "bc_b": self.bc_b,
            "frame": "object frame, metres",
            "png": str(self.png_path),
            "steps": [
                {
                    "t": s.t,
                    "mesh": None if s.mesh_path is None else str(s.mesh_path),
                    "n_vertices": s.n_vertices,
                    "mean_deflection_m": s.mean_deflection_m,
                    "max_deflection_m": s.max_deflection_m,
                }
                for s in self.steps
            ],
        }


def parse_bc_ref(dataset: DatasetLike, ref: str) -> Any:
    """The dataset BC named by ``ref``: ``"OBJECT:N"`` (or ``"N"`` when the dataset has a single object)."""
    text = str(ref).strip()
    name, sep, num = text.rpartition(":")
    if not sep:
        names = sorted({o.name for o in dataset.objects})
        if len(names) != 1:
            raise ConfigError(
                f"BC reference {ref!r}: write it as OBJECT:N (the dataset has objects {', '.join(names)})"
            )
        name, num = names[0], text
    try:
        n = int(num)
    except ValueError:
        raise ConfigError(f"BC reference {ref!r}: {num!r} is not a BC number (expected OBJECT:N)") from None
    for b in dataset.bcs:
        if b.object == name and int(b.bc) == n:
            return b
    raise ConfigError(f"BC reference {ref!r}: the dataset has no BC {n} of object {name!r}")


def interpolate(
    model: VirdoModel | str | os.PathLike[str],
    dataset: DatasetLike | str | os.PathLike[str],
    a: str,
    b: str,
    *,
    out_dir: str | os.PathLike[str],
    steps: int = 5,
    t_range: tuple[float, float] = (-0.5, 1.5),
    resolution: int = 192,
    grid: GridConfig | None = None,
) -> InterpolationResult:
    """Decode force codes blended between BCs ``a`` and ``b`` (``"OBJECT:N"``) of one object.

    z(t) = (1 − t)·z_A + t·z_B for ``steps`` evenly spaced t over ``t_range`` (default −0.5 … 1.5: one
    extrapolation either side, the BCs themselves at t = 0 and 1 when ``steps`` = 5, as in the paper's
    figure). Writes ``<out_dir>/interp_<object>_<A>_<B>_<i>.ply`` (metres, object frame), ``…_strip.png``
    and ``….json``; returns what was written.
    """
    import torch

    if steps < 2:
        raise ConfigError(f"interpolate: steps must be ≥ 2, got {steps}")
    lo, hi = float(t_range[0]), float(t_range[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ConfigError(f"interpolate: t_range must be finite and increasing, got {t_range!r}")
    model, ds = _load_inputs(model, dataset)
    model.eval()
    bc_a, bc_b = parse_bc_ref(ds, a), parse_bc_ref(ds, b)
    if bc_a.object != bc_b.object:
        raise ConfigError(
            f"interpolate: {a!r} and {b!r} belong to different objects ({bc_a.object!r}, {bc_b.object!r}); "
            "force codes are interpolated for one object"
        )
    obj = next(o for o in ds.objects if o.name == bc_a.object)
    idx = _model_index(model, obj.name)
    info = model.objects[idx]
    gcfg = replace(grid or GridConfig(), resolution=int(resolution))
    out = Path(out_dir)
    stem = f"interp_{obj.name}_{int(bc_a.bc)}_{int(bc_b.bc)}"
    nominal = obj.nominal()
    nodes = _array(nominal, "surface_nodes", f"dataset object {obj.name!r} nominal.npz", ndim=2, shape_tail=(3,))
    nodes_t = torch.from_numpy(np.ascontiguousarray(nodes, dtype=np.float32)).unsqueeze(0)
    with torch.no_grad():
        theta_o = model.object_params(torch.tensor([idx]))
        _, z_a, u_a = _deform_params(model, bc_a.arrays(), idx, f"dataset object {obj.name!r} bc {bc_a.bc}")
        _, z_b, u_b = _deform_params(model, bc_b.arrays(), idx, f"dataset object {obj.name!r} bc {bc_b.bc}")
        results: list[InterpolationStep] = []
        meshes_m: list[SurfaceMesh] = []
        for i, t in enumerate(np.linspace(lo, hi, steps)):
            z = (1.0 - float(t)) * z_a + float(t) * z_b
            u_t = (1.0 - float(t)) * u_a + float(t) * u_b
            theta_d, _, _ = _deform_params(model, {}, idx, "", z=z, u=u_t)

            def f(p: torch.Tensor, th_d: HypoParams = theta_d) -> torch.Tensor:
                return model.sdf_deformed(p.unsqueeze(0), theta_o, th_d)[0]

            mesh = marching_cubes(evaluate_sdf_grid(torch_sdf(f), gcfg))
            x, _ = model.deformed_positions(nodes_t, theta_d)
            defl = np.linalg.norm((x[0] - nodes_t[0]).numpy().astype(np.float64), axis=1) * info.scale_m
            path: Path | None = None
            mesh_m = mesh.to_metres(center_m=info.center_m, scale_m=info.scale_m)
            if not mesh.is_empty:
                path = write_ply(
                    out / f"{stem}_{i}.ply",
                    mesh_m,
                    comment=f"virdo-est interpolation t={float(t):.4f}, object frame, metres",
                )
            meshes_m.append(mesh_m)
            results.append(
                InterpolationStep(
                    t=float(t),
                    mesh_path=path,
                    n_vertices=len(mesh.vertices),
                    mean_deflection_m=float(defl.mean()),
                    max_deflection_m=float(defl.max()),
                )
            )
    png = _render_strip(
        meshes_m,
        [s.t for s in results],
        out / f"{stem}_strip.png",
        title=f"{obj.name}: force code from BC {bc_a.bc} (t=0) to BC {bc_b.bc} (t=1)",
    )
    res = InterpolationResult(
        object=obj.name,
        bc_a=int(bc_a.bc),
        bc_b=int(bc_b.bc),
        steps=tuple(results),
        png_path=png,
        json_path=out / f"{stem}.json",
    )
    write_json(res.json_path, res.to_json_dict())
    return res
