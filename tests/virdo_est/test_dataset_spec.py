"""A user's mesh + TOML spec: a dataset built from it, and every bad-input path with a clear error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from virdo_est.dataset.build import BuildConfig, make_dataset
from virdo_est.dataset.sdf import SdfConfig
from virdo_est.dataset.spec import load_spec, load_surface_mesh, user_tool
from virdo_est.errors import DatasetError

L, W, T = 0.15, 0.02, 0.004  # a strip, metres, x from 0 to L
E = 2.0e9

SPEC = """
name = "strip"
[material]
E = 2.0e9
nu = 0.0
density = 1000.0
[fixture]
box = [-0.001, -0.1, -0.1, 0.02, 0.1, 0.1]
[[load]]
box = [0.1495, -0.1, -0.1, 0.2, 0.1, 0.1]
force = [0.0, 0.0, 1.5]
[[load]]
box = [0.1495, -0.1, -0.1, 0.2, 0.1, 0.1]
force = [0.0, 0.0, -3.0]
split = "test"
[[load]]
box = [0.09, -0.1, 0.0, 0.1, 0.1, 0.1]
force = [0.2, 0.0, -1.0]
[mesh]
size = 0.006
"""


def _strip_stl(path: Path) -> Path:
    box = trimesh.creation.box(extents=(L, W, T))
    box.apply_translation((L / 2, 0.0, 0.0))
    box.export(path)
    return path


@pytest.fixture
def user_files(tmp_path: Path) -> tuple[Path, Path]:
    spec = tmp_path / "strip.toml"
    spec.write_text(SPEC)
    return _strip_stl(tmp_path / "strip.stl"), spec


def test_user_mesh_dataset_matches_the_spec_and_beam_theory(tmp_path: Path, user_files: tuple[Path, Path]) -> None:
    mesh, spec = user_files
    ds = make_dataset(
        tmp_path / "out",
        BuildConfig(objects=(), workers=1, mesh_file=str(mesh), spec_file=str(spec), sdf=SdfConfig(n_points=2000)),
    )
    assert [o.name for o in ds.objects] == ["strip"]
    assert [b.split for b in ds.bcs] == ["train", "test", "train"]
    assert ds.objects[0].material.E_Pa == E
    forces = [[0.0, 0.0, 1.5], [0.0, 0.0, -3.0], [0.2, 0.0, -1.0]]
    for b, f in zip(ds.bcs, forces, strict=True):
        np.testing.assert_allclose(b.load_N, f, atol=1e-12)
        assert np.linalg.norm(b.reaction_N + b.load_N) <= 1e-6 * np.linalg.norm(f)
    # tip load 1.5 N on a strip clamped over x in [0, 0.02]: Euler–Bernoulli over the free length
    arr = ds.bcs[0].arrays()
    obj = ds.objects[0]
    nom = obj.nominal()["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m
    dz = (arr["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m - nom)[:, 2]
    tip = nom[:, 0] > L - 1e-6
    free = L - 0.02
    expected = 1.5 * free**3 / (3 * E * W * T**3 / 12)
    assert dz[tip].mean() == pytest.approx(expected, rel=0.03)
    # the second load is -2x the first: linear
    arr2 = ds.bcs[1].arrays()
    dz2 = (arr2["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m - nom)[:, 2]
    np.testing.assert_allclose(dz2, -2 * dz, atol=2e-7)


def test_one_missing_triangle_is_repaired(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(L, W, T))
    holed = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    holed.export(tmp_path / "holed.stl")
    v, f = load_surface_mesh(tmp_path / "holed.stl")
    repaired = trimesh.Trimesh(v, f, process=False)
    assert repaired.is_watertight
    assert repaired.volume == pytest.approx(L * W * T, rel=1e-9)


def test_non_watertight_mesh_is_refused(tmp_path: Path) -> None:
    cyl = trimesh.creation.cylinder(radius=0.01, height=0.1, sections=24)
    normals = cyl.face_normals
    open_tube = trimesh.Trimesh(cyl.vertices, cyl.faces[np.abs(normals[:, 2]) < 0.5], process=False)
    open_tube.export(tmp_path / "tube.stl")
    with pytest.raises(DatasetError, match=r"tube\.stl is not watertight \(48 open edge"):
        load_surface_mesh(tmp_path / "tube.stl")
    (tmp_path / "junk.stl").write_text("this is not a mesh")
    with pytest.raises(DatasetError, match=r"junk\.stl"):
        load_surface_mesh(tmp_path / "junk.stl")


def test_fixture_that_clamps_no_node_is_refused(tmp_path: Path, user_files: tuple[Path, Path]) -> None:
    mesh, spec = user_files
    spec.write_text(SPEC.replace("box = [-0.001, -0.1, -0.1, 0.02, 0.1, 0.1]", "box = [0.5, 0.5, 0.5, 0.6, 0.6, 0.6]"))
    with pytest.raises(DatasetError, match=r"\[fixture\]\.box .* clamps no node"):
        user_tool(mesh, load_spec(spec))


def test_load_patch_that_touches_no_surface_node_is_refused(tmp_path: Path, user_files: tuple[Path, Path]) -> None:
    mesh, spec = user_files
    spec.write_text(
        SPEC.replace("box = [0.09, -0.1, 0.0, 0.1, 0.1, 0.1]", "box = [0.09, -0.005, 0.001, 0.1, 0.005, 0.0015]")
    )
    with pytest.raises(DatasetError, match=r"\[\[load\]\] #2 box .* touches no surface node"):
        user_tool(mesh, load_spec(spec))
    # the same error from a full build, before any file is written
    with pytest.raises(DatasetError, match=r"\[\[load\]\] #2"):
        make_dataset(tmp_path / "out", BuildConfig(objects=(), workers=1, mesh_file=str(mesh), spec_file=str(spec)))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("nu = 0.0", "nu = 0.6"), r"nu must be in \[0, 0\.5\)"),
        (("density = 1000.0", "densty = 1000.0"), r"unknown key\(s\) densty in \[material\]"),
        (("force = [0.0, 0.0, 1.5]", "force = [0.0, 1.5]"), r"\[\[load\]\] #0\.force must be 3 finite numbers"),
        (("[mesh]\nsize = 0.006", "[mesh]\nsize = -1.0"), r"\[mesh\]\.size must be positive"),
        (('split = "test"', 'split = "val"'), r"\[\[load\]\] #1\.split must be 'train' or 'test'"),
        (("[fixture]\nbox = [-0.001, -0.1, -0.1, 0.02, 0.1, 0.1]", "[fixture]\nbox = [1, 2, 3]"), r"6 numbers"),
        (("[material]", "[materal]"), r"unknown key\(s\) materal"),
    ],
)
def test_bad_spec_values_name_the_key(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    path = tmp_path / "bad.toml"
    assert edit[0] in SPEC
    path.write_text(SPEC.replace(edit[0], edit[1]))
    with pytest.raises(DatasetError, match=message):
        load_spec(path)


def test_spec_file_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_spec(tmp_path / "none.toml")
    (tmp_path / "broken.toml").write_text("[material\nE = 1")
    with pytest.raises(DatasetError, match=r"cannot read spec file .*broken\.toml"):
        load_spec(tmp_path / "broken.toml")
    (tmp_path / "noload.toml").write_text(SPEC.split("[[load]]", maxsplit=1)[0])
    with pytest.raises(DatasetError, match=r"lacks the \[load\]"):
        load_spec(tmp_path / "noload.toml")
    with pytest.raises(DatasetError, match="needs both"):
        make_dataset(tmp_path / "o", BuildConfig(objects=(), spec_file=str(tmp_path / "noload.toml")))


def test_spec_solver_selects_the_nonlinear_model(tmp_path: Path) -> None:
    # a soft strip with a large tip load: the neo-Hookean tip deflects less than linear theory and swings in
    spec = tmp_path / "soft.toml"
    soft = SPEC.split("[[load]]", maxsplit=1)[0].replace("E = 2.0e9", "E = 2.0e6").replace("nu = 0.0", "nu = 0.3")
    soft += "[[load]]\nbox = [0.1495, -0.1, -0.1, 0.2, 0.1, 0.1]\nforce = [0.0, 0.0, 0.015]\n"
    soft += '[mesh]\nsize = 0.008\ncurvature_points = 0\n[solver]\nmodel = "neo-hookean"\nsteps = 3\n'
    spec.write_text(soft)
    mesh = _strip_stl(tmp_path / "soft.stl")
    ds = make_dataset(
        tmp_path / "out",
        BuildConfig(objects=(), workers=1, mesh_file=str(mesh), spec_file=str(spec), sdf=SdfConfig(n_points=500)),
    )
    (bc,) = ds.bcs
    assert bc.meta["solver"] == "neo-hookean"
    assert np.linalg.norm(bc.reaction_N + bc.load_N) <= 1e-6 * np.linalg.norm(bc.load_N)
    obj = ds.objects[0]
    nom = obj.nominal()["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m
    disp = bc.arrays()["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m - nom
    tip = nom[:, 0] > L - 1e-6
    free = L - 0.02
    linear = 0.015 * free**3 / (3 * 2.0e6 * W * T**3 / 12)
    assert 0.5 * linear < disp[tip, 2].mean() < 0.95 * linear  # α = P L²/EI ≈ 1.0: elastica gives 0.90 of linear
    assert disp[tip, 0].mean() < -0.02 * free  # the tip moves back towards the clamp


BLEND_SPEC = """
name = "strip"
[material]
E = 2.0e9
nu = 0.3
density = 1000.0
[fixture]
box = [-0.001, -0.1, -0.1, 0.02, 0.1, 0.1]
[[load]]
box = [0.135, -0.1, -0.1, 0.1505, 0.1, -0.0015]
force = [0.0, 0.0, 1.0]
[[load]]
box = [0.08, -0.1, -0.1, 0.095, 0.1, -0.0015]
force = [0.1, 0.0, 1.5]
[[load]]
box = [0.11, -0.1, 0.0015, 0.125, 0.1, 0.1]
force = [0.0, 0.0, -1.0]
[[load]]
box = [0.10, -0.1, -0.1, 0.12, 0.1, -0.0015]
force = [0.0, 0.0, 0.8]
split = "test"
[mesh]
size = 0.006
"""


def test_blended_load_cases_are_the_weighted_sums_of_two_spec_loads(tmp_path: Path) -> None:
    """A blend shares a force between two training patches of one kind; by linearity its deformation is the
    weighted sum of the two loads' deformations (checked against the spec loads' own solves). Pairs: the two
    upward training loads only (the downward one is of another kind, the test load stays unseen)."""
    spec = tmp_path / "strip.toml"
    spec.write_text(BLEND_SPEC)
    mesh = _strip_stl(tmp_path / "strip.stl")
    ds = make_dataset(tmp_path / "out", BuildConfig(objects=(), workers=1, mesh_file=str(mesh), spec_file=str(spec),
                                                      sdf=SdfConfig(n_points=500), blends=2))
    assert [b.bc for b in ds.bcs] == [0, 1, 2, 3, 4, 5, 6]
    assert [b.split for b in ds.bcs] == ["train", "train", "train", "test", "train", "train", "val"]
    blends = [b for b in ds.bcs if "blend_of" in b.meta]
    assert [(b.meta["blend_of"]["loads"], round(b.meta["blend_of"]["weight"], 6)) for b in blends] == [
        ([0, 1], round(1 / 3, 6)), ([0, 1], round(2 / 3, 6)), ([0, 1], 0.5)]  # the last: the pair's validation
    from virdo_est.training.data import training_data_from_dataset
    td = training_data_from_dataset(ds)
    assert [s.name for s in td.val] == ["strip/bc_006"]  # early stopping watches it; it is never trained on
    assert "strip/bc_006" not in [s.name for s in td.train]
    obj = ds.objects[0]
    nom = obj.nominal()["surface_nodes"].astype(np.float64)
    disp = {b.bc: b.arrays()["surface_nodes"].astype(np.float64) - nom for b in ds.bcs}
    contacts = {b.bc: b.arrays()["contact_points"].shape[0] for b in ds.bcs}
    for b in blends[:2]:
        w = b.meta["blend_of"]["weight"]
        np.testing.assert_allclose(b.load_N, w * ds.bcs[0].load_N + (1 - w) * ds.bcs[1].load_N, atol=1e-12)
        # surface nodes are stored as float32 normalised coordinates (|x| <= ~0.5): 1e-6 is a few of their ulps
        np.testing.assert_allclose(disp[b.bc], w * disp[0] + (1 - w) * disp[1], atol=1e-6)
        assert contacts[b.bc] == contacts[0] + contacts[1]  # both patches (disjoint) are the contact
    assert np.abs(disp[4]).max() > 0.01  # a real deflection (normalised units), not a trivial zero
    np.testing.assert_allclose(disp[6], 0.5 * disp[0] + 0.5 * disp[1], atol=1e-6)
    # blends=0: the spec's loads only; a resumed build with other blends is refused by name
    ds0 = make_dataset(tmp_path / "out0", BuildConfig(objects=(), workers=1, mesh_file=str(mesh),
                                                       spec_file=str(spec), sdf=SdfConfig(n_points=500), blends=0))
    assert [b.bc for b in ds0.bcs] == [0, 1, 2, 3]
    with pytest.raises(DatasetError, match="blends"):
        make_dataset(tmp_path / "out0", BuildConfig(objects=(), workers=1, mesh_file=str(mesh), spec_file=str(spec),
                                                    sdf=SdfConfig(n_points=500), blends=1))
    with pytest.raises(DatasetError, match="blends"):
        make_dataset(tmp_path / "o2", BuildConfig(objects=(), mesh_file=str(mesh), spec_file=str(spec), blends=-1))
