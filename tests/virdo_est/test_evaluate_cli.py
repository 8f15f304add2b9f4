"""``virdo-est evaluate`` end to end: a tiny generated dataset (FEM, quick settings), a tiny model, the JSON.

The model is a real VirdoModel (tiny config) whose object module is fitted for ~2 s to the spatula's nominal
SDF samples, with the dataset's normalisation; it is not a good model (and the test grids are too coarse for
the 2 mm blade), but it has a surface, so every metric of the issue's JSON is a number. When the shipped
default model is installed, ``MODEL = default`` is run over the same dataset too (the dataset's spatula has
the built-in geometry and normalisation).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from replay.cli import main

ISSUE_METRICS = ["cd", "cd_one_sided", "cd_m2", "l1_surface", "l1_off", "l1_surface_m", "l1_off_m"]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from virdo_est.dataset.build import BuildConfig, make_dataset

    out = tmp_path_factory.mktemp("ds") / "spatula4"
    make_dataset(out, BuildConfig(objects=("spatula",), bcs_per_object=4, quick=True, workers=1))
    return out


@pytest.fixture(scope="module")
def tiny_model_file(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from virdo_est.dataset import load_dataset
    from virdo_est.model import (
        HyperNetConfig,
        HypoNetConfig,
        ModelConfig,
        ObjectInfo,
        PointNetConfig,
        VirdoModel,
        save_model,
    )

    ds = load_dataset(tiny_dataset)
    torch.manual_seed(0)
    cfg = ModelConfig(
        object_net=HypoNetConfig(hidden=32, hidden_layers=2),
        deform_net=HypoNetConfig(hidden=16, hidden_layers=2),
        object_hyper=HyperNetConfig(hidden=16),
        deform_hyper=HyperNetConfig(hidden=8),
        pointnet=PointNetConfig(tnet=False, shared=(16, 16)),
        profile_name="tiny",
    )
    objs = []
    for o in ds.objects:
        nom = o.nominal()
        verts = (nom["mesh_vertices_m"] - o.center_m) / o.scale_m
        objs.append(ObjectInfo(o.name, o.center_m, o.scale_m, verts, nom["mesh_faces"]))
    model = VirdoModel(cfg, objs)
    nom = ds.objects[0].nominal()
    x = torch.from_numpy(nom["query_points"]).unsqueeze(0)
    s = torch.from_numpy(nom["query_sdf"]).unsqueeze(0)
    opt = torch.optim.Adam(list(model.object_codes.parameters()) + list(model.object_hyper.parameters()), lr=3e-3)
    idx = torch.zeros(1, dtype=torch.long)
    for _ in range(400):
        loss = (model.sdf_nominal(x, model.object_params(idx)) - s.clamp(-0.3, 0.3)).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return save_model(model.eval(), tmp_path_factory.mktemp("model") / "tiny.safetensors")


def run(*args: str):
    return CliRunner().invoke(main, ["evaluate", *args])


def check_issue_json(d: dict, split: str, resolution: int, n_bcs: int) -> None:
    assert {"split", "resolution", "nominal", "deformed", "per_bc"} <= set(d)
    assert d["split"] == split
    assert d["resolution"] == resolution
    assert list(d["nominal"]) == ISSUE_METRICS
    assert list(d["deformed"]) == [*ISSUE_METRICS, "correspondence_err_m"]
    assert len(d["per_bc"]) == n_bcs
    for entry in d["per_bc"]:
        assert entry["object"] == "spatula"
        assert isinstance(entry["bc"], int)
        for k in [*ISSUE_METRICS, "correspondence_err_m"]:
            assert isinstance(entry[k], float), (k, entry[k])
            assert np.isfinite(entry[k])
            assert entry[k] >= 0


def test_evaluate_prints_the_issue_json(tiny_dataset, tiny_model_file, tmp_path):
    res = run(
        str(tiny_model_file),
        str(tiny_dataset),
        "--json",
        "--resolution",
        "64",
        "--quiet",
        "--out",
        str(tmp_path),
    )
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    check_issue_json(d, "test", 64, 1)  # 4 BCs: BC 3 is the held-out one
    assert d["per_bc"][0]["bc"] == 3
    assert json.loads((tmp_path / "evaluation.json").read_text()) == d
    # the SDF is evaluated where the dataset's query points are (the fit's L1 loss is ~0.004; the 2 mm blade
    # is thinner than a 64³ cell, so the CD of this coarse grid says little)
    assert d["nominal"]["l1_surface"] < 0.02
    assert d["nominal"]["cd_m2"] == pytest.approx(d["nominal"]["cd"] * 0.13125**2, rel=1e-6)

    train = run(str(tiny_model_file), str(tiny_dataset), "--split", "train", "--resolution", "48", "--quiet", "--json")
    assert train.exit_code == 0, train.output
    check_issue_json(json.loads(train.stdout), "train", 48, 3)

    table = run(str(tiny_model_file), str(tiny_dataset), "--resolution", "48", "--quiet")
    assert table.exit_code == 0, table.output
    assert "nominal" in table.output
    assert "deformed" in table.output


def test_evaluate_interpolate_writes_meshes_and_strip(tiny_dataset, tiny_model_file, tmp_path):
    res = run(
        str(tiny_model_file),
        str(tiny_dataset),
        "--interpolate",
        "spatula:0",
        "spatula:1",
        "--out",
        str(tmp_path),
        "--resolution",
        "40",
        "--steps",
        "3",
        "--json",
    )
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert [s["t"] for s in d["steps"]] == [-0.5, 0.5, 1.5]
    assert Path(d["png"]).read_bytes()[:4] == b"\x89PNG"
    for s in d["steps"]:
        assert s["mesh"] is not None
        assert Path(s["mesh"]).read_bytes()[:3] == b"ply"


def test_evaluate_default_model(tiny_dataset):
    from virdo_est.model.io import default_model_path

    res = run("default", str(tiny_dataset), "--json", "--resolution", "48", "--quiet")
    if default_model_path().is_file():
        assert res.exit_code == 0, res.output
        check_issue_json(json.loads(res.stdout), "test", 48, 1)
    else:
        assert res.exit_code == 1
        assert res.output.strip().count("\n") == 0
        assert "default model is not installed" in res.output


def test_evaluate_bad_inputs_are_one_line_errors(tiny_dataset, tiny_model_file, tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a model at all")
    res = run(str(junk), str(tiny_dataset))
    assert res.exit_code == 1
    assert res.output.startswith("error:")
    assert res.output.strip().count("\n") == 0
    res = run(str(tiny_model_file), str(tmp_path / "nowhere"))
    assert res.exit_code == 1
    assert res.output.strip().count("\n") == 0
    res = run(
        str(tiny_model_file),
        str(tiny_dataset),
        "--interpolate",
        "spatula:0",
        "spatula:77",
        "--out",
        str(tmp_path / "i"),
    )
    assert res.exit_code == 1
    assert "no BC 77" in res.output
    res = run(str(tiny_model_file), str(tiny_dataset), "--split", "val")
    assert res.exit_code == 2  # click's usage error


def test_narrow_band_is_exact_on_the_spatula_geometry(tiny_dataset):
    """The true signed distance of the FEM spatula (2 mm blade, thinner than a coarse cell): the narrow band
    gives the mesh of the full grid, near the surface, with a fraction of the evaluations.

    Compared as geometry, not as arrays: Open3D's sign comes from one parity ray per point, and a ray that
    grazes an edge of the thin blade is counted differently by Embree's SIMD paths on different CPUs. Far from
    the surface such a wrong sign is an isolated grid point that the full grid meshes into a tiny closed blob
    (8 triangles; seen on an AMD EPYC: 17756 faces against the band's 17748) and the narrow band, which does
    not evaluate there, does not. So: every vertex of the band's mesh lies on the spatula (within a cell
    diagonal, by the closest-point distance, which uses no ray); the full mesh's vertices there are the band's
    (1e-6: float32 rounding of coordinates ≤ 1); the blobs elsewhere are a small share of the full mesh.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    from virdo_est import meshing
    from virdo_est.dataset import load_dataset

    obj = load_dataset(tiny_dataset).objects[0]
    nom = obj.nominal()
    verts = ((nom["mesh_vertices_m"] - obj.center_m) / obj.scale_m).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(nom["mesh_faces"].astype(np.uint32))
    )

    def sdf(p: np.ndarray) -> np.ndarray:
        return scene.compute_signed_distance(o3d.core.Tensor.from_numpy(np.ascontiguousarray(p))).numpy()

    def on_spatula(v: np.ndarray, tol: float) -> np.ndarray:
        return scene.compute_distance(o3d.core.Tensor.from_numpy(np.ascontiguousarray(v))).numpy() <= tol

    band = meshing.evaluate_sdf_grid(sdf, resolution=160)
    full = meshing.evaluate_sdf_grid(sdf, resolution=160, narrow_band=False)
    assert band.n_evaluated < 0.1 * full.n_evaluated
    a, b = meshing.marching_cubes(band), meshing.marching_cubes(full)
    assert len(a.faces) > 1000
    cell = float(np.sqrt(3.0) * band.spacing)
    assert on_spatula(a.vertices, cell).all()
    near = on_spatula(b.vertices, cell)
    assert (~near).mean() < 0.01  # sign-noise blobs only
    va, vb = a.vertices.astype(np.float64), b.vertices[near].astype(np.float64)
    assert len(va) == len(vb)
    assert cKDTree(vb).query(va)[0].max() < 1e-6
    assert cKDTree(va).query(vb)[0].max() < 1e-6
    # the same triangles near the surface: equal areas there (float64 sums of the same float32 triangles)
    kept = near[b.faces].all(axis=1)
    assert kept.sum() == len(a.faces)
    assert meshing.SurfaceMesh(b.vertices, b.faces[kept]).triangle_areas().sum() == pytest.approx(
        a.triangle_areas().sum(), rel=1e-6
    )
