"""PointNet encoder of the contact set Q, correct for batches and for variable-size sets (padding + mask).

Input Q (B, M, 3) float32, normalised object frame, with ``mask`` (B, M) bool marking the valid points
(None = all valid). Output the global feature g (B, shared[-1]). Padded points never influence the result:
they are excluded from both poolings (the T-Net's and the final one). A scene with no valid point gets g = 0.
No BatchNorm (as the public code), so a scene's feature does not depend on the other scenes in the batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from virdo_est.model.config import PointNetConfig


def _mlp(dims: Sequence[int], *, last_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_pool(features: Tensor, mask: Tensor, mode: str) -> Tensor:
    """Pool (B, M, C) over valid points (mask (B, M) bool) → (B, C); max or mean; 0 where none is valid."""
    valid = mask.unsqueeze(-1)
    any_valid = mask.any(dim=1, keepdim=True)
    if mode == "max":
        filled = features.masked_fill(~valid, float("-inf"))
        pooled = filled.max(dim=1).values
        return torch.where(any_valid, pooled, torch.zeros_like(pooled))
    weights = valid.to(features.dtype)
    count = weights.sum(dim=1).clamp_min(1.0)
    return (features * weights).sum(dim=1) / count


class TNet(nn.Module):
    """Input transform: a 3×3 matrix per scene, identity plus a learned correction."""

    def __init__(self, shared: Sequence[int], fc: Sequence[int], pooling: str) -> None:
        super().__init__()
        self.shared = _mlp([3, *shared], last_relu=True)
        self.head = nn.Sequential(_mlp([shared[-1], *fc], last_relu=True), nn.Linear(fc[-1], 9))
        self.pooling = pooling

    def forward(self, points: Tensor, mask: Tensor) -> Tensor:
        """points (B, M, 3), mask (B, M) → transform (B, 3, 3)."""
        g = masked_pool(self.shared(points), mask, "max")
        eye = torch.eye(3, dtype=points.dtype, device=points.device)
        return self.head(g).reshape(-1, 3, 3) + eye


class PointNet(nn.Module):
    """Q (B, M, 3) [+ mask (B, M)] → g (B, shared[-1]); see the module docstring."""

    def __init__(self, config: PointNetConfig) -> None:
        super().__init__()
        self.config = config
        self.tnet: TNet | None = (
            TNet(config.tnet_shared, config.tnet_fc, config.pooling) if config.tnet else None
        )
        self.shared = _mlp([3, *config.shared], last_relu=False)
        self.out_dim = int(config.shared[-1])

    def forward(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"contact points must be (B, M, 3), got {tuple(points.shape)}")
        if mask is None:
            mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
        elif mask.shape != points.shape[:2] or mask.dtype != torch.bool:
            raise ValueError(
                f"contact mask must be bool (B, M) = {tuple(points.shape[:2])}, got {mask.dtype} "
                f"{tuple(mask.shape)}"
            )
        x = points
        if self.tnet is not None:
            x = torch.bmm(x, self.tnet(x, mask))
        return masked_pool(self.shared(x), mask, self.config.pooling)
