"""The linear deformation head: D(x) = J(x; c, α)·ũ (``ModelConfig.deform_head = "linear"``)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, VirdoModel
from virdo_est.model.io import load_model, read_model_metadata, save_model


def _model(head: str) -> VirdoModel:
    torch.manual_seed(3)
    cfg = ModelConfig(object_net=HypoNetConfig(hidden=24), deform_net=HypoNetConfig(hidden=24),
                      object_hyper=HyperNetConfig(hidden=16), deform_hyper=HyperNetConfig(hidden=16),
                      deform_head=head, profile_name="test")
    obj = ObjectInfo("bar", np.zeros(3), 0.1, np.random.default_rng(0).uniform(-1, 1, (30, 3)), np.array([[0, 1, 2]]))
    m = VirdoModel(cfg, [obj])
    with torch.no_grad():
        for net in m.deform_hyper.nets:
            net[2].weight.mul_(30.0)
    m.set_force_statistics(np.random.default_rng(1).normal(0, 2.0, (40, 3)))
    return m.eval()


def _D(m: VirdoModel, c: torch.Tensor, u: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return m.deformation(x, m.deform_params_from_contact(c, u, [0]))


def test_zero_load_is_zero_deformation_for_any_contact_and_the_load_acts_linearly() -> None:
    m = _model("linear")
    x = torch.rand(1, 200, 3) * 2 - 1
    u = torch.tensor([[0.3, -1.2, 2.0]])
    for seed in range(5):
        c = torch.randn(1, m.config.contact_dim, generator=torch.Generator().manual_seed(seed)) * 3
        d0 = _D(m, c, torch.zeros(1, 3), x)
        assert float(d0.abs().max()) == 0.0  # exactly: J(x)·0 (no float rounding is involved)
        d1 = _D(m, c, u, x)
        assert float(d1.abs().max()) > 1e-3  # the load does deform
        # linear in the load at a fixed contact: 1.5× and reversed loads scale the field (float32 rounding)
        tol = 1e-5 * float(d1.abs().max())
        assert torch.allclose(_D(m, c, 1.5 * u, x), 1.5 * d1, atol=tol)
        assert torch.allclose(_D(m, c, -u, x), -d1, atol=tol)
        # superposition of two loads at the same contact
        v = torch.tensor([[1.0, 0.5, -0.7]])
        assert torch.allclose(_D(m, c, u + v, x), d1 + _D(m, c, v, x), atol=2 * tol)


def test_the_paper_head_is_not_zero_at_zero_load() -> None:
    """The baseline the linear head fixes: nothing makes the paper head's field vanish at u = 0."""
    m = _model("paper")
    c = torch.randn(1, m.config.contact_dim)
    assert float(_D(m, c, torch.zeros(1, 3), torch.rand(1, 50, 3)).abs().max()) > 1e-3


def test_exact_jacobian_in_c_matches_finite_differences() -> None:
    m = _model("linear")
    x = torch.rand(1, 60, 3, dtype=torch.float64) * 2 - 1
    m = m.double()
    c = torch.randn(1, m.config.contact_dim, dtype=torch.float64) * 0.3
    u = torch.tensor([[0.5, -1.0, 1.5]], dtype=torch.float64)
    with torch.no_grad():
        theta_o = m.object_params([0])
        _, J = m.sdf_deformed_jacobian(x, theta_o, c, u, [0])
        eps = 1e-6
        for j in range(m.config.contact_dim):
            dc = torch.zeros_like(c)
            dc[0, j] = eps
            sp = m.sdf_deformed(x, theta_o, m.deform_params_from_contact(c + dc, u, [0]))
            sm = m.sdf_deformed(x, theta_o, m.deform_params_from_contact(c - dc, u, [0]))
            fd = (sp - sm) / (2 * eps)
            # float64 central differences: error ~1e-10 against entries ~1e-5 (the untrained head is small)
            assert torch.allclose(J[..., j], fd, atol=1e-3 * float(J.abs().max()))
    assert float(J.abs().max()) > 1e-6


def test_the_head_is_recorded_in_the_model_file_and_old_files_are_the_paper_head(tmp_path: Path) -> None:
    m = _model("linear")
    path = save_model(m, tmp_path / "lin.safetensors")
    assert read_model_metadata(path)["config"]["deform_head"] == "linear"
    back = load_model(path)
    assert back.linear_head
    assert back.config.deform_head == "linear"
    x = torch.rand(1, 40, 3)
    c, u = torch.randn(1, m.config.contact_dim), torch.tensor([[0.2, 0.1, -1.0]])
    assert torch.allclose(_D(back, c, u, x), _D(m, c, u, x), atol=1e-7)
    # a config written before the key existed reads as the paper head
    old = m.config.to_dict()
    old.pop("deform_head")
    old.pop("contact_activation")
    cfg = ModelConfig.from_dict(json.loads(json.dumps(old)))
    assert cfg.deform_head == "paper"
    assert cfg.contact_activation == "relu"
    with pytest.raises(Exception, match="deform_head must be one of"):
        replace(m.config, deform_head="quadratic")
