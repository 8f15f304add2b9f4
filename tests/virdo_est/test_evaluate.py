"""Tests of virdo_est.evaluate: the Table I pipeline against an analytic truth, JSON, errors, interpolation.

The oracle model is an analytic stand-in with the VirdoModel methods evaluate uses: the nominal SDF of a
sphere of radius r + dr and, per BC, a rigid translation T (read from the contact set) plus a known error e.
Then, with the dataset's sphere of radius r translated by T as ground truth:

- nominal: every SDF error is exactly dr (a true distance field), so l1_surface = l1_off = dr; cd → 2·dr²;
- deformed: the reconstruction is the GT sphere shifted by e, so cd → 2|e|²/3 and cd_one_sided → |e|²/3 (the
  closed form derived in test_metrics.py); deformed_positions moves every node by T + e, so
  correspondence_err_m = |e|·scale_m exactly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from virdo_est import evaluate as ev
from virdo_est.errors import ConfigError, DatasetError, VirdoError
from virdo_est.meshing import GridConfig

R = 0.5
ISSUE_METRICS = ["cd", "cd_one_sided", "cd_m2", "l1_surface", "l1_off", "l1_surface_m", "l1_off_m"]


# --------------------------------------------------------------------------------------------- fake dataset
@dataclass
class FakeObject:
    name: str
    center_m: np.ndarray
    scale_m: float
    arrays_: dict[str, np.ndarray]

    def nominal(self) -> dict[str, np.ndarray]:
        return self.arrays_


@dataclass
class FakeBC:
    object: str
    bc: int
    split: str
    arrays_: dict[str, np.ndarray]
    reaction_N: np.ndarray = field(  # noqa: N815 (the dataset's attribute name)
        default_factory=lambda: np.zeros(3)
    )

    def arrays(self) -> dict[str, np.ndarray]:
        return self.arrays_


@dataclass
class FakeDataset:
    objects: list[FakeObject]
    bcs: list[FakeBC]


def sphere_arrays(shift: np.ndarray, rng: np.random.Generator, *, nodes: np.ndarray) -> dict[str, np.ndarray]:
    """The documented dataset arrays of a radius-R sphere translated by ``shift`` (normalised frame)."""
    n_on, n_off = 3000, 3000
    g = rng.normal(size=(n_on, 3))
    on_pts = R * g / np.linalg.norm(g, axis=1, keepdims=True) + shift
    off_pts = rng.uniform(-1, 1, size=(n_off, 3))
    q = np.vstack([on_pts, off_pts]).astype(np.float32)
    sdf = np.linalg.norm(q.astype(np.float64) - shift, axis=1) - R
    on = np.zeros(len(q), bool)
    on[:n_on] = True
    sdf[on] = 0.0
    contact = np.tile(shift.astype(np.float32), (5, 1))  # the oracle model reads T from the contact centroid
    return {
        "surface_nodes": (nodes + shift).astype(np.float32),
        "surface_normals": (nodes / R).astype(np.float32),
        "query_points": q,
        "query_sdf": sdf.astype(np.float32),
        "query_on_surface": on,
        "query_normals": np.zeros_like(q),
        "contact_points": contact,
        "reaction_N": np.array([0.0, 0.0, -1.0]),
        "load_N": np.array([0.0, 0.0, 1.0]),
    }


SHIFTS = {0: [0.0, 0.0, 0.0], 1: [0.0, 0.0, -0.08], 2: [0.05, 0.0, -0.12], 3: [0.0, 0.1, 0.0]}


def make_dataset(names: tuple[str, ...] = ("ball",), scales: tuple[float, ...] = (0.1,)) -> FakeDataset:
    rng = np.random.default_rng(11)
    objs, bcs = [], []
    for name, scale in zip(names, scales, strict=True):
        g = rng.normal(size=(800, 3))
        nodes = R * g / np.linalg.norm(g, axis=1, keepdims=True)
        objs.append(FakeObject(name, np.array([0.1, 0.0, 0.02]), scale, sphere_arrays(np.zeros(3), rng, nodes=nodes)))
        for bc, shift in SHIFTS.items():
            split = "test" if bc >= 2 else "train"
            bcs.append(FakeBC(name, bc, split, sphere_arrays(np.array(shift), rng, nodes=nodes)))
    return FakeDataset(objs, bcs)


# --------------------------------------------------------------------------------------------- oracle model
@dataclass(frozen=True)
class Info:
    name: str
    center_m: np.ndarray
    scale_m: float


@dataclass(frozen=True)
class Report:
    num_failed: int = 0


class AnalyticModel:
    """Sphere of radius R + dr; a BC's deformation is the translation mean(Q) + e (see the module doc)."""

    def __init__(self, dataset: FakeDataset, *, dr: float = 0.0, e: tuple[float, float, float] = (0, 0, 0)):
        self.objects = [Info(o.name, o.center_m, o.scale_m) for o in dataset.objects]
        self.dr = dr
        self.e = torch.tensor(e, dtype=torch.float32)

    @property
    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]

    def object_index(self, name: str) -> int:
        return self.object_names.index(name)

    def eval(self) -> AnalyticModel:
        return self

    def object_params(self, idx: torch.Tensor) -> float:
        return R + self.dr

    def sdf_nominal(self, x: torch.Tensor, radius: float) -> torch.Tensor:
        return x.norm(dim=-1) - radius

    def contact_feature(self, Q: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        return Q.mean(dim=1)

    def force_code(self, c: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return c + self.e

    def deform_params(self, z: torch.Tensor, idx: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        return z  # the translation T, (1, 3)

    def deform_params_from_contact(self, c: torch.Tensor, u: torch.Tensor, idx: object) -> torch.Tensor:
        return self.deform_params(self.force_code(c, u), torch.as_tensor(idx), u)

    def sdf_deformed(self, x: torch.Tensor, radius: float, T: torch.Tensor) -> torch.Tensor:
        return self.sdf_nominal(x - T[:, None, :], radius)  # s(x) = O(x + D(x)), D(x) = −T

    def deformed_positions(self, p: torch.Tensor, T: torch.Tensor, **_: object) -> tuple[torch.Tensor, Report]:
        return p + T[:, None, :], Report()


# ----------------------------------------------------------------------------------------- tiny real model
def fitted_tiny_model(dataset: FakeDataset):
    """A real (tiny) VirdoModel whose object module is fitted to the sphere for ~1 s; D is exactly zero."""
    from virdo_est.model import (
        HyperNetConfig,
        HypoNetConfig,
        ModelConfig,
        ObjectInfo,
        PointNetConfig,
        VirdoModel,
    )

    torch.manual_seed(0)
    cfg = ModelConfig(
        object_net=HypoNetConfig(hidden=32, hidden_layers=2),
        deform_net=HypoNetConfig(hidden=16, hidden_layers=2),
        object_hyper=HyperNetConfig(hidden=16),
        deform_hyper=HyperNetConfig(hidden=8),
        pointnet=PointNetConfig(tnet=False, shared=(16, 16)),
        profile_name="tiny",
    )
    objs = [ObjectInfo(o.name, o.center_m, o.scale_m, np.zeros((3, 3)), np.array([[0, 1, 2]])) for o in dataset.objects]
    model = VirdoModel(cfg, objs)
    params = list(model.object_codes.parameters()) + list(model.object_hyper.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        x = torch.rand((1500, 3), generator=gen) * 2 - 1
        g = torch.randn((1000, 3), generator=gen)
        g = R * g / g.norm(dim=1, keepdim=True) + 0.03 * torch.randn((1000, 3), generator=gen)
        pts = torch.cat([x, g]).unsqueeze(0)
        idx = torch.zeros(1, dtype=torch.long)
        loss = (model.sdf_nominal(pts, model.object_params(idx)) - (pts.norm(dim=-1) - R)).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():  # Ψ_d generates all-zero weights: D ≡ 0, the deformed shape is the nominal one
        for net in model.deform_hyper.nets:
            net[-1].weight.zero_()
            net[-1].bias.zero_()
    return model.eval()


@pytest.fixture(scope="module")
def dataset() -> FakeDataset:
    return make_dataset()


@pytest.fixture(scope="module")
def tiny_model(dataset):
    return fitted_tiny_model(dataset)


FAST = ev.EvaluateConfig(n_recon_points=5600)


# --------------------------------------------------------------------------------------------- oracle tests
def test_perfect_analytic_model_scores_near_zero(dataset):
    res = ev.evaluate(AnalyticModel(dataset), dataset, "test", 96, config=FAST)  # type: ignore[arg-type]
    assert res.split == "test"
    assert res.resolution == 96
    assert [r.bc for r in res.per_bc] == [2, 3]
    for block in (res.nominal, res.deformed):
        assert block.cd is not None
        assert block.cd < 5e-4  # only the sampling density of 5.6k vs 3k points
        assert block.cd_one_sided is not None
        assert block.cd_one_sided < block.cd
        assert block.l1_surface < 1e-6
        assert block.l1_off < 1e-6
    assert res.deformed.correspondence_err_m is not None
    assert res.deformed.correspondence_err_m < 1e-7
    assert res.nominal.correspondence_err_m is None


def test_known_errors_give_the_closed_form_metrics(dataset):
    base = ev.evaluate(AnalyticModel(dataset), dataset, "test", 96, config=FAST)  # type: ignore[arg-type]
    e = np.array([0.0, 0.12, 0.09])  # |e| = 0.15
    dr = 0.04
    shifted = AnalyticModel(dataset, e=tuple(e))  # type: ignore[arg-type]
    res = ev.evaluate(shifted, dataset, "test", 96, config=FAST)  # type: ignore[arg-type]
    scale = dataset.objects[0].scale_m
    e2 = float(e @ e)
    assert res.deformed.cd - base.deformed.cd == pytest.approx(2 * e2 / 3, rel=0.05)
    assert res.deformed.cd_one_sided - base.deformed.cd_one_sided == pytest.approx(e2 / 3, rel=0.05)
    assert res.deformed.correspondence_err_m == pytest.approx(np.sqrt(e2) * scale, rel=1e-5)
    assert res.nominal.cd == pytest.approx(base.nominal.cd)  # the shift is in the force code only
    res = ev.evaluate(AnalyticModel(dataset, dr=dr), dataset, "test", 96, config=FAST)  # type: ignore[arg-type]
    assert res.nominal.l1_surface == pytest.approx(dr, rel=1e-4)
    assert res.nominal.l1_off == pytest.approx(dr, rel=1e-4)
    assert res.nominal.l1_surface_m == pytest.approx(dr * scale, rel=1e-4)
    assert res.nominal.cd - base.nominal.cd == pytest.approx(2 * dr * dr, rel=0.1)
    assert res.deformed.l1_surface == pytest.approx(dr, rel=1e-4)
    for r in res.per_bc:
        assert r.metrics.cd_m2 == pytest.approx(r.metrics.cd * scale**2)
        assert r.metrics.l1_off_m == pytest.approx(r.metrics.l1_off * scale)


def test_train_split_and_object_scales():
    ds = make_dataset(("ball", "orb"), (0.1, 0.3))
    res = ev.evaluate(AnalyticModel(ds, e=(0.1, 0, 0)), ds, "train", 64, config=FAST)  # type: ignore[arg-type]
    assert [(r.object, r.bc) for r in res.per_bc] == [("ball", 0), ("ball", 1), ("orb", 0), ("orb", 1)]
    assert [r.object for r in res.per_object] == ["ball", "orb"]
    corr = [r.metrics.correspondence_err_m for r in res.per_bc]
    np.testing.assert_allclose(corr, [0.01, 0.01, 0.03, 0.03], rtol=1e-5)
    assert res.deformed.correspondence_err_m == pytest.approx(0.02, rel=1e-5)


# --------------------------------------------------------------------------------------- JSON + real model
def test_json_layout_with_a_real_tiny_model(dataset, tiny_model, tmp_path):
    from virdo_est.model import load_model, save_model

    path = save_model(tiny_model, tmp_path / "tiny.safetensors")
    res = ev.evaluate(path, dataset, "test", 64, config=FAST)  # a model path works too
    d = json.loads(json.dumps(res.to_json_dict(), allow_nan=False))
    assert {"split", "resolution", "nominal", "deformed", "per_bc"} <= set(d)
    assert d["split"] == "test"
    assert d["resolution"] == 64
    assert list(d["nominal"]) == ISSUE_METRICS
    assert list(d["deformed"]) == [*ISSUE_METRICS, "correspondence_err_m"]
    assert len(d["per_bc"]) == 2
    for entry in d["per_bc"]:
        assert {"object", "bc", *ISSUE_METRICS, "correspondence_err_m"} <= set(entry)
        assert entry["object"] == "ball"
        assert all(isinstance(entry[k], float) for k in [*ISSUE_METRICS, "correspondence_err_m"])
    # the fitted object module reconstructs the sphere (L1 ≈ 0.01 after 1 s of fitting)
    assert d["nominal"]["cd"] < 5e-3
    assert d["nominal"]["l1_surface"] < 0.05
    # D ≡ 0, so each node's error is the true deformation (a translation here) in metres
    assert d["deformed"]["correspondence_err_m"] == pytest.approx(
        np.mean([np.linalg.norm(SHIFTS[b]) for b in (2, 3)]) * 0.1, rel=1e-5
    )
    assert d["deformed"]["l1_surface"] > d["nominal"]["l1_surface"]
    again = ev.evaluate(load_model(path), dataset, "test", 64, config=FAST)
    assert again.to_json_dict()["per_bc"] == d["per_bc"]  # seeded: reproducible
    text = res.table()
    assert "deformed" in text
    assert "nominal" in text


def test_narrow_band_matches_the_full_grid_on_a_real_model(dataset, tiny_model):
    """Every marching-cubes vertex is used (no random subset, which one vertex more or less would reshuffle), and
    the CDs agree to 1e-3: torch's CPU matmul rounds differently for different batch sizes (1.5e-8 between batches
    of 7 and 16384 points, measured on an AMD EPYC; which sizes differ depends on the CPU's kernels), and the narrow
    band evaluates the same points in other batches than the full grid, so a vertex can move by such bits or, at a
    value within them of zero, appear; a feature the band lost would change the CD by far more."""
    model = tiny_model
    every_vertex = 10**7
    full_cfg = ev.EvaluateConfig(grid=GridConfig(narrow_band=False), n_recon_points=every_vertex)
    band_cfg = ev.EvaluateConfig(grid=GridConfig(coarse_cells=16), n_recon_points=every_vertex)
    a = ev.evaluate(model, dataset, "test", 97, config=band_cfg)
    b = ev.evaluate(model, dataset, "test", 97, config=full_cfg)
    assert a.nominal.cd == pytest.approx(b.nominal.cd, rel=1e-3)
    assert a.deformed.cd == pytest.approx(b.deformed.cd, rel=1e-3)
    assert sum(r.n_grid_evaluations for r in a.per_bc) < 0.5 * sum(r.n_grid_evaluations for r in b.per_bc)


# --------------------------------------------------------------------------------------------- errors
def test_bad_inputs_raise_one_line_domain_errors(dataset):
    model = AnalyticModel(dataset)
    with pytest.raises(ConfigError, match="split"):
        ev.evaluate(model, dataset, "val", 32)  # type: ignore[arg-type]
    with pytest.raises(VirdoError, match="resolution"):
        ev.evaluate(model, dataset, "test", 4)  # type: ignore[arg-type]
    other = make_dataset(("cube",), (0.1,))
    with pytest.raises(DatasetError, match="'cube' is not in the model"):
        ev.evaluate(model, other, "test", 32)  # type: ignore[arg-type]
    moved = make_dataset()
    moved.objects[0].scale_m = 0.2
    with pytest.raises(DatasetError, match="normalisation"):
        ev.evaluate(model, moved, "test", 32)  # type: ignore[arg-type]
    empty = FakeDataset(dataset.objects, [b for b in dataset.bcs if b.split == "train"])
    with pytest.raises(DatasetError, match="no BC in the 'test' split"):
        ev.evaluate(model, empty, "test", 32)  # type: ignore[arg-type]
    broken = make_dataset()
    del broken.bcs[2].arrays_["query_sdf"]
    with pytest.raises(DatasetError, match=r"'ball' bc 2: array 'query_sdf' is missing"):
        ev.evaluate(model, broken, "test", 32)  # type: ignore[arg-type]
    short = make_dataset()
    short.bcs[3].arrays_["surface_nodes"] = short.bcs[3].arrays_["surface_nodes"][:10]
    with pytest.raises(DatasetError, match="correspondence"):
        ev.evaluate(model, short, "test", 32)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="n_recon_points"):
        ev.EvaluateConfig(n_recon_points=0)


def test_no_surface_is_reported_not_averaged(dataset):
    class Empty(AnalyticModel):
        def sdf_deformed(self, x, radius, T):
            return torch.ones(x.shape[:-1])

    res = ev.evaluate(Empty(dataset), dataset, "test", 32, config=FAST)  # type: ignore[arg-type]
    assert res.n_no_surface == 2
    assert res.deformed.cd is None
    assert res.nominal.cd is not None
    d = res.to_json_dict()
    assert d["per_bc"][0]["cd"] is None
    assert d["per_bc"][0]["surface_found"] is False
    assert d["counts"]["no_surface"] == 2
    json.dumps(d, allow_nan=False)


# --------------------------------------------------------------------------------------------- interpolation
def test_interpolation_writes_meshes_strip_and_blends_the_code(dataset, tmp_path):
    import trimesh

    model = AnalyticModel(dataset)
    res = ev.interpolate(model, dataset, "ball:1", "ball:3", out_dir=tmp_path, steps=5, resolution=48)  # type: ignore[arg-type]
    assert [s.t for s in res.steps] == pytest.approx([-0.5, 0.0, 0.5, 1.0, 1.5])
    scale, center = dataset.objects[0].scale_m, dataset.objects[0].center_m
    ta, tb = np.array(SHIFTS[1]), np.array(SHIFTS[3])
    for step in res.steps:
        T = (1 - step.t) * ta + step.t * tb
        assert step.mean_deflection_m == pytest.approx(np.linalg.norm(T) * scale, rel=1e-4, abs=1e-7)
        assert step.mesh_path is not None
        mesh = trimesh.load(step.mesh_path, process=False)
        # the PLY is in metres, object frame: a sphere of radius R·scale around center + T·scale
        np.testing.assert_allclose(mesh.vertices.mean(axis=0), center + T * scale, atol=2e-3)
        np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), 2 * R * scale, rtol=0.05)
    assert res.png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(res.json_path.read_text())
    assert len(summary["steps"]) == 5
    assert summary["frame"] == "object frame, metres"


def test_interpolation_errors(dataset, tmp_path):
    model = AnalyticModel(dataset)
    two = make_dataset(("ball", "orb"), (0.1, 0.1))
    with pytest.raises(ConfigError, match="no BC 9"):
        ev.interpolate(model, dataset, "ball:1", "ball:9", out_dir=tmp_path)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="not a BC number"):
        ev.interpolate(model, dataset, "ball:x", "ball:1", out_dir=tmp_path)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="different objects"):
        ev.interpolate(AnalyticModel(two), two, "ball:1", "orb:1", out_dir=tmp_path)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="OBJECT:N"):
        ev.parse_bc_ref(two, "1")  # type: ignore[arg-type]
    assert ev.parse_bc_ref(dataset, "2").bc == 2  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="steps"):
        ev.interpolate(model, dataset, "ball:1", "ball:2", out_dir=tmp_path, steps=1)  # type: ignore[arg-type]
    assert not list(Path(tmp_path).iterdir())
