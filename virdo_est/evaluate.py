"""Table I of the VIRDO paper for a model on a dataset split, and force-code interpolation (paper Fig. 6b).

:func:`evaluate` reconstructs every nominal shape (one per object) and every deformed shape of the split
(one per boundary condition, BC) and computes, per shape, the metrics of :mod:`virdo_est.metrics`:

- ``cd`` (bidirectional mean squared Chamfer distance, the paper's formula) and ``cd_one_sided`` (the public
  notebook's GT → reconstruction variant), normalised frame, between ``n_recon_points`` points sampled on the
  marching-cubes surface of the SDF grid (:mod:`virdo_est.meshing`, ``resolution``³ over ``[-1, 1]³``) and the
  ground-truth surface points; ``cd_m2`` = ``cd × scale_m²``;
- ``l1_surface`` / ``l1_off``: mean ``|s − s*|`` over the file's on-surface / off-surface query points, and
  ``l1_surface_m`` / ``l1_off_m`` = ``× scale_m`` (metres);
- deformed shapes only: ``correspondence_err_m``, the mean ‖``deformed_positions``(nominal surface node) −
  true deformed node‖ in metres, using the dataset's node correspondence (row i of ``surface_nodes`` in
  ``nominal.npz`` and in the BC file is the same FEM node).

The blocks ``nominal`` and ``deformed`` are means over shapes (the paper averages per shape); values are
unscaled (the paper's ×10³ is for tables only, see :meth:`EvaluationResult.table`). The deformed shapes use
the BC's contact set Q (``contact_points``) and fixture reaction u (``reaction_N``) as the model inputs, i.e.
the trained (train split) or unseen (test split) contact formations. The nominal block is the same in both
splits: the dataset has one nominal shape per object, which the model was trained on.

A deviation from the public notebook, stated: its one-sided CD divides the sum by a fixed 5,600; here every CD
is a true mean over the points it sums (see :mod:`virdo_est.metrics`). The notebook's sampling (a random 5,600
marching-cubes vertices, seed 300) is the default; ``sample_mode="area"`` samples the surface uniformly.

:func:`interpolate` decodes force codes ``z(t) = (1 − t)·z_A + t·z_B`` between (and beyond) two BCs A and B
of the same object, writes one mesh per ``t`` (PLY, metres, object frame), a PNG strip (two orthographic views
per ``t``) and a JSON summary with the deflection of each code.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from virdo_est.errors import ConfigError, DatasetError
from virdo_est.files import atomic_write, atomic_write_figure
from virdo_est.meshing import (
    GridConfig,
    SurfaceMesh,
    evaluate_sdf_grid,
    marching_cubes,
    sample_surface,
    torch_sdf,
    write_ply,
)
from virdo_est.metrics import ShapeMetrics, correspondence_error, mean_metrics, shape_metrics

if TYPE_CHECKING:
    import torch

    from virdo_est.model import HypoParams, VirdoModel

__all__ = [
    "EvaluateConfig",
    "EvaluationResult",
    "InterpolationResult",
    "ShapeResult",
    "evaluate",
    "interpolate",
    "parse_bc_ref",
]

Split = Literal["train", "test"]


# --------------------------------------------------------------------------------------------- dataset view
class ObjectLike(Protocol):
    """What evaluation reads of a dataset object (``virdo_est.dataset.ObjectEntry``)."""

    name: str
    center_m: Any
    scale_m: float

    def nominal(self) -> Mapping[str, np.ndarray]: ...


class BCLike(Protocol):
    """What evaluation reads of a dataset BC (``virdo_est.dataset.BCEntry``)."""

    object: str
    bc: int
    split: str

    def arrays(self) -> Mapping[str, np.ndarray]: ...


class DatasetLike(Protocol):
    """What evaluation reads of a dataset (``virdo_est.dataset.Dataset``)."""

    @property
    def objects(self) -> Sequence[Any]: ...

    @property
    def bcs(self) -> Sequence[Any]: ...


# --------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class EvaluateConfig:
    """How :func:`evaluate` reconstructs and compares shapes."""

    grid: GridConfig = field(default_factory=GridConfig)
    """The SDF grid (resolution 256 by default, the paper's 400 as an option; narrow-band evaluation)."""
    n_recon_points: int = 5600
    """Points taken on each reconstructed surface for the Chamfer distances (the paper: 5.6k)."""
    n_gt_points: int | None = None
    """Ground-truth surface points per shape (a random subset); None: all of them."""
    gt_source: Literal["on_surface_queries", "surface_nodes"] = "on_surface_queries"
    """Ground-truth surface points: the file's on-surface query points (the paper's gt == 0 set) or its FEM
    ``surface_nodes``; the first falls back to the second when a file has no on-surface query point."""
    sample_mode: Literal["vertices", "area"] = "vertices"
    """How reconstruction points are taken: random marching-cubes vertices (the notebook) or area-uniform."""
    mc_method: Literal["skimage", "open3d"] = "skimage"
    """Marching-cubes implementation (same mesh; Open3D is faster)."""
    seed: int = 300
    """Seed of the point sampling (the notebook uses 300); each shape draws from its own stream."""
    query_chunk: int = 1 << 16
    """Query points per model call for the L1 metrics."""
    correspondence_tol: float = 1e-6
    """Residual tolerance of ``deformed_positions`` (normalised units)."""
    correspondence_max_iter: int = 50
    """Newton iterations of ``deformed_positions``."""
    normalisation_rtol: float = 1e-3
    """Largest difference allowed between the model's and the dataset's center_m / scale_m, as a fraction of
    scale_m (the metrics use the dataset's frame; 1e-3 biases a CD by < 1e-6 normalised units², and admits
    the ~3e-4 the spoon's centre moves between the quick and the full mesh)."""

    def __post_init__(self) -> None:
        if self.n_recon_points < 1:
            raise ConfigError(f"evaluate: n_recon_points must be ≥ 1, got {self.n_recon_points!r}")
        if self.n_gt_points is not None and self.n_gt_points < 1:
            raise ConfigError(f"evaluate: n_gt_points must be ≥ 1 or None, got {self.n_gt_points!r}")
        if self.gt_source not in ("on_surface_queries", "surface_nodes"):
            raise ConfigError(f"evaluate: unknown gt_source {self.gt_source!r}")
        if self.sample_mode not in ("vertices", "area"):
            raise ConfigError(f"evaluate: unknown sample_mode {self.sample_mode!r}")
        if self.mc_method not in ("skimage", "open3d"):
            raise ConfigError(f"evaluate: unknown mc_method {self.mc_method!r}")


# --------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class ShapeResult:
    """The metrics of one reconstructed shape."""

    object: str
    """Object name."""
    bc: int | None
    """BC number; None for the nominal shape."""
    metrics: ShapeMetrics
    """Its Table I metrics (``cd*`` None when the reconstruction had no surface)."""
    n_recon_vertices: int
    """Vertices of the marching-cubes mesh (0: no surface)."""
    n_gt_points: int
    """Ground-truth surface points compared against."""
    n_grid_evaluations: int
    """SDF evaluations spent on the grid (``resolution³`` without narrow band)."""
    correspondence_failed: int | None
    """Nominal nodes for which ``deformed_positions`` did not converge (None for nominal shapes)."""
    seconds: float
    """Wall time for this shape."""

    def to_dict(self) -> dict[str, Any]:
        """``{"object", "bc", <metric>: value, …}`` (the issue's ``per_bc`` entry) plus diagnostics."""
        out: dict[str, Any] = {"object": self.object, "bc": self.bc}
        out.update(self.metrics.to_dict(with_correspondence=self.bc is not None))
        out["surface_found"] = self.n_recon_vertices > 0
        out["n_recon_vertices"] = self.n_recon_vertices
        out["n_gt_points"] = self.n_gt_points
        if self.correspondence_failed is not None:
            out["correspondence_failed"] = self.correspondence_failed
        return out


@dataclass(frozen=True)
class TipDeflection:
    """One BC's tip (the surface node farthest along +x of the nominal shape), metres, object frame.

    ``true_m``: the FEM's tip deflection (3,); ``model_m``: the model's (nominal tip mapped through
    ``deformed_positions`` with the BC's contact set and force); ``rest_m``: the model's with the same
    contact set at zero force (the bend at rest; 0 for an elastic tool)."""

    object: str
    bc: int
    true_m: np.ndarray
    model_m: np.ndarray
    rest_m: np.ndarray

    @property
    def error_m(self) -> float:
        return float(np.linalg.norm(self.model_m - self.true_m))


def summarise_deflections(items: Sequence[TipDeflection]) -> dict[str, float]:
    """Means over ``items`` in mm: ``tip_error_mm``, ``tip_true_mm`` (|true tip deflection|),
    ``tip_error_frac`` (mean error / mean true deflection: a ratio of means, robust to BCs that barely move the
    tip), ``bend_at_rest_mm`` (mean |model tip deflection at zero force|) and ``bend_at_rest_max_mm``."""
    if not items:
        return {}
    err = np.array([d.error_m for d in items]) * 1e3
    true = np.array([float(np.linalg.norm(d.true_m)) for d in items]) * 1e3
    rest = np.array([float(np.linalg.norm(d.rest_m)) for d in items]) * 1e3
    return {
        "bcs": float(len(items)),
        "tip_error_mm": float(err.mean()),
        "tip_true_mm": float(true.mean()),
        "tip_error_frac": float(err.mean() / true.mean()) if true.mean() > 0 else math.nan,
        "bend_at_rest_mm": float(rest.mean()),
        "bend_at_rest_max_mm": float(rest.max()),
    }


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate` returns; :meth:`to_json_dict` gives the issue's JSON layout."""

    split: str
    resolution: int
    nominal: ShapeMetrics
    """Mean over the objects' nominal shapes (no ``correspondence_err_m``)."""
    deformed: ShapeMetrics
    """Mean over the split's BCs (with ``correspondence_err_m``)."""
    per_bc: tuple[ShapeResult, ...]
    per_object: tuple[ShapeResult, ...]
    """The nominal shape of each object."""
    seconds: float
    """Total wall time."""
    config: EvaluateConfig
    deflections: tuple[TipDeflection, ...] = ()
    """Tip deflection of each BC of the split: the model's against the FEM's, and the model's bend at zero load."""
    notes: tuple[str, ...] = ()
    """Problems of the model itself (degenerate force normalisation or contact-feature statistics)."""

    def deflection_summary(self) -> dict[str, Any]:
        """``{"overall": {...}, "per_object": {name: {...}}}`` of :func:`summarise_deflections`."""
        per: dict[str, list[TipDeflection]] = {}
        for d in self.deflections:
            per.setdefault(d.object, []).append(d)
        return {"overall": summarise_deflections(self.deflections),
                "per_object": {k: summarise_deflections(v) for k, v in per.items()}}

    @property
    def n_no_surface(self) -> int:
        """Shapes whose SDF grid had no zero crossing (left out of the Chamfer means)."""
        return sum(r.n_recon_vertices == 0 for r in (*self.per_bc, *self.per_object))

    def to_json_dict(self) -> dict[str, Any]:
        """``{"split", "resolution", "nominal": {…}, "deformed": {…}, "per_bc": […], …}`` (JSON-ready)."""
        return {
            "split": self.split,
            "resolution": self.resolution,
            "nominal": self.nominal.to_dict(with_correspondence=False),
            "deformed": self.deformed.to_dict(with_correspondence=True),
            "per_bc": [r.to_dict() for r in self.per_bc],
            "per_object": [r.to_dict() for r in self.per_object],
            "counts": {
                "objects": len(self.per_object),
                "bcs": len(self.per_bc),
                "no_surface": self.n_no_surface,
            },
            "seconds": round(self.seconds, 3),
            "config": _config_dict(self.config),
            "deflection": self.deflection_summary(),
            "model_notes": list(self.notes),
        }

    def table(self) -> str:
        """A plain-text Table I (values ×10³, as the paper prints them; correspondence in mm)."""
        cols = ["cd", "cd_one_sided", "cd_m2", "l1_surface", "l1_off", "l1_surface_m", "l1_off_m"]
        head = f"{'(x1e3)':<16}" + "".join(f"{c:>14}" for c in cols) + f"{'corr_mm':>10}"
        lines = [
            f"split {self.split}, resolution {self.resolution}, {len(self.per_object)} objects, "
            f"{len(self.per_bc)} BCs, {self.seconds:.1f} s"
            + (f", {self.n_no_surface} shape(s) without surface" if self.n_no_surface else ""),
            head,
        ]
        for name, m in (("nominal", self.nominal), ("deformed", self.deformed)):
            d = m.to_dict(with_correspondence=True)
            row = f"{name:<16}" + "".join(_fmt(d[c], 1e3, 14) for c in cols)
            row += _fmt(d.get("correspondence_err_m"), 1e3, 10)
            lines.append(row)
        summ = self.deflection_summary()
        if summ["overall"]:
            lines.append(f"{'tip deflection':<16}{'error mm':>10}{'true mm':>10}{'error %':>10}{'rest mm':>10}"
                         f"{'rest max':>10}")
            for name, d in (("all", summ["overall"]), *sorted(summ["per_object"].items())):
                lines.append(f"{name:<16}{d['tip_error_mm']:>10.3f}{d['tip_true_mm']:>10.3f}"
                             f"{100 * d['tip_error_frac']:>10.1f}{d['bend_at_rest_mm']:>10.3f}"
                             f"{d['bend_at_rest_max_mm']:>10.3f}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _fmt(v: float | None, scale: float, width: int) -> str:
    return f"{'—':>{width}}" if v is None else f"{v * scale:>{width}.4f}"


def _config_dict(cfg: EvaluateConfig) -> dict[str, Any]:
    return asdict(cfg)


# --------------------------------------------------------------------------------------------- helpers
def _load_inputs(model: Any, dataset: Any) -> tuple[VirdoModel, DatasetLike]:
    if isinstance(model, str | os.PathLike):
        from virdo_est.model import load_model

        model = load_model(model)
    if isinstance(dataset, str | os.PathLike):
        from virdo_est.dataset import load_dataset

        dataset = load_dataset(dataset)
    return model, dataset


def _array(
    arrays: Mapping[str, np.ndarray],
    key: str,
    where: str,
    *,
    shape_tail: tuple[int, ...] | None = None,
    ndim: int | None = None,
) -> np.ndarray:
    if key not in arrays:
        raise DatasetError(f"{where}: array {key!r} is missing")
    a = np.asarray(arrays[key])
    if ndim is not None and a.ndim != ndim:
        raise DatasetError(f"{where}: array {key!r} must have {ndim} dimension(s), got shape {a.shape}")
    if shape_tail is not None and tuple(a.shape[-len(shape_tail) :]) != shape_tail:
        raise DatasetError(f"{where}: array {key!r} must end in {shape_tail}, got shape {a.shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise DatasetError(f"{where}: array {key!r} holds NaN or infinite values")
    return a


def _queries(arrays: Mapping[str, np.ndarray], where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = _array(arrays, "query_points", where, ndim=2, shape_tail=(3,))
    s = _array(arrays, "query_sdf", where, ndim=1)
    on = _array(arrays, "query_on_surface", where, ndim=1)
    if not (len(q) == len(s) == len(on)):
        raise DatasetError(
            f"{where}: query_points, query_sdf and query_on_surface differ in length ({len(q)}, {len(s)}, {len(on)})"
        )
    if on.dtype != np.bool_:
        raise DatasetError(f"{where}: query_on_surface must be bool, got {on.dtype}")
    return q.astype(np.float32), s.astype(np.float64), on


def _gt_points(
    arrays: Mapping[str, np.ndarray], where: str, cfg: EvaluateConfig, rng: np.random.Generator
) -> np.ndarray:
    pts: np.ndarray | None = None
    if cfg.gt_source == "on_surface_queries":
        q, _, on = _queries(arrays, where)
        if on.any():
            pts = q[on]
    if pts is None:
        pts = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
    if len(pts) == 0:
        raise DatasetError(f"{where}: no ground-truth surface points")
    if cfg.n_gt_points is not None and len(pts) > cfg.n_gt_points:
        pts = pts[np.sort(rng.choice(len(pts), size=cfg.n_gt_points, replace=False))]
    return np.asarray(pts, dtype=np.float64)


def _check_normalisation(model: VirdoModel, obj: Any, idx: int, rtol: float) -> None:
    info = model.objects[idx]
    c_ds = np.asarray(obj.center_m, dtype=np.float64).reshape(-1)
    s_ds = float(obj.scale_m)
    tol = rtol * max(s_ds, 1e-12)
    if c_ds.shape != (3,) or not (abs(info.scale_m - s_ds) <= tol and np.all(np.abs(info.center_m - c_ds) <= tol)):
        raise DatasetError(
            f"object {obj.name!r}: the model's normalisation (center_m {info.center_m.tolist()}, scale_m "
            f"{info.scale_m}) differs from the dataset's (center_m {c_ds.tolist()}, scale_m {s_ds}); "
            "was the model trained on another dataset?"
        )


def _model_index(model: VirdoModel, name: str) -> int:
    if name not in model.object_names:
        raise DatasetError(
            f"dataset object {name!r} is not in the model (the model knows {', '.join(model.object_names)})"
        )
    return model.object_index(name)


def _deform_params(
    model: VirdoModel,
    arrays: Mapping[str, np.ndarray],
    idx: int,
    where: str,
    *,
    z: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
) -> tuple[HypoParams, torch.Tensor, torch.Tensor]:
    """θ_d of a BC from its contact set and reaction force (or from a given force code z (1, m) and force u
    (1, 3) N); also returns z and u."""
    import torch

    with torch.no_grad():
        if z is None or u is None:
            Q = _array(arrays, "contact_points", where, ndim=2, shape_tail=(3,))
            if len(Q) == 0:
                raise DatasetError(f"{where}: contact_points is empty")
            u_np = _array(arrays, "reaction_N", where, shape_tail=(3,)).reshape(3)
            Qt = torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float32)).unsqueeze(0)
            u = torch.from_numpy(u_np.astype(np.float32)).unsqueeze(0)
            z = model.force_code(model.contact_feature(Qt, None), u)
        return model.deform_params(z, torch.tensor([idx]), u), z, u


def _sdf_at(fn: Callable[[torch.Tensor], torch.Tensor], pts: np.ndarray, chunk: int) -> np.ndarray:
    sdf = torch_sdf(fn)
    return np.concatenate([sdf(pts[i : i + chunk]) for i in range(0, len(pts), chunk)] or [np.zeros(0)])


def _reconstruct(fn: Callable[[torch.Tensor], torch.Tensor], cfg: EvaluateConfig) -> tuple[SurfaceMesh, int]:
    grid = evaluate_sdf_grid(torch_sdf(fn), cfg.grid)
    return marching_cubes(grid, method=cfg.mc_method), grid.n_evaluated


def _rng(cfg: EvaluateConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, *key])


def _one_shape(
    model: VirdoModel,
    fn: Callable[[torch.Tensor], torch.Tensor],
    arrays: Mapping[str, np.ndarray],
    *,
    name: str,
    bc: int | None,
    scale_m: float,
    cfg: EvaluateConfig,
    rng_key: tuple[int, ...],
    correspondence: Callable[[], tuple[float, int]] | None,
    where: str,
) -> ShapeResult:
    t0 = time.perf_counter()
    rng = _rng(cfg, *rng_key)
    gt = _gt_points(arrays, where, cfg, rng)
    q, s_true, on = _queries(arrays, where)
    mesh, n_eval = _reconstruct(fn, cfg)
    recon = None if mesh.is_empty else sample_surface(mesh, cfg.n_recon_points, rng=rng, mode=cfg.sample_mode)
    s_pred = _sdf_at(fn, q, cfg.query_chunk)
    corr, failed = (None, None) if correspondence is None else correspondence()
    m = shape_metrics(recon, gt, s_pred, s_true, on, scale_m=scale_m, correspondence_norm=corr)
    return ShapeResult(
        object=name,
        bc=bc,
        metrics=m,
        n_recon_vertices=len(mesh.vertices),
        n_gt_points=len(gt),
        n_grid_evaluations=n_eval,
        correspondence_failed=failed,
        seconds=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------------------------- evaluate
def evaluate(
    model: VirdoModel | str | os.PathLike[str],
    dataset: DatasetLike | str | os.PathLike[str],
    split: Split = "test",
    resolution: int = 256,
    *,
    config: EvaluateConfig | None = None,
    progress: bool = False,
    objects: Iterable[str] | None = None,
    bcs: Iterable[tuple[str, int]] | None = None,
) -> EvaluationResult:
    """Table I metrics of ``model`` on the ``split`` of ``dataset`` (see the module docstring).

    Args:
        model: a :class:`VirdoModel`, a model file path, or ``"default"`` (the shipped model).
        dataset: a loaded dataset (``virdo_est.dataset.load_dataset``) or its directory.
        split: ``"train"`` or ``"test"``: which BCs form the deformed block.
        resolution: SDF grid samples per axis (overrides ``config.grid.resolution``).
        config: the rest of the settings (:class:`EvaluateConfig`).
        progress: show a tqdm bar on stderr.
        objects: restrict to these object names (default: all of the dataset's).
        bcs: restrict the deformed block to these ``(object, bc)`` pairs of the split (default: all).

    Raises:
        ConfigError: a bad split, resolution or setting. DatasetError: a missing/invalid array, an object the
        model does not know, a model normalised differently from the dataset, an empty split.
    """
    import torch

    from virdo_est.model.virdo import model_notes

    if split not in ("train", "test"):
        raise ConfigError(f"evaluate: split must be 'train' or 'test', got {split!r}")
    cfg = config or EvaluateConfig()
    cfg = replace(cfg, grid=replace(cfg.grid, resolution=int(resolution)))
    model, ds = _load_inputs(model, dataset)
    model.eval()
    all_objects = list(ds.objects)
    wanted = None if objects is None else set(objects)
    if wanted is not None:
        unknown = wanted - {o.name for o in all_objects}
        if unknown:
            raise DatasetError(f"evaluate: the dataset has no object named {sorted(unknown)[0]!r}")
    chosen = [o for o in all_objects if wanted is None or o.name in wanted]
    by_name = {o.name: o for o in chosen}
    wanted_bcs = None if bcs is None else {(str(o), int(n)) for o, n in bcs}
    split_bcs = [
        b
        for b in ds.bcs
        if b.split == split and b.object in by_name and (wanted_bcs is None or (b.object, int(b.bc)) in wanted_bcs)
    ]
    if not split_bcs:
        raise DatasetError(f"evaluate: the dataset has no BC in the {split!r} split")
    indices = {}
    for o in chosen:
        indices[o.name] = _model_index(model, o.name)
        _check_normalisation(model, o, indices[o.name], cfg.normalisation_rtol)

    from tqdm import tqdm

    t_start = time.perf_counter()
    bar = tqdm(total=len(chosen) + len(split_bcs), desc=f"evaluate {split}", unit="shape", disable=not progress)
    per_object: list[ShapeResult] = []
    per_bc: list[ShapeResult] = []
    deflections: list[TipDeflection] = []
    with torch.no_grad():
        nominal_nodes: dict[str, np.ndarray] = {}
        theta_o_of: dict[str, HypoParams] = {}
        for oi, obj in enumerate(chosen):
            idx = indices[obj.name]
            where = f"dataset object {obj.name!r} nominal.npz"
            arrays = obj.nominal()
            nominal_nodes[obj.name] = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
            theta_o = model.object_params(torch.tensor([idx]))
            theta_o_of[obj.name] = theta_o

            def f_nom(p: torch.Tensor, th: HypoParams = theta_o) -> torch.Tensor:
                return model.sdf_nominal(p.unsqueeze(0), th)[0]

            per_object.append(
                _one_shape(
                    model,
                    f_nom,
                    arrays,
                    name=obj.name,
                    bc=None,
                    scale_m=float(obj.scale_m),
                    cfg=cfg,
                    rng_key=(oi, 0),
                    correspondence=None,
                    where=where,
                )
            )
            bar.update(1)
        for bc in split_bcs:
            obj = by_name[bc.object]
            idx = indices[obj.name]
            where = f"dataset object {obj.name!r} bc {bc.bc}"
            arrays = bc.arrays()
            theta_d, _, _ = _deform_params(model, arrays, idx, where)
            theta_o = theta_o_of[obj.name]

            def f_def(p: torch.Tensor, th_o: HypoParams = theta_o, th_d: HypoParams = theta_d) -> torch.Tensor:
                return model.sdf_deformed(p.unsqueeze(0), th_o, th_d)[0]

            nodes_nom = nominal_nodes[obj.name]
            nodes_def = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
            if nodes_def.shape != nodes_nom.shape:
                raise DatasetError(
                    f"{where}: surface_nodes has shape {nodes_def.shape}, the nominal file {nodes_nom.shape} "
                    "(the node correspondence needs the same nodes in the same order)"
                )

            deflections.append(_tip_deflection(model, idx, arrays, nodes_nom=nodes_nom, nodes_def=nodes_def,
                                               name=obj.name, bc=int(bc.bc), scale_m=float(obj.scale_m),
                                               where=where, cfg=cfg))

            def corr(
                th_d: HypoParams = theta_d, nom: np.ndarray = nodes_nom, true: np.ndarray = nodes_def
            ) -> tuple[float, int]:
                x, report = model.deformed_positions(
                    torch.from_numpy(np.ascontiguousarray(nom, dtype=np.float32)).unsqueeze(0),
                    th_d,
                    tol=cfg.correspondence_tol,
                    max_iter=cfg.correspondence_max_iter,
                )
                return correspondence_error(x[0].numpy(), true), report.num_failed

            per_bc.append(
                _one_shape(
                    model,
                    f_def,
                    arrays,
                    name=obj.name,
                    bc=int(bc.bc),
                    scale_m=float(obj.scale_m),
                    cfg=cfg,
                    rng_key=(all_objects.index(obj), 1 + int(bc.bc)),
                    correspondence=corr,
                    where=where,
                )
            )
            bar.update(1)
    bar.close()
    return EvaluationResult(
        split=split,
        resolution=cfg.grid.resolution,
        nominal=mean_metrics([r.metrics for r in per_object]),
        deformed=mean_metrics([r.metrics for r in per_bc]),
        per_bc=tuple(per_bc),
        per_object=tuple(per_object),
        seconds=time.perf_counter() - t_start,
        config=cfg,
        deflections=tuple(deflections),
        notes=tuple(model_notes(model)),
    )


def _tip_deflection(
    model: VirdoModel, idx: int, arrays: Mapping[str, np.ndarray], *, nodes_nom: np.ndarray,
    nodes_def: np.ndarray, name: str, bc: int, scale_m: float, where: str, cfg: EvaluateConfig,
    force_scale: float = 1.0,
) -> TipDeflection:
    """The tip (nominal surface node farthest along +x) of one BC: the FEM's deflection (× ``force_scale``),
    the model's with the BC's contact set and ``force_scale`` × its reaction, and the model's at zero force,
    metres."""
    import torch

    Q = _array(arrays, "contact_points", where, ndim=2, shape_tail=(3,))
    if len(Q) == 0:
        raise DatasetError(f"{where}: contact_points is empty")
    u = _array(arrays, "reaction_N", where, shape_tail=(3,)).reshape(1, 3) * force_scale
    tip = int(np.argmax(nodes_nom[:, 0]))
    tip_t = torch.from_numpy(np.ascontiguousarray(nodes_nom[tip : tip + 1], dtype=np.float32))[None]
    moved = []
    with torch.no_grad():
        c = model.contact_feature(torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float32))[None], None)
        for force in (u, np.zeros((1, 3))):
            theta = model.deform_params_from_contact(c, torch.from_numpy(force.astype(np.float32)), [idx])
            x, _ = model.deformed_positions(tip_t, theta, tol=cfg.correspondence_tol,
                                            max_iter=cfg.correspondence_max_iter)
            moved.append((x[0, 0] - tip_t[0, 0]).double().numpy() * scale_m)
    return TipDeflection(
        object=name, bc=bc, true_m=(nodes_def[tip] - nodes_nom[tip]).astype(np.float64) * scale_m * force_scale,
        model_m=moved[0], rest_m=moved[1],
    )


def tip_deflections(
    model: VirdoModel | str | os.PathLike[str],
    dataset: DatasetLike | str | os.PathLike[str],
    split: Split = "test",
    *,
    force_scale: float = 1.0,
    config: EvaluateConfig | None = None,
) -> list[TipDeflection]:
    """The tip deflections of every BC of ``split`` without the SDF reconstructions of :func:`evaluate`
    (seconds, not minutes). ``force_scale``: the model is given that multiple of each BC's reaction and the
    truth is scaled by the same factor — exact for the linear-elastic FEM datasets (``nonlinear = "linear"``),
    so a factor above the largest trained load tests extrapolation against the FEM."""
    cfg = config or EvaluateConfig()
    model, ds = _load_inputs(model, dataset)
    model.eval()
    out = []
    nominal: dict[str, np.ndarray] = {}
    for bc in ds.bcs:
        if bc.split != split:
            continue
        obj = next(o for o in ds.objects if o.name == bc.object)
        idx = _model_index(model, obj.name)
        if obj.name not in nominal:
            nominal[obj.name] = _array(obj.nominal(), "surface_nodes", f"dataset object {obj.name!r} nominal.npz",
                                       ndim=2, shape_tail=(3,))
        where = f"dataset object {obj.name!r} bc {bc.bc}"
        solver = (getattr(bc, "meta", None) or {}).get("solver", "linear")
        if force_scale != 1.0 and solver != "linear":
            raise DatasetError(f"{where}: force_scale {force_scale:g} scales the FEM's deflection, which is exact "
                               f"only for linear elasticity; this BC was solved with {solver!r}")
        arrays = bc.arrays()
        nodes_def = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
        out.append(_tip_deflection(model, idx, arrays, nodes_nom=nominal[obj.name], nodes_def=nodes_def,
                                   name=obj.name, bc=int(bc.bc), scale_m=float(obj.scale_m), where=where, cfg=cfg,
                                   force_scale=force_scale))
    return out


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically (temp file in the same folder + ``os.replace``)."""
    return atomic_write(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


# --------------------------------------------------------------------------------------------- interpolate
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


def render_orthographic(
    mesh: SurfaceMesh, *, view: Literal["side", "top"], bounds: np.ndarray, pixels: int = 240
) -> np.ndarray:
    """A shaded orthographic image of ``mesh`` (Open3D ray casting, no display needed).

    view: ``"side"`` looks along +y (x right, z up), ``"top"`` along −z (x right, y up); bounds (2, 3) is the
    box to frame, in the mesh's frame. Returns (H, W) float32 in [0, 1] (1 = background).
    """
    import open3d as o3d

    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    size = hi - lo
    a0, a1, ad, sign = (0, 2, 1, 1.0) if view == "side" else (0, 1, 2, -1.0)
    span = max(size[a0], size[a1]) * 1.05
    w = pixels
    h = max(round(0.3 * pixels), round(pixels * size[a1] * 1.05 / span))  # a thin tool still gets a readable panel
    img = np.ones((h, w), np.float32)
    if mesh.is_empty:
        return img
    c = (lo + hi) / 2
    us = c[a0] + (np.arange(w) + 0.5 - w / 2) * span / w
    vs = c[a1] + (h / 2 - np.arange(h) - 0.5) * span / w
    U, V = np.meshgrid(us, vs)
    rays = np.zeros((h, w, 6), np.float32)
    rays[..., a0] = U
    rays[..., a1] = V
    rays[..., ad] = lo[ad] - 1.0 if sign > 0 else hi[ad] + 1.0
    rays[..., 3 + ad] = sign
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.faces, np.uint32)),
    )
    ans = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    n = ans["primitive_normals"].numpy()
    light = np.zeros(3)
    light[ad] = -sign
    light[a1] = 0.6
    light /= np.linalg.norm(light)
    shade = np.abs(n @ light)
    img[hit] = (0.15 + 0.7 * shade[hit]).astype(np.float32)
    return img


def _render_strip(meshes: Sequence[SurfaceMesh], ts: Sequence[float], path: Path, *, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    pts = [m.vertices for m in meshes if not m.is_empty]
    if pts:
        allp = np.concatenate(pts)
        bounds = np.stack([allp.min(axis=0), allp.max(axis=0)])
    else:
        bounds = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    n = len(meshes)
    fig, axes = plt.subplots(2, n, figsize=(2.4 * n, 4.2), squeeze=False)
    for j, (m, t) in enumerate(zip(meshes, ts, strict=True)):
        for i, view in enumerate(("side", "top")):
            ax = axes[i][j]
            ax.imshow(render_orthographic(m, view=view, bounds=bounds), cmap="gray", vmin=0, vmax=1)  # type: ignore[arg-type]
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                label = "A" if abs(t) < 1e-9 else "B" if abs(t - 1) < 1e-9 else ""
                ax.set_title(f"t = {t:+.2f} {label}".strip(), fontsize=9)
            if j == 0:
                ax.set_ylabel("side (x–z)" if view == "side" else "top (x–y)", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return atomic_write_figure(fig, path, dpi=100)
