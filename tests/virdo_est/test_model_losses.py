"""Loss tests against naive references: KD-tree Chamfer vs a dense loop, SDF terms on hand-computed cases."""

from __future__ import annotations

import pytest
import torch

from virdo_est.model.hyper import HypoParams
from virdo_est.model.losses import (
    LossWeights,
    chamfer_distance,
    correction_prior,
    hypo_prior,
    latent_prior,
    sdf_terms,
    spatial_gradient,
)


def naive_chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = torch.stack([((b - p) ** 2).sum(-1).min() for p in a]).mean()
    ba = torch.stack([((a - q) ** 2).sum(-1).min() for q in b]).mean()
    return ab + ba


def test_chamfer_equals_naive_loop_value_and_gradient() -> None:
    g = torch.Generator().manual_seed(0)
    a = torch.rand(57, 3, generator=g, dtype=torch.float64).requires_grad_(True)
    b = torch.rand(41, 3, generator=g, dtype=torch.float64).requires_grad_(True)
    cd = chamfer_distance(a, b)
    ref = naive_chamfer(a, b)
    assert torch.allclose(cd, ref, rtol=1e-12)
    ga, gb = torch.autograd.grad(cd, [a, b])
    ra, rb = torch.autograd.grad(ref, [a, b])
    assert torch.allclose(ga, ra)
    assert torch.allclose(gb, rb)
    assert ga.abs().sum() > 0


def test_chamfer_known_offset_and_prebuilt_tree() -> None:
    from scipy.spatial import cKDTree

    pts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    shifted = pts + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    assert float(chamfer_distance(shifted, pts)) == pytest.approx(2 * 0.01)
    tree = cKDTree(pts.numpy())
    assert float(chamfer_distance(shifted, pts, tree_b=tree)) == pytest.approx(0.02)
    assert float(chamfer_distance(pts, pts)) == 0.0
    with pytest.raises(ValueError, match="empty cloud"):
        chamfer_distance(pts[:0], pts)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        chamfer_distance(pts[:, :2], pts)


def test_sdf_terms_hand_computed() -> None:
    w = LossWeights(sdf=2.0, inter=3.0, normal=5.0, clamp_delta=0.3)
    gt = torch.tensor([[0.0, 0.0, 0.5, -0.1, 9.0]])
    s = torch.tensor([[0.2, -0.1, 0.4, 0.1, 0.0]])
    on = torch.tensor([[True, True, False, False, False]])
    valid = torch.tensor([[True, True, True, True, False]])  # the last point is padding
    normals = torch.tensor([[[1.0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]])
    grad = torch.tensor([[[2.0, 0, 0], [0, -1, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]]])
    t = sdf_terms(s, grad, gt=gt, on_surface=on, normals=normals, valid=valid, weights=w)
    # on-surface |s| summed over the 2 on-surface points, divided by the 4 valid points
    assert float(t["sdf"]) == pytest.approx(2.0 * (0.2 + 0.1) / 4)
    # off: |clamp(0.5) - clamp(0.4)| = 0 (both clamp to 0.3); |-0.1 - 0.1| = 0.2; padding ignored
    assert float(t["inter"]) == pytest.approx(3.0 * 0.2 / 4)
    # normals: aligned → 0, opposite → 2
    assert float(t["normal"]) == pytest.approx(5.0 * 2.0 / 4)
    assert "eikonal" not in t
    t2 = sdf_terms(s, None, gt=gt, on_surface=on, normals=normals, valid=valid, weights=w)
    assert set(t2) == {"sdf", "inter"}


def test_spatial_gradient_of_a_known_function() -> None:
    x = torch.rand(2, 5, 3, dtype=torch.float64).requires_grad_(True)
    s = (x**2).sum(-1)
    g = spatial_gradient(s, x)
    assert torch.allclose(g, 2 * x)
    assert g.requires_grad  # the graph is kept for the normal loss


def test_priors() -> None:
    p = HypoParams((torch.ones(1, 2, 3),), (2 * torch.ones(1, 2),))
    # (6 * 1 + 2 * 4) / 8
    assert float(hypo_prior([p])) == pytest.approx(14 / 8)
    assert float(p.mean_square()) == pytest.approx(14 / 8)
    assert float(latent_prior([torch.tensor([1.0, 3.0]), torch.tensor([2.0])])) == pytest.approx(5.0 + 4.0)
    D = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [100.0, 0, 0]]])
    valid = torch.tensor([[True, True, False]])
    on = torch.tensor([[True, False, True]])
    assert float(correction_prior(D, valid, on, "frobenius")) == pytest.approx(26**0.5)
    assert float(correction_prior(D, valid, on, "mean_norm")) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="unknown correction_form"):
        correction_prior(D, valid, on, "l3")
