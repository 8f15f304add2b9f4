"""Hyper-networks and the functional hypo-network they parameterise.

A hypo-network is a ReLU MLP ``in → H → … → H → out`` (linear output) whose weights are not parameters but
tensors generated per scene by a hyper-network. :class:`HypoParams` holds one scene batch of them:
``weights[i]`` (B, out_i, in_i) and ``biases[i]`` (B, out_i), float32. :func:`hypo_forward` evaluates the MLP
on points (B, N, in) with batched matrix products (``torch.baddbmm``), never a loop over points or scenes.

:func:`hypo_forward_tangent` propagates forward-mode tangents (directional derivatives) through the same MLP:
tangents of the input points and/or of the generated weights, K directions at once. It is used for exact
Jacobians with respect to a small latent (k = 4) and for the Newton solve in ``deformed_positions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class HypoParams:
    """Generated weights of a hypo-network for B scenes.

    ``weights[i]``: (B, out_i, in_i); ``biases[i]``: (B, out_i); same dtype and device throughout.
    A *tangent* HypoParams (from :meth:`VirdoModel.deform_params_jacobian`) has an extra leading K axis:
    ``weights[i]`` (K, B, out_i, in_i), ``biases[i]`` (K, B, out_i).
    """

    weights: tuple[Tensor, ...]
    biases: tuple[Tensor, ...]

    @property
    def batch_size(self) -> int:
        return int(self.weights[0].shape[-3])

    @property
    def num_layers(self) -> int:
        return len(self.weights)

    def tensors(self) -> list[Tensor]:
        """All tensors in hyper-network target order (w0, b0, w1, b1, …)."""
        out: list[Tensor] = []
        for w, b in zip(self.weights, self.biases, strict=True):
            out += [w, b]
        return out

    def select(self, index: Tensor | slice | int) -> HypoParams:
        """The scenes ``index`` along the batch axis (kept as a batch when ``index`` is a slice/tensor)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return HypoParams(tuple(w[index] for w in self.weights), tuple(b[index] for b in self.biases))

    def detach(self) -> HypoParams:
        return HypoParams(tuple(w.detach() for w in self.weights), tuple(b.detach() for b in self.biases))

    def to(self, dtype: torch.dtype) -> HypoParams:
        return HypoParams(tuple(w.to(dtype) for w in self.weights), tuple(b.to(dtype) for b in self.biases))

    def mean_square(self) -> Tensor:
        """Mean of the squares of all generated scalars (the public code's hypo-weight prior), scalar."""
        total = sum(t.pow(2).sum() for t in self.tensors())
        count = sum(t.numel() for t in self.tensors())
        return total / count  # type: ignore[return-value]


def layer_shapes(in_dim: int, out_dim: int, hidden: int, hidden_layers: int) -> list[tuple[int, int]]:
    """(out, in) of each linear layer of a hypo-network."""
    dims = [in_dim] + [hidden] * hidden_layers + [out_dim]
    return [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]


class HyperNetwork(nn.Module):
    """Code (B, code_dim) → :class:`HypoParams`, one ``Sequential(Linear, ReLU, Linear)`` per target tensor.

    Initialisation as the public VIRDO/SIREN code: first layer Kaiming-normal (fan_in, ReLU) with PyTorch's
    default bias; last layer Kaiming-normal × ``last_layer_scale``; its bias U(±1/in_i) for a weight target
    (in_i = that hypo layer's fan-in) and U(±1/hidden) for a bias target.
    """

    def __init__(
        self, code_dim: int, shapes: Sequence[tuple[int, int]], *, hidden: int, last_layer_scale: float = 0.01
    ) -> None:
        super().__init__()
        self.code_dim = int(code_dim)
        self.shapes: tuple[tuple[int, int], ...] = tuple((int(o), int(i)) for o, i in shapes)
        self.names: tuple[str, ...] = tuple(
            name for li in range(len(self.shapes)) for name in (f"w{li}", f"b{li}")
        )
        nets: list[nn.Module] = []
        for out_f, in_f in self.shapes:
            for is_weight in (True, False):
                numel = out_f * in_f if is_weight else out_f
                first = nn.Linear(code_dim, hidden)
                last = nn.Linear(hidden, numel)
                nn.init.kaiming_normal_(first.weight, a=0.0, nonlinearity="relu", mode="fan_in")
                with torch.no_grad():
                    nn.init.kaiming_normal_(last.weight, a=0.0, nonlinearity="relu", mode="fan_in")
                    last.weight.mul_(last_layer_scale)
                    bound = 1.0 / in_f if is_weight else 1.0 / hidden
                    last.bias.uniform_(-bound, bound)
                nets.append(nn.Sequential(first, nn.ReLU(), last))
        self.nets = nn.ModuleList(nets)

    def forward(self, code: Tensor) -> HypoParams:
        """code (B, code_dim) float32 → HypoParams for B scenes."""
        if code.dim() != 2 or code.shape[1] != self.code_dim:
            raise ValueError(f"hyper-network code must be (B, {self.code_dim}), got {tuple(code.shape)}")
        outs = [net(code) for net in self.nets]
        return self._pack(outs, code.shape[0])

    def _pack(self, outs: Sequence[Tensor], batch: int, lead: tuple[int, ...] = ()) -> HypoParams:
        weights = []
        biases = []
        for li, (out_f, in_f) in enumerate(self.shapes):
            weights.append(outs[2 * li].reshape(*lead, batch, out_f, in_f))
            biases.append(outs[2 * li + 1].reshape(*lead, batch, out_f))
        return HypoParams(tuple(weights), tuple(biases))

    def forward_with_tangents(self, code: Tensor, dcode: Tensor) -> tuple[HypoParams, HypoParams]:
        """θ(code) and its exact directional derivatives along K code directions.

        code (B, code_dim); dcode (K, B, code_dim) → (θ, dθ) with dθ tensors (K, B, …). The map is
        piecewise affine (one ReLU), so this is the exact Jacobian–vector product wherever no
        pre-activation is exactly 0.
        """
        outs: list[Tensor] = []
        touts: list[Tensor] = []
        for net in self.nets:
            first, last = _linear_pair(net)
            pre = first(code)
            active = (pre > 0).to(code.dtype)
            h = pre * active
            dh = torch.einsum("kbi,hi->kbh", dcode, first.weight) * active
            outs.append(last(h))
            touts.append(torch.einsum("kbh,oh->kbo", dh, last.weight))
        batch = code.shape[0]
        return self._pack(outs, batch), self._pack(touts, batch, (dcode.shape[0],))


def _linear_pair(net: nn.Module) -> tuple[nn.Linear, nn.Linear]:
    assert isinstance(net, nn.Sequential)
    first, last = net[0], net[2]
    assert isinstance(first, nn.Linear)
    assert isinstance(last, nn.Linear)
    return first, last


def hypo_forward(x: Tensor, params: HypoParams) -> Tensor:
    """Evaluate the hypo-network: x (B, N, in) → (B, N, out), ReLU between layers, linear output."""
    h = x
    last = params.num_layers - 1
    for i, (w, b) in enumerate(zip(params.weights, params.biases, strict=True)):
        h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
        if i < last:
            h = torch.relu(h)
    return h


def hypo_forward_tangent(
    x: Tensor, params: HypoParams, *, dx: Tensor | None = None, dparams: HypoParams | None = None
) -> tuple[Tensor, Tensor]:
    """Value and K forward-mode tangents of the hypo-network.

    x (B, N, in); dx (K, B, N, in) tangent of the input or None; dparams tangent HypoParams (K, B, …) or None
    (at least one given, with the same K). Returns (y (B, N, out), dy (K, B, N, out)).
    """
    if dx is None and dparams is None:
        raise ValueError("hypo_forward_tangent needs dx or dparams")
    K = dx.shape[0] if dx is not None else dparams.weights[0].shape[0]  # type: ignore[union-attr]
    B, N = x.shape[0], x.shape[1]
    h = x
    dh = dx if dx is not None else x.new_zeros((K, B, N, x.shape[2]))
    last = params.num_layers - 1
    for i, (w, b) in enumerate(zip(params.weights, params.biases, strict=True)):
        pre = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
        dpre = torch.matmul(dh, w.transpose(1, 2).unsqueeze(0))
        if dparams is not None:
            dw = dparams.weights[i]
            db = dparams.biases[i]
            dpre = dpre + torch.matmul(h.unsqueeze(0), dw.transpose(-1, -2)) + db.unsqueeze(2)
        if i < last:
            active = (pre > 0).to(pre.dtype)
            h = pre * active
            dh = dpre * active.unsqueeze(0)
        else:
            h, dh = pre, dpre
    return h, dh


def num_generated(shapes: Sequence[tuple[int, int]]) -> int:
    """Total number of generated scalars (weights + biases) for these (out, in) layer shapes."""
    return int(sum(o * i + o for o, i in shapes))
