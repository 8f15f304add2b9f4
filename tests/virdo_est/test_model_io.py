"""Model file tests: bit-identical round trip, and every bad file refused with a one-line ModelFileError."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from virdo_est.errors import ModelFileError
from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, PointNetConfig, VirdoModel
from virdo_est.model.io import load_model, read_model_metadata, save_model


def small_model(seed: int = 0) -> VirdoModel:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        object_net=HypoNetConfig(hidden=12, hidden_layers=2),
        deform_net=HypoNetConfig(hidden=12, hidden_layers=3),
        object_hyper=HyperNetConfig(hidden=8),
        deform_hyper=HyperNetConfig(hidden=8),
        pointnet=PointNetConfig(tnet_shared=(8, 16), tnet_fc=(8,), pooling="mean"),
        force_code_dim=5,
    )
    rng = np.random.default_rng(seed)
    objs = [
        ObjectInfo("sphere", np.array([0.1, 0.2, 0.3]), 0.05, rng.normal(size=(9, 3)), np.array([[0, 1, 2]])),
        ObjectInfo("box", np.zeros(3), 0.2, rng.normal(size=(8, 3)), np.array([[0, 1, 7]])),
    ]
    m = VirdoModel(cfg, objs)
    m.set_force_statistics(rng.normal(size=(10, 3)) * 4)
    return m


def outputs(m: VirdoModel) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 40, 3, generator=g) * 2 - 1
    Q = torch.rand(2, 6, 3, generator=g)
    u = torch.randn(2, 3, generator=g)
    idx = torch.tensor([0, 1])
    with torch.no_grad():
        to = m.object_params(idx)
        c = m.contact_feature(Q)
        z = m.force_code(c, u)
        td = m.deform_params(z, idx)
        return [m.sdf_nominal(x, to), c, z, m.sdf_deformed(x, to, td)]


def test_round_trip_is_bit_identical(tmp_path: Path) -> None:
    m = small_model()
    path = save_model(m, tmp_path / "m.safetensors", metadata={"note": "hi", "epochs": 3})
    m2 = load_model(path)
    for a, b in zip(outputs(m), outputs(m2), strict=True):
        assert torch.equal(a, b)
    assert m2.config == m.config
    assert m2.object_names == ["sphere", "box"]
    for o1, o2 in zip(m.objects, m2.objects, strict=True):
        assert np.array_equal(o1.mesh_vertices, o2.mesh_vertices)
        assert np.array_equal(o1.mesh_faces, o2.mesh_faces)
        assert np.array_equal(o1.center_m, o2.center_m)
        assert o1.scale_m == o2.scale_m
    assert torch.equal(m2.u_std, m.u_std)
    meta = read_model_metadata(path)
    assert meta["user"] == {"note": "hi", "epochs": 3}
    assert meta["format_version"] == 1
    # no temp file left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.safetensors"]


def test_half_precision_storage_is_close(tmp_path: Path) -> None:
    m = small_model()
    full = save_model(m, tmp_path / "f.safetensors")
    half = save_model(m, tmp_path / "h.safetensors", dtype=torch.float16)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    m2 = load_model(half)
    assert m2.object_codes.weight.dtype == torch.float32
    for a, b in zip(outputs(m), outputs(m2), strict=True):
        assert torch.allclose(a, b, atol=2e-2, rtol=2e-2)


def test_pickle_renamed_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.safetensors"
    path.write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(ModelFileError, match=r"evil\.safetensors: is a Python pickle") as info:
        load_model(path)
    assert "\n" not in str(info.value)
    torch_file = tmp_path / "torch.safetensors"
    torch.save({"a": torch.zeros(2)}, torch_file)
    with pytest.raises(ModelFileError, match=r"zip archive \(torch.save\)"):
        load_model(torch_file)


def test_truncated_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    good = save_model(small_model(), tmp_path / "good.safetensors").read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good[: len(good) - 100])
    with pytest.raises(ModelFileError, match=r"cut\.safetensors: truncated \(tensor data needs"):
        load_model(cut)
    head = tmp_path / "head.safetensors"
    head.write_bytes(good[:50])
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(head)
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    with pytest.raises(ModelFileError, match="truncated or empty"):
        load_model(empty)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(struct.pack("<Q", 10) + b"not json!!" + b"\0" * 10)
    with pytest.raises(ModelFileError, match="header is not JSON"):
        load_model(junk)
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.safetensors")


def _rewrite_meta(data: bytes, **changes: str) -> bytes:
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"].update(changes)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + data[8 + n :]


def test_wrong_version_and_foreign_safetensors_are_refused(tmp_path: Path) -> None:
    good = save_model(small_model(), tmp_path / "good.safetensors").read_bytes()
    v2 = tmp_path / "v2.safetensors"
    v2.write_bytes(_rewrite_meta(good, format_version="2"))
    with pytest.raises(ModelFileError, match=r"v2\.safetensors: model format version '2' is not supported"):
        load_model(v2)
    other = tmp_path / "other.safetensors"
    other.write_bytes(_rewrite_meta(good, format="something-else"))
    with pytest.raises(ModelFileError, match="not a virdo-est model"):
        load_model(other)
    from safetensors.torch import save_file

    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(3)}, plain)
    with pytest.raises(ModelFileError, match="not a virdo-est model"):
        load_model(plain)
    badcfg = tmp_path / "badcfg.safetensors"
    cfg = read_model_metadata(tmp_path / "good.safetensors")["config"]
    cfg["object_net"]["hidden"] = 13
    badcfg.write_bytes(_rewrite_meta(good, config=json.dumps(cfg)))
    with pytest.raises(ModelFileError, match="has shape"):
        load_model(badcfg)


def test_default_model_missing_or_present(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import virdo_est.model.io as io

    monkeypatch.setattr(io, "default_model_path", lambda: tmp_path / "nope.safetensors")
    with pytest.raises(ModelFileError, match="default model is not installed"):
        load_model("default")
    m = small_model()
    save_model(m, tmp_path / "nope.safetensors")
    loaded = load_model()
    assert loaded.object_names == m.object_names


def test_code_statistics_are_recorded_saved_and_become_the_estimators_prior(tmp_path: Path) -> None:
    from virdo_est.estimator import Estimator, EstimatorConfig, SolverConfig

    m = small_model()
    rng = np.random.default_rng(2)
    sets = [rng.normal(size=(5, 3)).astype(np.float32) for _ in range(6)]
    m.record_code_statistics({0: sets})  # the sphere only
    with torch.no_grad():
        codes = np.stack([m.contact_feature(torch.as_tensor(q)[None])[0].double().numpy() for q in sets])
    assert np.allclose(m.objects[0].code_mean, codes.mean(0))
    assert np.allclose(m.objects[0].code_std, codes.std(0))
    assert np.allclose(m.objects[0].code_samples, codes)  # the codes themselves: the cold solves' starts
    assert m.objects[1].code_mean is None
    m2 = load_model(save_model(m, tmp_path / "m.safetensors"))
    assert np.array_equal(m2.objects[0].code_samples, m.objects[0].code_samples)
    assert m2.objects[1].code_samples is None
    assert np.array_equal(m2.objects[0].code_mean, m.objects[0].code_mean)
    assert np.array_equal(m2.objects[0].code_std, m.objects[0].code_std)
    assert m2.objects[1].code_mean is None
    assert m2.objects[1].code_std is None
    # the estimator's default prior: the recorded statistics (std inflated, floored); a broad one without them
    est = Estimator(m2, object="sphere")
    assert est.prior_source == "model"
    assert np.allclose(est._prior_c.mean, codes.mean(0))
    std = np.maximum(1.0 * codes.std(0), 0.02)
    assert np.allclose(np.diag(est._prior_c.precision), 1.0 / std**2)
    broad = Estimator(m2, object="box")
    assert broad.prior_source == "broad"
    assert np.allclose(broad._prior_c.mean, 0.0)
    assert np.allclose(np.diag(broad._prior_c.precision), 0.25)
    given = Estimator(m2, object="sphere", config=EstimatorConfig(solver=SolverConfig(prior_mean=0.5, prior_std=1.0)))
    assert given.prior_source == "config"
    assert np.allclose(given._prior_c.mean, 0.5)


def test_bad_code_statistics_are_refused(tmp_path: Path) -> None:
    m = small_model()
    path = save_model(m, tmp_path / "m.safetensors")
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    table = json.loads(header["__metadata__"]["objects"])
    table[0]["code_mean"] = [0.1, 0.2]  # k = 4 in the config
    table[0]["code_std"] = [0.1, 0.2]
    header["__metadata__"]["objects"] = json.dumps(table)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(struct.pack("<Q", len(h)) + h + raw[8 + n :])
    with pytest.raises(ModelFileError, match="code_mean has 2 values"):
        load_model(bad)
    table[0]["code_mean"] = [0.1] * 4
    table[0]["code_std"] = [0.1] * 4
    table[0]["code_samples"] = [[0.1, 0.2, 0.3]]  # 3 values per code, k = 4
    header["__metadata__"]["objects"] = json.dumps(table)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    bad.write_bytes(struct.pack("<Q", len(h)) + h + raw[8 + n :])
    with pytest.raises(ModelFileError, match="code_samples have 3 values"):
        load_model(bad)


def test_the_per_frame_shape_mesh_is_recorded_saved_and_used_by_the_estimator(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``record_shape_meshes`` (``train`` calls it with the ``ShapeConfig`` defaults) stores the estimator's
    decimated per-frame mesh in the model file; an estimator with those settings takes it from there and
    decimates nothing; other settings, or a file written before, make it on loading — the same mesh."""
    import dataclasses

    import trimesh

    import virdo_est.estimator as est_mod
    from virdo_est.estimator import Estimator, EstimatorConfig, ShapeConfig
    from virdo_est.meshing import SHAPE_MAX_EDGE_M, SHAPE_MAX_VERTICES, shape_mesh

    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.8)  # 2562 vertices, normalised frame
    m = small_model()
    m.objects[0] = dataclasses.replace(m.objects[0], mesh_vertices=ball.vertices, mesh_faces=ball.faces)
    old_path = save_model(m, tmp_path / "old.safetensors")  # before: no shape mesh in the file
    m.record_shape_meshes(SHAPE_MAX_VERTICES, SHAPE_MAX_EDGE_M)
    rec = m.objects[0]
    assert rec.shape_vertices is not None
    assert rec.shape_faces is not None
    assert 0 < len(rec.shape_vertices) < len(ball.vertices)
    m2 = load_model(save_model(m, tmp_path / "m.safetensors"))
    got = m2.objects[0]
    assert got.shape_params == (SHAPE_MAX_VERTICES, SHAPE_MAX_EDGE_M)
    assert np.array_equal(got.shape_vertices, rec.shape_vertices)
    assert np.array_equal(got.shape_faces, rec.shape_faces)

    def decimate(*args: object, **kwargs: object) -> None:
        raise AssertionError("the estimator decimated a mesh the model file holds")

    monkeypatch.setattr(est_mod, "shape_mesh", decimate)
    est = Estimator(m2, object="sphere")
    assert est.shape_mesh_source == "model file"
    assert np.array_equal(est.nominal, rec.shape_vertices)
    monkeypatch.undo()
    other = Estimator(m2, object="sphere", config=EstimatorConfig(shape=ShapeConfig(max_vertices=300)))
    assert other.shape_mesh_source == "computed"
    assert len(other.nominal) < len(rec.shape_vertices)
    before = Estimator(load_model(old_path), object="sphere")
    assert before.shape_mesh_source == "computed"
    assert np.array_equal(before.nominal, rec.shape_vertices)  # the same function, the same settings
    v, f = shape_mesh(ball.vertices.astype(np.float32), ball.faces.astype(np.int32), 300, max_edge=0.6)
    assert np.array_equal(other.nominal, v)
    assert np.array_equal(other.faces, f)
    with pytest.raises(Exception, match="come together"):
        dataclasses.replace(rec, shape_faces=None)
