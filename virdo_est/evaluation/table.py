"""Table I of the VIRDO paper for a model on a dataset split (:func:`evaluate`): every nominal and deformed
shape reconstructed from the SDF grid and measured against the dataset (see :mod:`virdo_est.evaluate`
for the metrics and the deviations from the public notebook).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from virdo_est.errors import ConfigError, DatasetError
from virdo_est.evaluation.config import EvaluateConfig, Split
from virdo_est.evaluation.deflection import TipDeflection, _tip_deflection
from virdo_est.evaluation.inputs import (
    DatasetLike,
    _array,
    _check_normalisation,
    _deform_params,
    _gt_points,
    _load_inputs,
    _model_index,
    _queries,
)
from virdo_est.evaluation.results import EvaluationResult, ShapeResult
from virdo_est.meshing import SurfaceMesh, evaluate_sdf_grid, marching_cubes, sample_surface, torch_sdf
from virdo_est.metrics import correspondence_error, mean_metrics, shape_metrics

if TYPE_CHECKING:
    import torch

    from virdo_est.model import HypoParams, VirdoModel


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
