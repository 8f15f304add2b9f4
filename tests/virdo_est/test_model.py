"""Tests of the VIRDO networks: PointNet, hyper-networks, Jacobians, deformed_positions, profiles."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from virdo_est.errors import ConfigError
from virdo_est.model import (
    HyperNetConfig,
    HypoNetConfig,
    HypoParams,
    ModelConfig,
    ObjectInfo,
    PointNet,
    PointNetConfig,
    VirdoModel,
)


def tiny_config(pooling: str = "max") -> ModelConfig:
    return ModelConfig(
        object_net=HypoNetConfig(hidden=16, hidden_layers=3),
        deform_net=HypoNetConfig(hidden=16, hidden_layers=3),
        object_hyper=HyperNetConfig(hidden=8),
        deform_hyper=HyperNetConfig(hidden=8),
        pointnet=PointNetConfig(tnet_shared=(16, 32), tnet_fc=(16,), pooling=pooling),  # type: ignore[arg-type]
        profile_name="tiny",
    )


def objects(n: int = 2) -> list[ObjectInfo]:
    rng = np.random.default_rng(0)
    return [
        ObjectInfo(f"obj{i}", rng.normal(size=3), 0.1 + i, rng.uniform(-1, 1, (6, 3)), np.array([[0, 1, 2]]))
        for i in range(n)
    ]


@pytest.fixture
def model() -> VirdoModel:
    torch.manual_seed(0)
    m = VirdoModel(tiny_config(), objects())
    with torch.no_grad():  # make D large enough that the tests see it (the public init makes it ~1e-3)
        for net in m.deform_hyper.nets:
            net[2].weight.mul_(30.0)
    return m


@pytest.mark.parametrize("pooling", ["max", "mean"])
def test_pointnet_permutation_invariant_and_masked(pooling: str) -> None:
    torch.manual_seed(1)
    net = PointNet(PointNetConfig(tnet_shared=(16, 32), tnet_fc=(16,), pooling=pooling))  # type: ignore[arg-type]
    Q = torch.randn(3, 11, 3)
    g = net(Q)
    perm = torch.randperm(11)
    assert torch.allclose(net(Q[:, perm]), g, atol=1e-6)
    # variable sizes: padding with garbage under a False mask gives the unpadded result
    padded = torch.cat([Q, 100 * torch.randn(3, 5, 3)], dim=1)
    mask = torch.zeros(3, 16, dtype=torch.bool)
    mask[:, :11] = True
    assert torch.allclose(net(padded, mask), g, atol=1e-5)
    # different set sizes per scene in one batch: equals each scene alone, unpadded
    sizes = [4, 11, 7]
    mask2 = torch.zeros(3, 11, dtype=torch.bool)
    for b, n in enumerate(sizes):
        mask2[b, :n] = True
    batch = net(Q, mask2)
    for b, n in enumerate(sizes):
        one = net(Q[b : b + 1, :n])
        assert torch.allclose(batch[b : b + 1], one, atol=1e-5)
    # the padding values really are ignored (a broken mask would change this)
    Q2 = Q.clone()
    Q2[~mask2] = 50.0
    assert torch.allclose(net(Q2, mask2), batch, atol=1e-5)


def test_pointnet_empty_set_gives_zero() -> None:
    net = PointNet(PointNetConfig(tnet_shared=(8,), tnet_fc=(8,)))
    out = net(torch.randn(2, 4, 3), torch.zeros(2, 4, dtype=torch.bool))
    assert torch.equal(out, torch.zeros_like(out))


def test_batched_hypernetwork_equals_per_scene_loop(model: VirdoModel) -> None:
    torch.manual_seed(2)
    B, N = 3, 50
    idx = torch.tensor([0, 1, 1])
    x = torch.rand(B, N, 3) * 2 - 1
    Q = torch.randn(B, 7, 3)
    u = torch.randn(B, 3) * 5
    theta_o = model.object_params(idx)
    c = model.contact_feature(Q)
    z = model.force_code(c, u)
    theta_d = model.deform_params(z, idx)
    s = model.sdf_deformed(x, theta_o, theta_d)
    for b in range(B):
        to = model.object_params(idx[b : b + 1])
        cb = model.contact_feature(Q[b : b + 1])
        td = model.deform_params(model.force_code(cb, u[b : b + 1]), idx[b : b + 1])
        sb = model.sdf_deformed(x[b : b + 1], to, td)
        assert torch.allclose(s[b : b + 1], sb, atol=1e-6)
        # and the functional MLP equals a plain per-point evaluation with nn.functional.linear
        h = x[b] + _plain_mlp(x[b], td)
        assert torch.allclose(_plain_mlp(h, to)[:, 0], s[b], atol=1e-5)


def _plain_mlp(x: torch.Tensor, p: HypoParams) -> torch.Tensor:
    h = x
    for i, (w, b) in enumerate(zip(p.weights, p.biases, strict=True)):
        h = torch.nn.functional.linear(h, w[0], b[0])
        if i < p.num_layers - 1:
            h = torch.relu(h)
    return h


def test_autograd_normals_equal_finite_differences(model: VirdoModel) -> None:
    torch.manual_seed(3)
    model = model.double()
    idx = torch.tensor([1])
    theta_o = model.object_params(idx)
    theta_d = model.deform_params(torch.randn(1, model.config.force_code_dim, dtype=torch.float64), idx)
    x = (torch.rand(1, 20, 3, dtype=torch.float64) * 2 - 1).requires_grad_(True)
    s = model.sdf_deformed(x, theta_o, theta_d)
    (grad,) = torch.autograd.grad(s.sum(), x)
    h = 1e-6
    fd = torch.zeros_like(grad)
    with torch.no_grad():
        for j in range(3):
            e = torch.zeros(3, dtype=torch.float64)
            e[j] = h
            plus = model.sdf_deformed(x + e, theta_o, theta_d)
            minus = model.sdf_deformed(x - e, theta_o, theta_d)
            fd[..., j] = (plus - minus) / (2 * h)
    assert grad.abs().max() > 1e-4  # a non-trivial gradient
    assert torch.allclose(grad, fd, atol=1e-6, rtol=1e-4)


def test_deform_params_jacobian_matches_autograd(model: VirdoModel) -> None:
    torch.manual_seed(4)
    model = model.double()
    idx = torch.tensor([0, 1])
    k = model.config.contact_dim
    c = torch.rand(2, k, dtype=torch.float64)
    u = torch.randn(2, 3, dtype=torch.float64)
    theta, dtheta = model.deform_params_jacobian(c, u, idx)
    ref = model.deform_params_from_contact(c, u, idx)
    for a, b in zip(theta.tensors(), ref.tensors(), strict=True):
        assert torch.allclose(a, b)
    for t_val, t_tan in zip(ref.tensors(), dtheta.tensors(), strict=True):
        jac = torch.autograd.functional.jacobian(
            lambda cc, t_val=t_val: _pick(model, cc, u, idx, t_val), c
        )  # (*t.shape, 2, k)
        for j in range(k):
            expect = torch.stack([jac[b, ..., b, j] for b in range(2)])
            assert torch.allclose(t_tan[j], expect, atol=1e-10)


def _pick(
    model: VirdoModel, c: torch.Tensor, u: torch.Tensor, idx: torch.Tensor, like: torch.Tensor
) -> torch.Tensor:
    for t in model.deform_params_from_contact(c, u, idx).tensors():
        if t.shape == like.shape and torch.allclose(t.detach(), like.detach()):
            return t
    raise AssertionError("tensor not found")


def test_sdf_deformed_jacobian_matches_autograd(model: VirdoModel) -> None:
    torch.manual_seed(5)
    model = model.double()
    idx = torch.tensor([1, 0])
    c = torch.rand(2, model.config.contact_dim, dtype=torch.float64)
    u = torch.randn(2, 3, dtype=torch.float64)
    x = torch.rand(2, 30, 3, dtype=torch.float64) * 2 - 1
    theta_o = model.object_params(idx)
    s, J = model.sdf_deformed_jacobian(x, theta_o, c, u, idx)

    def f(cc: torch.Tensor) -> torch.Tensor:
        return model.sdf_deformed(x, theta_o, model.deform_params_from_contact(cc, u, idx))

    assert torch.allclose(s, f(c))
    full = torch.autograd.functional.jacobian(f, c)  # (2, 30, 2, k)
    expect = torch.stack([full[b, :, b, :] for b in range(2)])
    assert expect.abs().max() > 1e-5
    assert torch.allclose(J, expect, atol=1e-9)


def test_deformed_positions_inverts_known_deformation(model: VirdoModel) -> None:
    torch.manual_seed(6)
    idx = torch.tensor([0, 1])
    theta_d = model.deform_params(torch.randn(2, model.config.force_code_dim), idx)
    x_true = torch.rand(2, 200, 3) * 1.6 - 0.8
    with torch.no_grad():
        d = model.deformation(x_true, theta_d)
        p = x_true + d
    assert d.abs().mean() > 1e-2  # the deformation is not trivially small
    x, report = model.deformed_positions(p, theta_d, tol=1e-7)
    assert report.converged, report
    assert report.num_failed == 0
    assert (x - x_true).abs().max() < 1e-5
    # the fixed start alone (x0 = p - D(p)) is not already the answer: the solver did work
    with torch.no_grad():
        x0 = p - model.deformation(p, theta_d)
    assert (x0 - x_true).abs().max() > 1e-4


def test_deformed_positions_reports_failure(model: VirdoModel) -> None:
    torch.manual_seed(7)
    theta_d = model.deform_params(torch.randn(1, model.config.force_code_dim), [0])
    x, report = model.deformed_positions(torch.rand(1, 10, 3), theta_d, tol=1e-12, max_iter=0)
    assert not report.converged
    assert report.iterations == 0
    assert report.num_failed > 0
    assert report.max_residual > 1e-12
    assert x.shape == (1, 10, 3)


def test_force_statistics_normalise_u(model: VirdoModel) -> None:
    # loads all in one plane (no y component): the old per-axis std gave y a std of 1e-3 N, so 0.04 N of F/T
    # noise became 40 sigma; one isotropic scale keeps every axis at the load set's own magnitude
    u = torch.tensor([[1.0, 0.0, 3.0], [3.0, 0.0, 3.0], [2.0, 0.0, -1.0]])
    model.set_force_statistics(u)
    assert torch.equal(model.u_mean, torch.zeros(3))
    rms = float(torch.sqrt((u**2).sum(1).mean() / 3))
    assert torch.allclose(model.u_std, torch.full((3,), rms))
    noise = torch.tensor([[0.0, 0.04, 0.0]])
    assert float(model.normalise_force(noise).abs().max()) < 0.04  # rms > 1 N here: noise stays below 0.04
    assert model.force_normalisation_note() is None
    model.set_force_statistics(torch.zeros(2, 3))
    assert torch.equal(model.u_std, torch.ones(3))
    # z is affine in c with the documented Jacobian
    c = torch.rand(3, model.config.contact_dim)
    dc = torch.zeros_like(c)
    dc[:, 1] = 0.5
    dz = model.force_code(c + dc, u) - model.force_code(c, u)
    assert torch.allclose(dz, 0.5 * model.force_code_jacobian()[:, 1].expand(3, -1), atol=1e-6)


def test_a_degenerate_legacy_force_normalisation_is_reported(model: VirdoModel) -> None:
    with torch.no_grad():
        model.u_std.copy_(torch.tensor([0.6, 0.001, 0.5]))
    note = model.force_normalisation_note()
    assert note is not None
    assert "along y" in note
    assert "600x" in note
    assert "retrain" in note
    model.set_force_statistics(torch.tensor([[0.0, 0.0, 1.0]]))
    assert model.force_normalisation_note() is None


def test_profiles_and_config_round_trip() -> None:
    paper = ModelConfig.profile("paper")
    sizes = (paper.object_net.hidden, paper.object_code_dim, paper.contact_dim, paper.force_code_dim)
    assert sizes == (256, 12, 4, 16)
    cpu = ModelConfig.profile("cpu")
    assert cpu.object_net.hidden < paper.object_net.hidden
    assert ModelConfig.from_dict(cpu.to_dict()) == cpu
    with pytest.raises(ConfigError, match="unknown model profile 'gpu'"):
        ModelConfig.profile("gpu")
    with pytest.raises(ConfigError, match="unknown key 'bogus'"):
        ModelConfig.from_dict({**cpu.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match=r"object_net\.hidden: expected an integer"):
        ModelConfig.from_dict({"object_net": {"hidden": "wide"}})


def test_public_init_of_the_hypernetwork() -> None:
    torch.manual_seed(8)
    m = VirdoModel(ModelConfig.profile("cpu"), objects(1))
    hyper = m.object_hyper
    # last-layer bias of the first weight target is U(±1/3), of a bias target U(±1/hidden)
    w0_net, b0_net = hyper.nets[0], hyper.nets[1]
    assert w0_net[2].bias.abs().max() <= 1 / 3
    assert w0_net[2].bias.abs().max() > 0.25
    assert b0_net[2].bias.abs().max() <= 1 / 64
    # Kaiming std for the first layer, ÷100 for the last
    fan_in = m.config.object_code_dim
    assert abs(float(w0_net[0].weight.std()) - (2 / fan_in) ** 0.5) < 0.05
    assert abs(float(w0_net[2].weight.std()) - 0.01 * (2 / 64) ** 0.5) < 2e-4
    codes = m.object_codes.weight
    assert abs(float(codes.std()) - 0.1) < 0.05


def test_bad_inputs_raise_clear_errors(model: VirdoModel) -> None:
    with pytest.raises(ConfigError, match="unknown object 'spoon'"):
        model.object_index("spoon")
    assert model.object_index("obj1") == 1
    with pytest.raises(ConfigError, match="object index out of range"):
        model.object_params(torch.tensor([5]))
    theta_o = model.object_params(torch.tensor([0]))
    with pytest.raises(ValueError, match=r"points must be \(B, N, 3\)"):
        model.sdf_nominal(torch.zeros(1, 4, 2), theta_o)
    with pytest.raises(ValueError, match="batch 2 but the parameters have batch 1"):
        model.sdf_nominal(torch.zeros(2, 4, 3), theta_o)
    with pytest.raises(ConfigError, match="unique"):
        VirdoModel(tiny_config(), [*objects(1), *objects(1)])
