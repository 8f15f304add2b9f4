"""The loss of each training stage for one batch: :func:`nominal_loss` (stage 1) and :func:`deform_loss`
(stage 2), as weighted terms built from :mod:`virdo_est.model.losses`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from virdo_est.model.hyper import HypoParams, hypo_forward_tangent
from virdo_est.model.losses import (
    LossWeights,
    chamfer_distance,
    correction_prior,
    hypo_prior,
    latent_prior,
    sdf_terms,
    spatial_gradient,
)
from virdo_est.model.virdo import VirdoModel
from virdo_est.training.data import _Batch


def nominal_loss(model: VirdoModel, batch: _Batch, weights: LossWeights) -> dict[str, Tensor]:
    """Stage-1 loss terms for a batch of nominal scenes (each a weighted scalar; their sum is the loss)."""
    x = batch.x.clone().requires_grad_(True)
    theta_o = model.object_params(batch.obj)
    s = model.sdf_nominal(x, theta_o)
    grad = spatial_gradient(s, x) if weights.normal or weights.eikonal else None
    terms = sdf_terms(s, grad, gt=batch.sdf, on_surface=batch.on, normals=batch.normals, valid=batch.valid,
                      weights=weights)
    terms["hypo"] = weights.hypo * hypo_prior([theta_o])
    terms["latent"] = weights.latent * latent_prior([model.object_codes(batch.obj)])
    return terms


def deform_loss(
    model: VirdoModel,
    batch: _Batch,
    weights: LossWeights,
    *,
    nominal_nodes: Sequence[np.ndarray],
    rng: np.random.Generator,
    object_trainable: bool,
) -> dict[str, Tensor]:
    """Stage-2 loss terms for a batch of deformed scenes.

    SDF terms through D (s = O(x + D(x)), normals w.r.t. x); Chamfer between the scene's on-surface query
    points moved by D and as many points drawn from the object's nominal surface (``nominal_nodes[i]``
    (S, 3)); where weighted, the node-correspondence and fold terms at a draw of the scenes' surface nodes
    (:class:`LossWeights` ``nodes``, ``fold``); the minimal-correction prior; hypo prior on θ_d (and θ_o when
    trainable); latent priors on z, c (and α when trainable).
    """
    assert batch.Q is not None
    assert batch.u is not None
    x = batch.x.clone().requires_grad_(True)
    if object_trainable:
        theta_o = model.object_params(batch.obj)
    else:
        with torch.no_grad():
            theta_o = model.object_params(batch.obj).detach()
    alpha = model.object_codes(batch.obj)
    c = model.contact_feature(batch.Q, batch.Q_mask)
    z = model.force_code(c, batch.u)
    theta_d = model.deform_params(z, batch.obj, batch.u, alpha=alpha if object_trainable else alpha.detach())
    D = model.deformation(x, theta_d)
    s = model.sdf_nominal(x + D, theta_o)
    grad = spatial_gradient(s, x) if weights.normal or weights.eikonal else None
    terms = sdf_terms(s, grad, gt=batch.sdf, on_surface=batch.on, normals=batch.normals, valid=batch.valid,
                      weights=weights)
    if weights.chamfer:
        cds = []
        for b, scene in enumerate(batch.scenes):
            sel = batch.on[b] & batch.valid[b]
            moved = (x[b] + D[b])[sel]
            target_all = nominal_nodes[scene.object_index]
            n = int(moved.shape[0])
            pick = rng.choice(len(target_all), size=min(n, len(target_all)), replace=False)
            target = torch.from_numpy(target_all[pick])
            tree = cKDTree(target_all[pick].astype(np.float64))
            cds.append(chamfer_distance(moved, target, tree_b=tree))
        terms["chamfer"] = weights.chamfer * torch.stack(cds).mean()
    if weights.nodes or weights.fold:
        corr, fold = _node_terms(model, batch, theta_d, nominal_nodes, rng, per_scene=weights.nodes_per_scene,
                                 fold_det=weights.fold_det if weights.fold else None)
        if weights.nodes:
            terms["nodes"] = weights.nodes * corr
        if weights.fold:
            terms["fold"] = weights.fold * fold
    if weights.correction:
        terms["correction"] = weights.correction * correction_prior(D, batch.valid, batch.on,
                                                                    weights.correction_form)
    hyp = [theta_d, theta_o] if object_trainable else [theta_d]
    terms["hypo"] = weights.hypo * sum(hypo_prior([p]) for p in hyp)  # type: ignore[assignment]
    codes = [z, c, alpha] if object_trainable else [z, c]
    terms["latent"] = weights.latent * latent_prior(codes)
    return terms


def _node_terms(
    model: VirdoModel, batch: _Batch, theta_d: HypoParams, nominal_nodes: Sequence[np.ndarray],
    rng: np.random.Generator, *, per_scene: int, fold_det: float | None,
) -> tuple[Tensor, Tensor]:
    """At a draw of each scene's surface nodes y (nominal positions ȳ), mean over the batch's scenes of
    (mean ‖y + D(y) − ȳ‖, mean max(0, fold_det − det(I + ∂D/∂y))); the second 0 when ``fold_det`` is None.
    Scenes whose nodes are not their nominal shape's (another node count) count 0."""
    B = len(batch.scenes)
    n = max(1, per_scene)
    y = np.zeros((B, n, 3), np.float32)
    target = np.zeros((B, n, 3), np.float32)
    mask = np.zeros((B, n), bool)
    for b, scene in enumerate(batch.scenes):
        nominal = nominal_nodes[scene.object_index]
        nodes = scene.surface_nodes
        if len(nodes) == 0 or nominal.shape != nodes.shape:
            continue
        pick = rng.choice(len(nodes), size=min(n, len(nodes)), replace=False)
        y[b, : len(pick)] = nodes[pick]
        target[b, : len(pick)] = nominal[pick]
        mask[b, : len(pick)] = True
    zero = torch.zeros(())
    if not mask.any():
        return zero, zero
    m = torch.from_numpy(mask).to(torch.float32)
    count = m.sum(dim=1).clamp_min(1.0)
    yt = torch.from_numpy(y)
    if fold_det is None:
        D = model.deformation(yt, theta_d)
        fold = zero
    else:  # D and its 3 forward-mode tangents: column j of ∂D/∂y
        eye = torch.eye(3, dtype=yt.dtype)
        D, dD = hypo_forward_tangent(yt, theta_d, dx=eye.reshape(3, 1, 1, 3).expand(3, B, n, 3))
        det = torch.linalg.det(eye + dD.permute(1, 2, 3, 0))
        fold = ((torch.relu(fold_det - det) * m).sum(dim=1) / count).mean()
    err = (yt + D - torch.from_numpy(target)).norm(dim=-1)
    return ((err * m).sum(dim=1) / count).mean(), fold
