"""The VIRDO training losses, in the public code's forms (see ``shared/research/virdo.md`` §2).

Conventions: B scenes, N query points per scene, normalised object frame, float32. ``valid`` (B, N) bool
marks real (not padding) points; every "mean over the points" is over the *valid* points of a scene, and
the on-/off-surface terms are masked means over all valid points (so each term's weight is scaled by the
fraction of points it covers, as in the public code). Batch results are means over scenes.

Chamfer distances never build an N×M matrix: nearest neighbours come from SciPy KD-trees (built on detached
copies), and the squared distances to the chosen neighbours are recomputed in torch, so they are
differentiable with respect to the moving cloud.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from virdo_est.model.hyper import HypoParams


@dataclass(frozen=True)
class LossWeights:
    """Weights and forms of the loss terms; the defaults are the public VIRDO code's (HEAD ``virdo.yaml``)."""

    sdf: float = 6e6
    """k_sdf: on-surface term mean(mask₀·|s|) (the author's 2022 code used 1e6 in the deformation stage)."""
    inter: float = 3e4
    """k_inter: off-surface clamped L1, mean(¬mask₀·|clamp(s*, ±δ) − clamp(s, ±δ)|)."""
    clamp_delta: float = 0.3
    """δ of the clamped L1, normalised units (objects fit in [−1, 1])."""
    normal: float = 50.0
    """k_normal: on-surface mean(mask₀·(1 − cos(∇ₓs, n*))), the gradient taken w.r.t. the query point x."""
    eikonal: float = 0.0
    """k_gradient: one-sided eikonal mean(|1 − min(‖∇ₓs‖, 1)|); 0 (disabled) as in the public code."""
    hypo: float = 1e2
    """Weight of the mean square of the generated hypo-network weights (θ_o; also θ_d when deforming)."""
    latent: float = 1e2
    """Weight of the mean-square code priors: α in pretraining; z, α and c in the deformation stage."""
    chamfer: float = 5e4
    """k_cd: bidirectional mean-squared Chamfer distance CD(P + D(P), P̄*) (deformation stage only)."""
    correction: float = 1.0
    """λ_c: weight of the minimal-correction prior on D (deformation stage only)."""
    nodes: float = 0.0
    """Weight of the node-correspondence term (deformation stage only; 0 = off, the paper's losses): the mean
    distance of y + D(y) from the node's nominal position over a draw of ``nodes_per_scene`` of the scene's FEM
    surface nodes y (normalised units; scenes whose nodes are not their nominal shape's, in order, are skipped).
    The SDF and Chamfer terms cannot see a surface point sliding along the surface; the FEM's nodes say where
    each one went."""
    nodes_per_scene: int = 500
    """See ``nodes`` (and ``fold``)."""
    fold: float = 0.0
    """Weight of the fold term (deformation stage only; 0 = off): mean(max(0, ``fold_det`` − det(I + ∂D/∂y)))
    over the same draw of surface nodes y. An elastic tool's strains are small, so the map y ↦ y + D(y) from the
    deformed to the nominal shape keeps volumes (det ≈ 1); where the learnt map folds (det ≤ 0) a nominal point has
    no single deformed position and the mesh step cannot converge there. The hinge leaves an unfolded map alone."""
    fold_det: float = 0.75
    """See ``fold``."""
    correction_form: Literal["frobenius", "mean_norm"] = "frobenius"
    """``frobenius``: √(Σ‖D(x)‖²) over all query points (the public code); ``mean_norm``: mean ‖D(p)‖ over
    on-surface points (the paper's formula)."""


def masked_mean(values: Tensor, mask: Tensor, valid: Tensor) -> Tensor:
    """Per scene: sum(values · mask · valid) / count(valid) → (B,)."""
    m = (mask & valid).to(values.dtype)
    return (values * m).sum(dim=1) / valid.to(values.dtype).sum(dim=1).clamp_min(1.0)


def sdf_terms(
    s: Tensor,
    grad: Tensor | None,
    *,
    gt: Tensor,
    on_surface: Tensor,
    normals: Tensor,
    valid: Tensor,
    weights: LossWeights,
) -> dict[str, Tensor]:
    """The weighted SDF terms, each a scalar (mean over scenes).

    s, gt (B, N) normalised units; grad (B, N, 3) = ∇ₓs (None skips the normal/eikonal terms); on_surface,
    valid (B, N) bool; normals (B, N, 3) unit on-surface (anything elsewhere). Keys: sdf, inter, normal,
    eikonal.
    """
    d = weights.clamp_delta
    off = ~on_surface
    out = {
        "sdf": weights.sdf * masked_mean(s.abs(), on_surface, valid).mean(),
        "inter": weights.inter * masked_mean((gt.clamp(-d, d) - s.clamp(-d, d)).abs(), off, valid).mean(),
    }
    if grad is not None:
        cos = torch.nn.functional.cosine_similarity(grad, normals, dim=-1, eps=1e-8)
        out["normal"] = weights.normal * masked_mean(1.0 - cos, on_surface, valid).mean()
        if weights.eikonal:
            gn = grad.norm(dim=-1)
            eik = (1.0 - gn.clamp_max(1.0)).abs()
            out["eikonal"] = weights.eikonal * masked_mean(eik, valid, valid).mean()
    return out


def spatial_gradient(s: Tensor, x: Tensor) -> Tensor:
    """∇ₓs for s (B, N) from x (B, N, 3) with requires_grad; keeps the graph (for the normal loss)."""
    (g,) = torch.autograd.grad(s.sum(), x, create_graph=True)
    return g


def hypo_prior(params: Sequence[HypoParams]) -> Tensor:
    """Mean square of all generated scalars of the given HypoParams together (scalar)."""
    tensors = [t for p in params for t in p.tensors()]
    total = sum(t.pow(2).sum() for t in tensors)
    count = sum(t.numel() for t in tensors)
    return total / count  # type: ignore[return-value]


def latent_prior(codes: Sequence[Tensor]) -> Tensor:
    """Σ over the given code tensors of mean(code²) (scalar)."""
    return sum(c.pow(2).mean() for c in codes)  # type: ignore[return-value]


def correction_prior(D: Tensor, valid: Tensor, on_surface: Tensor, form: str) -> Tensor:
    """Minimal-correction prior on D (B, N, 3), mean over scenes (scalar).

    ``frobenius``: √(Σ_valid ‖D‖²) per scene; ``mean_norm``: mean ‖D‖ over valid on-surface points.
    """
    if form == "frobenius":
        sq = (D.pow(2).sum(-1) * valid.to(D.dtype)).sum(dim=1)
        return sq.clamp_min(1e-20).sqrt().mean()
    if form == "mean_norm":
        n = D.pow(2).sum(-1).clamp_min(1e-20).sqrt()
        mask = (on_surface & valid).to(D.dtype)
        return ((n * mask).sum(dim=1) / mask.sum(dim=1).clamp_min(1.0)).mean()
    raise ValueError(f"unknown correction_form {form!r} (frobenius or mean_norm)")


class KDTreeCache:
    """KD-trees of fixed target clouds (e.g. one object's nominal surface), built once per key."""

    def __init__(self) -> None:
        self._trees: dict[object, cKDTree] = {}

    def get(self, key: object, points: np.ndarray) -> cKDTree:
        tree = self._trees.get(key)
        if tree is None:
            tree = cKDTree(np.asarray(points, dtype=np.float64))
            self._trees[key] = tree
        return tree


def chamfer_distance(
    a: Tensor, b: Tensor, *, tree_b: cKDTree | None = None, workers: int = 1
) -> Tensor:
    """Bidirectional mean-squared Chamfer distance between clouds a (n, 3) and b (m, 3) (torch, scalar).

    mean_i min_j ‖a_i − b_j‖² + mean_j min_i ‖a_i − b_j‖² (pytorch3d's defaults). Nearest neighbours are
    found with KD-trees (``tree_b`` reuses a prebuilt tree of b); gradients flow to both a and b.
    """
    if a.dim() != 2 or b.dim() != 2 or a.shape[1] != 3 or b.shape[1] != 3:
        raise ValueError(
            f"chamfer_distance needs (n, 3) and (m, 3) clouds, got {tuple(a.shape)}, {tuple(b.shape)}"
        )
    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError("chamfer_distance of an empty cloud")
    a_np = a.detach().cpu().double().numpy()
    b_np = b.detach().cpu().double().numpy()
    tb = tree_b if tree_b is not None else cKDTree(b_np)
    _, ia = tb.query(a_np, k=1, workers=workers)
    _, ib = cKDTree(a_np).query(b_np, k=1, workers=workers)
    ia_t = torch.as_tensor(ia, dtype=torch.long, device=a.device)
    ib_t = torch.as_tensor(ib, dtype=torch.long, device=a.device)
    ab = (a - b[ia_t]).pow(2).sum(-1).mean()
    ba = (b - a[ib_t]).pow(2).sum(-1).mean()
    return ab + ba
