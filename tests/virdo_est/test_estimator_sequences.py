"""Evaluation sequences (virdo_est.sequences) and the latent prior from a dataset's training codes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
import pytest
import trimesh

from virdo_est.errors import VirdoError
from virdo_est.estimator import latent_prior_from_dataset
from virdo_est.sequences import blend_weights, dataset_sequence


def test_blend_weights_visit_every_key_smoothly() -> None:
    w = blend_weights(61, 4, hold=0.3)
    assert len(w) == 61
    assert w[0] == (0, 1, 0.0)
    assert w[-1][1] == 3
    assert w[-1][2] == pytest.approx(1.0)
    # the blended position along the keys is monotone and moves in small steps (no jumps)
    pos = np.array([a + wt for a, _, wt in w])
    assert np.all(np.diff(pos) >= -1e-12)
    # peak speed of the cosine ramp: (π/2) / (1 − hold) key-units per segment, a segment being 20 frames
    assert np.max(np.diff(pos)) <= 3 / 60 * (np.pi / 2) / 0.7 * 1.01
    assert np.max(np.diff(pos)) > 0.5 * 3 / 60
    # each key is held for a while (zero velocity at the keys)
    assert sum(1 for a, _, wt in w if a == 1 and wt == 0.0) >= 2
    with pytest.raises(VirdoError, match="n_frames"):
        blend_weights(0, 3)


@dataclass
class _Obj:
    name: str
    V: np.ndarray
    F: np.ndarray

    def nominal(self) -> dict[str, np.ndarray]:
        return {"mesh_vertices_m": self.V, "mesh_faces": self.F}


@dataclass
class _BC:
    object: str
    bc: int
    split: str
    reaction_N: np.ndarray  # noqa: N815 (the dataset's name)
    V: np.ndarray
    Q: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {"mesh_vertices_m": self.V, "contact_points": self.Q}


class _Dataset:
    """The part of virdo_est.dataset.Dataset the sequences use: a bar bent down (bc 1) and sideways (bc 2)."""

    def __init__(self) -> None:
        bar = trimesh.creation.box(extents=(0.2, 0.02, 0.01))
        bar = bar.subdivide().subdivide()
        V = np.asarray(bar.vertices) + np.array([0.1, 0.0, 0.0])
        F = np.asarray(bar.faces)
        self.objects = [_Obj("bar", V, F)]
        x = V[:, 0]
        bend = (x / 0.2) ** 2
        V1 = V + np.c_[np.zeros_like(x), np.zeros_like(x), -0.02 * bend]
        V2 = V + np.c_[np.zeros_like(x), 0.015 * bend, np.zeros_like(x)]
        q = np.zeros((3, 3), np.float32)
        self.bcs = [
            _BC("bar", 1, "test", np.array([0.0, 0.0, 2.0]), V1, q),
            _BC("bar", 2, "test", np.array([0.0, -1.5, 0.0]), V2, q + 0.1),
            _BC("bar", 3, "train", np.array([1.0, 0.0, 0.0]), V, q + 0.2),
        ]

    def object(self, name: str) -> _Obj:
        return self.objects[0]

    def split(self, split: str, *, object: str | None = None) -> list[_BC]:
        return [b for b in self.bcs if b.split == split and (object is None or b.object == object)]


def test_dataset_sequence_blends_bcs_and_renders_partial_views() -> None:
    ds = _Dataset()
    seq = dataset_sequence(ds, "bar", n_frames=21, rng=np.random.default_rng(0))
    assert len(seq) == 21
    V0 = ds.objects[0].V
    assert np.allclose(seq[0].truth_vertices_m, V0)
    assert np.allclose(seq[0].force_N, 0.0)
    assert np.allclose(seq[10].truth_vertices_m, ds.bcs[0].V)  # the middle key is bc 1, held
    assert np.allclose(seq[10].force_N, ds.bcs[0].reaction_N)
    assert np.allclose(seq[-1].truth_vertices_m, ds.bcs[1].V)
    assert [f.t_ns for f in seq[:3]] == [0, 33_333_333, 66_666_667]
    for f in seq:
        # every frame's truth is a blend of two keys: the force and the shape share the weight
        assert f.points_m.dtype == np.float32
        assert len(f.points_m) > 100
        # the points lie on the true deformed surface (to the depth noise), in the object frame
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(f.truth_vertices_m.astype(np.float32)),
                            o3d.core.Tensor(f.truth_faces.astype(np.uint32)))
        dist = scene.compute_distance(o3d.core.Tensor(f.points_m)).numpy()
        assert np.median(dist) < 2e-3
        # a partial view: the gripper block hides the handle end
        assert f.points_m[:, 0].min() > 0.02
    with pytest.raises(VirdoError, match="no BC 9"):
        dataset_sequence(ds, "bar", bcs=[9], n_frames=3)


def test_latent_prior_from_dataset_uses_the_training_codes() -> None:
    class _Model:
        object_names = ("bar",)

        def contact_feature(self, Q: Any) -> Any:
            import torch

            return torch.stack([Q.mean(1)[:, 0], Q.mean(1)[:, 0] * 2, torch.zeros(1), torch.ones(1)], dim=1)

    ds = _Dataset()
    mean, std = latent_prior_from_dataset(_Model(), ds, "bar", split="test", inflate=2.0, floor=0.01)  # type: ignore[arg-type]
    assert mean == pytest.approx((0.05, 0.1, 0.0, 1.0))
    assert std == pytest.approx((0.1, 0.2, 0.01, 0.01))
    with pytest.raises(VirdoError, match="no 'train' BCs"):
        latent_prior_from_dataset(_Model(), ds, "spoon")  # type: ignore[arg-type]
