"""The validation metric of early stopping: the Chamfer distance of the marching-cubes reconstruction
(:func:`reconstruction_cd`) averaged over a stage's validation scenes (:func:`validate`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from virdo_est.errors import ConfigError
from virdo_est.model.hyper import HypoParams
from virdo_est.model.virdo import VirdoModel
from virdo_est.training.config import STAGES, TrainConfig
from virdo_est.training.data import Scene, TrainingData, _spread

MAX_NEAR_FRACTION = 0.3


def reconstruction_cd(
    sdf_fn: Callable[[Tensor], Tensor], truth: np.ndarray, *, resolution: int, max_points: int,
    rng: np.random.Generator, inside_points: np.ndarray | None = None,
) -> float:
    """Bidirectional mean-squared CD (normalised units²) between the marching-cubes vertices of ``sdf_fn``
    on a ``resolution``³ grid over [−1, 1]³ and ``truth`` (S, 3); ``inf`` when the zero level set is empty.

    sdf_fn maps points (1, N, 3) → SDF (1, N). The grid is evaluated coarse-to-fine near the surface
    (:func:`virdo_est.meshing.reconstruct`), so thin tools (a few hundredths thick in normalised units) get
    the fine resolution they need at a fraction of R³ evaluations. ``inside_points`` (K, 3), points known
    to be inside the true shape: if the SDF is positive at all of them the shape has not formed yet and
    ``inf`` is returned without meshing. Likewise when more than :data:`MAX_NEAR_FRACTION` of a 33³ grid
    lies within one coarse cell diagonal of the zero level (an untrained SDF is near 0 everywhere, which
    would make the narrow band refine the whole grid; a distance-like field of a tool has a few %).
    """
    from virdo_est.meshing import GridConfig, reconstruct

    def numpy_sdf(points: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return sdf_fn(torch.from_numpy(np.ascontiguousarray(points, np.float32))[None])[0].numpy()

    if inside_points is not None and len(inside_points) and not (numpy_sdf(inside_points) < 0).any():
        return math.inf
    axis = np.linspace(-1.0, 1.0, 33, dtype=np.float32)
    coarse = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    near = float(np.mean(np.abs(numpy_sdf(coarse)) < 2.0 * np.sqrt(3.0) / 32))
    if near > MAX_NEAR_FRACTION:
        return math.inf
    mesh, _ = reconstruct(numpy_sdf, GridConfig(resolution=resolution))
    verts = mesh.vertices.astype(np.float64)
    if len(verts) == 0:
        return math.inf
    if len(verts) > max_points:
        verts = verts[rng.choice(len(verts), size=max_points, replace=False)]
    gt = truth if len(truth) <= max_points else truth[rng.choice(len(truth), size=max_points, replace=False)]
    d1, _ = cKDTree(gt).query(verts)
    d2, _ = cKDTree(verts).query(gt)
    return float(np.mean(d1**2) + np.mean(d2**2))


def _inside(scene: Scene) -> np.ndarray:
    return scene.query_points[scene.query_sdf < 0]


def _nominal_fn(model: VirdoModel, theta_o: HypoParams, x: Tensor) -> Tensor:
    return model.sdf_nominal(x, theta_o)


def _deformed_fn(model: VirdoModel, theta_o: HypoParams, theta_d: HypoParams, x: Tensor) -> Tensor:
    return model.sdf_deformed(x, theta_o, theta_d)


def validate(model: VirdoModel, stage: str, data: TrainingData, config: TrainConfig, epoch: int) -> float:
    """The stage's validation metric (see :class:`ValidationConfig`), mean over its validation scenes (nominal
    shapes / held-out BCs, else train BCs)."""
    vc = config.validation
    rng = np.random.default_rng([config.seed, 7, STAGES.index(stage), epoch])
    model.eval()
    cds = []
    if stage == "nominal":
        for scene in _spread(data.nominal, vc.max_scenes):
            with torch.no_grad():
                theta_o = model.object_params([scene.object_index])
            fn = functools.partial(_nominal_fn, model, theta_o)
            cds.append(reconstruction_cd(fn, scene.surface_nodes, resolution=vc.resolution,
                                         max_points=vc.max_points, rng=rng, inside_points=_inside(scene)))
    elif vc.deform_metric == "estimate":
        cds = estimated_deflection_error(model, data, data.val or data.train, points=vc.estimate_points,
                                         top=vc.deflection_top, seed=config.seed)
    else:
        scenes = data.val or data.train
        # the on-surface and correspondence errors are one forward pass per scene: all of them (the CD meshes: a
        # spread of a few)
        for scene in (scenes if vc.deform_metric != "cd" else _spread(scenes, vc.max_scenes)):
            obj = [scene.object_index]
            with torch.no_grad():
                theta_o = model.object_params(obj)
                c = model.contact_feature(torch.from_numpy(np.asarray(scene.contact_points))[None])
                u = torch.from_numpy(np.asarray(scene.reaction_N, np.float32))[None]
                theta_d = model.deform_params(model.force_code(c, u), obj, u)
                x = torch.from_numpy(np.ascontiguousarray(scene.surface_nodes, np.float32))[None]
                if vc.deform_metric == "surface":
                    cds.append(float(model.sdf_deformed(x, theta_o, theta_d).abs().mean()))
                    continue
                if vc.deform_metric in ("correspondence", "deflection"):  # D at each node against its nominal
                    target = _nominal_nodes(data, scene, vc.deform_metric).astype(np.float32)
                    moved = (x + model.deformation(x, theta_d))[0].numpy()
                    err = np.linalg.norm(moved - target, axis=1)
                    if vc.deform_metric == "correspondence":
                        cds.append(float(err.mean()))
                        continue
                    true = np.linalg.norm(scene.surface_nodes - target, axis=1)
                    top = _most_displaced(true, vc.deflection_top)
                    cds.append(float(err[top].mean() / max(float(true[top].mean()), 1e-12)))
                    continue
            fn = functools.partial(_deformed_fn, model, theta_o, theta_d)
            cds.append(reconstruction_cd(fn, scene.surface_nodes, resolution=vc.resolution,
                                         max_points=vc.max_points, rng=rng, inside_points=_inside(scene)))
    model.train()
    return float(np.mean(cds)) if cds else math.nan


def _nominal_nodes(data: TrainingData, scene: Scene, metric: str) -> np.ndarray:
    """The scene's nominal shape's surface nodes (S, 3) float64; ConfigError unless they are the scene's, in order."""
    nominal = np.asarray(data.nominal[scene.object_index].surface_nodes, np.float64)
    if nominal.shape != scene.surface_nodes.shape:
        raise ConfigError(f"validation: {scene.name or 'a scene'} has {len(scene.surface_nodes)} surface nodes, its "
                          f"nominal shape {len(nominal)}: the {metric} metric needs the same nodes in the same order")
    return nominal


def _most_displaced(displacement: np.ndarray, top: float) -> np.ndarray:
    """Indices of the ``top`` fraction (at least 10) of the nodes with the largest ``displacement`` (S,): the
    nodes that bend most, a tool's loaded ends."""
    return np.argsort(displacement)[-max(10, int(np.ceil(top * len(displacement)))):]


def estimated_deflection_error(
    model: VirdoModel, data: TrainingData, scenes: list[Scene], *, points: int, top: float, seed: int
) -> list[float]:
    """Per scene: the deflection error of the code an estimator finds from the scene's surface, relative to the
    true deflection, at the ``top`` fraction of the nodes the scene displaces most (at least 10).

    As :class:`~virdo_est.estimator.Estimator` solves a frame cold — its prior on c (the training scenes' codes'
    mean and std, floored as ``SolverConfig.prior_floor``), its robust LM (``SolverConfig.lm``) to a tight
    tolerance, started from the best of the training codes (:func:`~virdo_est.infer.best_start`) — on
    ``points`` of the scene's deformed surface nodes (normalised; the same draw for a scene at every call) with
    its true reaction; the estimate of a node is where the inverse deformation puts its nominal position
    (:meth:`VirdoModel.deformed_positions`). The scene's surface nodes must be its nominal shape's, in order.
    """
    from virdo_est.estimator import SolverConfig
    from virdo_est.infer import LatentPrior, LevenbergMarquardtSolver, VirdoLatentProblem, best_start

    solver_cfg = SolverConfig()
    lm = dataclasses.replace(solver_cfg.lm, max_iterations=40, step_tolerance=0.1, cost_tolerance=0.05)
    solver = LevenbergMarquardtSolver(lm)
    contacts: dict[int, list[np.ndarray]] = {}
    for sc in data.train:
        if sc.contact_points is not None:
            contacts.setdefault(sc.object_index, []).append(sc.contact_points)
    table = {i: model.contact_codes(sets) for i, sets in contacts.items()}
    out = []
    with torch.no_grad():
        for j, scene in enumerate(scenes):
            obj = scene.object_index
            nominal = _nominal_nodes(data, scene, "estimate")
            nodes = np.asarray(scene.surface_nodes, np.float64)
            c_train = table.get(obj, np.zeros((0, model.config.contact_dim)))
            if len(c_train):
                prior = LatentPrior.isotropic(c_train.mean(axis=0), solver_cfg.prior_std_of(c_train.std(axis=0)))
            else:  # the estimator's broad prior of a model file without training codes
                prior = LatentPrior.isotropic(np.zeros(model.config.contact_dim), 2.0)
            rng = np.random.default_rng([seed, 13, j])
            pick = rng.choice(len(nodes), size=min(points, len(nodes)), replace=False)
            u = np.asarray(scene.reaction_N, np.float64)
            prob = VirdoLatentProblem(model, obj_idx=obj, theta_o=model.object_params([obj]),
                                      points=nodes[pick].astype(np.float32), force_N=u, prior=prior)
            res = solver.solve(prob, init=best_start(prob, prior, c_train, lm))
            if not res.ok:
                out.append(1.0)  # no estimate: the nominal shape (its error is the whole deflection)
                continue
            true = np.linalg.norm(nodes - nominal, axis=1)
            idx = _most_displaced(true, top)
            c = torch.from_numpy(np.asarray(res.c, np.float32))[None]
            theta_d = model.deform_params_from_contact(c, torch.from_numpy(u.astype(np.float32))[None], [obj])
            y, _ = model.deformed_positions(torch.from_numpy(nominal[idx].astype(np.float32))[None], theta_d)
            err = np.linalg.norm(y[0].double().numpy() - nodes[idx], axis=1)
            out.append(float(err.mean() / max(float(true[idx].mean()), 1e-12)))
    return out
