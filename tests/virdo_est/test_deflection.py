"""Deflections to trust: zero load means zero bend, the load extrapolates, the tip on held-out loads.

The tool is none of the built-ins: a 220 × 24 × 3 mm polymer bar written as an STL from a trimesh box, with
its own fixture and nine loads along the blade (one held out, between trained positions), built into a FEM
dataset and trained for about half a minute per head in the test (``--quick``, seeded). Ground truth is the
FEM's (linear elastic: the deflection for 1.5× a load is exactly 1.5× the FEM's deflection for that load).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from virdo_est.dataset import load_dataset
from virdo_est.errors import DatasetError
from virdo_est.evaluate import summarise_deflections, tip_deflections
from virdo_est.model import load_model

SPEC = """name = "bar"
[material]
E = 2.0e9
nu = 0.40
density = 1200.0
[fixture]
box = [-0.001, -0.1, -0.1, 0.05, 0.1, 0.1]
[mesh]
size = 0.006
"""
# (x of the patch centre m, force along z N[, held out])
LOADS = [(0.12, 1.0), (0.15, -0.8), (0.18, 0.6), (0.21, -0.5), (0.135, -1.1), (0.195, 0.9), (0.165, 0.8, "test"),
         (0.105, 1.2), (0.165, -0.7)]


@pytest.fixture(scope="module")
def bar_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    from virdo_est.dataset.build import BuildConfig, make_dataset
    from virdo_est.train import train_dataset

    tmp = tmp_path_factory.mktemp("bar")
    box = trimesh.creation.box(extents=(0.220, 0.024, 0.003))
    box.apply_translation((0.110, 0.0, 0.0))
    box.export(tmp / "bar.stl")
    spec = SPEC
    for load in LOADS:
        x = load[0]
        spec += f"[[load]]\nbox = [{x - 0.012}, -0.02, -0.01, {x + 0.012}, 0.02, 0.01]\nforce = [0.0, 0.0, {load[1]}]\n"
        spec += 'split = "test"\n' if len(load) > 2 else ""
    (tmp / "bar.toml").write_text(spec)
    data = tmp / "data"
    make_dataset(data, BuildConfig(objects=(), quick=True, workers=1, mesh_file=str(tmp / "bar.stl"),
                                   spec_file=str(tmp / "bar.toml")))
    models = {}
    for head in ("paper", "linear"):
        out = train_dataset(data, tmp / f"{head}.safetensors", quick=True, progress=False, head=head, seed=0)
        models[head] = out.paths["model"]
    return data, models


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_linear_head_has_the_lower_tip_error_on_the_held_out_load(bar_models) -> None:
    data, models = bar_models
    res = {h: summarise_deflections(tip_deflections(p, data, "test")) for h, p in models.items()}
    assert res["linear"]["bcs"] == 1
    # measured: linear 2.7 mm, paper 4.9 mm of a 6.4 mm true tip deflection (seed 0, --quick schedules)
    assert res["linear"]["tip_error_mm"] < res["paper"]["tip_error_mm"]
    assert res["linear"]["tip_error_frac"] < 0.6
    # zero load: exactly nothing for the linear head; the paper head bends (0.85 mm here) with nothing to stop it
    assert res["linear"]["bend_at_rest_max_mm"] == 0.0
    assert res["paper"]["bend_at_rest_mm"] > 0.05


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_load_beyond_the_trained_range_scales_the_deflection(bar_models) -> None:
    """A model trained on loaded scenes only, at 1.5× its largest trained reaction: the FEM's deflection is
    1.5× the FEM's at the original load (linear elasticity); the linear head's error grows by the same 1.5×
    (nothing worse than in range), while the paper head's leaves the range it was trained on."""
    data, models = bar_models
    model = load_model(models["linear"])
    largest = float(model.objects[0].reaction_max_N)
    held = tip_deflections(model, data, "test")[0]
    u_held = 0.8  # N, the held-out load's magnitude (LOADS)
    scale = 1.5 * largest / u_held
    far = tip_deflections(model, data, "test", force_scale=scale)[0]
    assert np.linalg.norm(far.true_m) == pytest.approx(scale * np.linalg.norm(held.true_m), rel=1e-9)
    # linear in the load: D(x) = J(x)·u is, but D is evaluated at the deformed point x (x + D(x) = p), which
    # moves with the load, so the tip scales by `scale` to within a small geometric term (0.3 % measured here)
    assert np.allclose(far.model_m, scale * held.model_m, rtol=0.02, atol=1e-5)
    frac_far = far.error_m / np.linalg.norm(far.true_m)
    frac_held = held.error_m / np.linalg.norm(held.true_m)
    assert frac_far == pytest.approx(frac_held, rel=0.05)
    assert frac_far < 0.6  # the 30-second model's own in-range error (measured 0.42)
    paper = tip_deflections(models["paper"], data, "test", force_scale=scale)[0]
    assert paper.error_m > far.error_m
    # the scaled truth is only the FEM's for a linear-elastic BC: a nonlinear one is refused, naming the BC
    ds = load_dataset(data)
    next(b for b in ds.bcs if b.split == "test").meta["solver"] = "neo-hookean"
    with pytest.raises(DatasetError, match=r"bc 6: force_scale .* solved with 'neo-hookean'"):
        tip_deflections(model, ds, "test", force_scale=scale)


def test_the_shipped_model_does_not_bend_at_zero_load() -> None:
    """Every object of the default model, contact features across its training range (mean ± 2 std and the
    extremes of each unit), zero force: the deformation over the nominal surface stays below 0.2 mm."""
    model = load_model("default")
    rng = np.random.default_rng(0)
    for i, obj in enumerate(model.objects):
        assert obj.code_mean is not None
        assert obj.code_std is not None
        cs = obj.code_mean + rng.uniform(-2, 2, (8, len(obj.code_mean))) * np.maximum(obj.code_std, 1e-3)
        verts = torch.as_tensor(obj.mesh_vertices)[None]
        with torch.no_grad():
            for c in cs:
                theta = model.deform_params_from_contact(torch.as_tensor(c, dtype=torch.float32)[None],
                                                         torch.zeros(1, 3), [i])
                d = model.deformation(verts, theta)[0].norm(dim=1).max().item() * obj.scale_m
                assert d < 2e-4, f"{obj.name}: {d * 1e3:.2f} mm at zero load"
