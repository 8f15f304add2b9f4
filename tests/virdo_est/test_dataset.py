"""Dataset tests: every built-in BC balances, SDF signs against a winding number, layout, resume, errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from virdo_est.dataset.build import QUICK_MESH_SIZE_M, BuildConfig, make_dataset, plan_builtin
from virdo_est.dataset.fem import ElasticModel
from virdo_est.dataset.mesh import MeshConfig
from virdo_est.dataset.store import BC_ARRAYS, SHAPE_ARRAYS, load_dataset
from virdo_est.dataset.tools import BUILTIN_TOOLS, build_tool
from virdo_est.errors import DatasetError


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (Van Oosterom–Strackee solid angles): ~1 inside, ~0 outside."""
    w = np.zeros(len(points))
    tri = vertices[faces]  # (F, 3, 3)
    for start in range(0, len(points), 256):
        p = points[start : start + 256, None, None, :]
        a, b, c = (tri[None, :, k, :] - p[:, :, 0, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        num = np.einsum("pfk,pfk->pf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("pfk,pfk->pf", a, b) * lc
            + np.einsum("pfk,pfk->pf", a, c) * lb
            + np.einsum("pfk,pfk->pf", b, c) * la
        )
        w[start : start + 256] = (2 * np.arctan2(num, den)).sum(axis=1) / (4 * np.pi)
    return w


@pytest.mark.parametrize("name", list(BUILTIN_TOOLS))
def test_every_builtin_bc_balances_and_spans_the_deflection_range(name: str) -> None:
    config = BuildConfig(objects=(name,), quick=True)
    tool = build_tool(name, mesh=MeshConfig(size_m=QUICK_MESH_SIZE_M))
    model = ElasticModel(tool)
    plans = plan_builtin(tool, config)
    assert len(plans) == 24
    test = [p for p in plans if p.split == "test"]
    assert len(test) >= 4
    deflections = []
    for p in plans:
        assert p.target_deflection_m is not None
        unit = model.solve_nodes(p.surface_ids, p.direction)
        force = p.direction * (p.target_deflection_m / unit.max_deflection_m)
        sol = model.solve_nodes(p.surface_ids, force)
        np.testing.assert_allclose(sol.load_N, force, rtol=1e-12)
        # the check itself, recomputed here from the returned vectors
        assert np.linalg.norm(sol.reaction_N + force) <= 1e-6 * np.linalg.norm(force)
        assert sol.max_deflection_m == pytest.approx(p.target_deflection_m, rel=1e-6)
        deflections.append(sol.max_deflection_m / tool.length_m)
    assert min(deflections) < 0.04
    assert 0.10 < max(deflections) <= 0.15 + 1e-9
    # unseen contact formations: no test patch centre coincides with a training one
    train_c = np.array([p.center_m for p in plans if p.split == "train"])
    for p in test:
        assert np.linalg.norm(train_c - p.center_m, axis=1).min() > 1e-4


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "builtin"
    make_dataset(out, BuildConfig(objects=("spatula", "spoon"), bcs_per_object=6, quick=True, workers=1))
    return out


def test_layout_manifest_and_arrays(small_dataset: Path) -> None:
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    assert manifest["format"] == "virdo-est-dataset"
    assert manifest["version"] == 1
    ds = load_dataset(small_dataset)
    assert [o.name for o in ds.objects] == ["spatula", "spoon"]
    assert len(ds.bcs) == 12
    assert {b.split for b in ds.bcs} == {"train", "test"}
    assert manifest["split"]["test"] == {"spatula": [3], "spoon": [3]}
    for obj in ds.objects:
        nom = obj.nominal()
        assert set(SHAPE_ARRAYS) <= set(nom)
        v = nom["mesh_vertices_m"].astype(np.float64)
        # normalisation: nominal bbox centred, largest half-extent = 1 / 1.05
        np.testing.assert_allclose(obj.center_m, (v.min(0) + v.max(0)) / 2, atol=1e-6)
        ext = (nom["surface_nodes"].max(0) - nom["surface_nodes"].min(0)).max() / 2
        assert ext == pytest.approx(1 / 1.05, rel=1e-5)
        np.testing.assert_allclose(nom["surface_nodes"] * obj.scale_m + obj.center_m, v, atol=1e-6)
        for b in ds.split("train", object=obj.name) + ds.split("test", object=obj.name):
            arr = b.arrays()
            assert set(BC_ARRAYS) <= set(arr)
            assert arr["load_N"].dtype == np.float64
            assert arr["surface_nodes"].dtype == np.float32
            assert arr["surface_nodes"].shape == nom["surface_nodes"].shape
            np.testing.assert_array_equal(arr["mesh_faces"], nom["mesh_faces"])
            disp_m = (arr["surface_nodes"].astype(np.float64) - nom["surface_nodes"]) * obj.scale_m
            assert np.linalg.norm(disp_m, axis=1).max() == pytest.approx(b.max_deflection_m, rel=1e-4)
            np.testing.assert_allclose(arr["contact_points"], arr["surface_nodes"][arr["contact_ids"]])
            assert np.linalg.norm(b.reaction_N + b.load_N) <= 1e-6 * np.linalg.norm(b.load_N)
            np.testing.assert_allclose(arr["reaction_N"], b.reaction_N)


def test_sdf_signs_surface_values_and_normals(small_dataset: Path) -> None:
    import open3d as o3d

    ds = load_dataset(small_dataset)
    rng = np.random.default_rng(1)
    for obj in ds.objects:
        for arr in [obj.nominal(), ds.split("test", object=obj.name)[0].arrays()]:
            v = arr["surface_nodes"].astype(np.float64) * obj.scale_m + obj.center_m  # metres
            f = arr["mesh_faces"].astype(np.int64)
            q = arr["query_points"].astype(np.float64) * obj.scale_m + obj.center_m
            sdf_m = arr["query_sdf"].astype(np.float64) * obj.scale_m
            on = arr["query_on_surface"]
            assert on.mean() == pytest.approx(0.5, abs=0.01)
            assert np.all(arr["query_sdf"][on] == 0)
            # on-surface points really are on the surface: |distance| < 1e-6 in normalised units
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
            d_on = scene.compute_distance(o3d.core.Tensor(q[on].astype(np.float32))).numpy()
            assert np.abs(d_on).max() / obj.scale_m < 1e-6
            # signs against an independent inside test (winding number), away from the surface itself
            off = np.nonzero(~on & (np.abs(sdf_m) > 2e-5))[0]
            pick = rng.choice(off, size=min(1500, off.size), replace=False)
            w = winding_number(v, f, q[pick])
            assert np.all(np.abs(w - np.round(w)) < 0.05)
            np.testing.assert_array_equal(sdf_m[pick] < 0, w > 0.5)
            assert (sdf_m[pick] < 0).sum() > 20  # some inside points were tested
            # |sdf| can be no larger than the distance to the nearest surface vertex
            dv = np.linalg.norm(q[pick][:, None, :] - v[None, :, :], axis=-1).min(axis=1)
            assert np.all(np.abs(sdf_m[pick]) <= dv + 1e-7)
            # normals: unit on the surface, zero elsewhere, and outward (just outside along n, inside against)
            n_on = arr["query_normals"][on].astype(np.float64)
            np.testing.assert_allclose(np.linalg.norm(n_on, axis=1), 1.0, atol=1e-5)
            assert np.all(arr["query_normals"][~on] == 0)
            sub = rng.choice(np.nonzero(on)[0], size=400, replace=False)
            eps = 1e-6  # metres: far above the float32 rounding of q, far below any wall or gap
            n_sub = arr["query_normals"][sub].astype(np.float64)
            assert np.all(winding_number(v, f, q[sub] + eps * n_sub) < 0.5)
            assert np.all(winding_number(v, f, q[sub] - eps * n_sub) > 0.5)
            sn = arr["surface_normals"].astype(np.float64)
            np.testing.assert_allclose(np.linalg.norm(sn, axis=1), 1.0, atol=1e-5)
            ids = rng.choice(len(v), size=300, replace=False)
            assert np.all(winding_number(v, f, v[ids] + eps * sn[ids]) < 0.5)


def test_resume_keeps_finished_files_and_refuses_other_settings(small_dataset: Path) -> None:
    config = BuildConfig(objects=("spatula", "spoon"), bcs_per_object=6, quick=True, workers=1)
    victim = small_dataset / "spoon" / "bc_002.npz"
    keep = small_dataset / "spatula" / "bc_001.npz"
    from virdo_est.dataset.store import read_npz

    before = read_npz(victim)
    mtime = keep.stat().st_mtime_ns
    victim.unlink()
    (small_dataset / "spoon" / ".bc_004.npz.partial.tmp").write_bytes(b"junk")  # a crashed writer's leftover
    ds = make_dataset(small_dataset, config)
    after = read_npz(victim)  # deterministic rebuild of the missing BC (all but its timing)
    assert set(after) == set(before)
    for key in set(before) - {"solve_time_s"}:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    assert keep.stat().st_mtime_ns == mtime  # a finished BC is not recomputed
    assert len(ds.bcs) == 12
    assert not list((small_dataset / "spoon").glob(".*.tmp"))
    with pytest.raises(DatasetError, match="other settings"):
        make_dataset(small_dataset, BuildConfig(objects=("spatula",), bcs_per_object=6, quick=True, seed=5, workers=1))


def test_load_dataset_errors(tmp_path: Path, small_dataset: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match=r"manifest\.json is missing"):
        load_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": "virdo-est-dataset", "version": 99}')
    with pytest.raises(DatasetError, match="version 99"):
        load_dataset(tmp_path)
    ds = load_dataset(small_dataset)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    from virdo_est.dataset.store import read_npz

    with pytest.raises(DatasetError, match="cannot read"):
        read_npz(bad)
    obj_array = tmp_path / "obj.npz"
    np.savez(obj_array, surface_nodes=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DatasetError, match="cannot read"):
        read_npz(obj_array)
    with pytest.raises(DatasetError, match="no object"):
        ds.object("teapot")


def test_cli_make_and_show(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from replay.cli import main

    out = tmp_path / "ds"
    runner = CliRunner()
    res = runner.invoke(
        main, ["dataset", "make", str(out), "--objects", "ruler", "--bcs", "5", "--quick", "--workers", "2"]
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["dataset", "show", str(out), "--json", "--png", str(tmp_path / "s.png")])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert len(data["bcs"]) == 5
    for row in data["bcs"]:
        assert {"object", "bc", "split", "load_N", "reaction_N", "max_deflection_m"} <= set(row)
        assert np.allclose(np.add(row["load_N"], row["reaction_N"]), 0, atol=1e-6 * np.linalg.norm(row["load_N"]))
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(main, ["dataset", "make", str(tmp_path / "x"), "--objects", "teapot"])
    assert res.exit_code == 1
    assert "unknown built-in tool" in res.output
    res = runner.invoke(main, ["dataset", "show", str(tmp_path / "missing")])
    assert res.exit_code == 1
    assert "does not exist" in res.output
    assert not any(p.name.endswith(".tmp") for p in out.rglob("*"))
    assert os.path.isfile(out / "manifest.json")


def test_a_gmsh_session_leaves_broken_pipes_an_exception() -> None:
    """gmsh.initialize resets SIGPIPE (and the faulthandler signals) to their OS defaults; after a gmsh session
    a write to a closed pipe must still raise BrokenPipeError, not kill the process (the replay's writer pipe in
    a process that simulated first). Run in a fresh interpreter: the disposition is process-wide."""
    import subprocess
    import sys

    code = (
        "import os\n"
        "from virdo_est.dataset.mesh import gmsh_session\n"
        "with gmsh_session():\n"
        "    pass\n"
        "r, w = os.pipe()\n"
        "os.close(r)\n"
        "try:\n"
        "    os.write(w, b'x')\n"
        "except BrokenPipeError:\n"
        "    print('raised')\n"
    )
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120,
                          check=False)
    assert proc.returncode == 0, f"killed by signal {-proc.returncode}" if proc.returncode < 0 else proc.stderr
    assert proc.stdout.strip() == "raised"
