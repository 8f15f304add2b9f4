"""Analytic training scenes for the model tests: a sphere and a box with force-dependent shear deformations.

Nominal shapes (normalised frame): a sphere of radius 0.55 and a box of half-extents (0.45, 0.3, 0.5). A
load L (3,) bends the shape with the displacement d(x) = β (L_x, L_y, 0) ((x_z + 1) / 2)², which depends
only on z, so a deformed point p has the exact preimage x = p − d(p) (x_z = p_z). The ground-truth implicit
function of the deformed shape is s*(p) = O*(p − d(p)), whose zero level set is exactly the deformed surface
(it is what VIRDO represents, s(p) = O(p + D(p)) with D = −d). The reaction (the model's u) is −L.
"""

from __future__ import annotations

import numpy as np
import torch

from virdo_est.model import ObjectInfo, VirdoModel
from virdo_est.train import Scene, TrainingData

BETA = 0.03  # normalised units of tip shear per newton
HALF = np.array([0.45, 0.3, 0.5])
RADIUS = 0.55


def sdf_true(kind: str, x: torch.Tensor) -> torch.Tensor:
    if kind == "sphere":
        return x.norm(dim=-1) - RADIUS
    q = x.abs() - torch.as_tensor(HALF, dtype=x.dtype)
    return q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)


def displacement(x: torch.Tensor, load: np.ndarray) -> torch.Tensor:
    w = ((x[..., 2] + 1.0) / 2.0) ** 2
    lx, ly = float(load[0]), float(load[1])
    return torch.stack([BETA * lx * w, BETA * ly * w, torch.zeros_like(w)], dim=-1)


def deformed_sdf(kind: str, p: torch.Tensor, load: np.ndarray | None) -> torch.Tensor:
    if load is None:
        return sdf_true(kind, p)
    return sdf_true(kind, p - displacement(p, load))


def surface_samples(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "sphere":
        v = rng.normal(size=(n, 3))
        return RADIUS * v / np.linalg.norm(v, axis=1, keepdims=True)
    areas = np.array([HALF[1] * HALF[2], HALF[0] * HALF[2], HALF[0] * HALF[1]])
    axis = rng.choice(3, size=n, p=np.repeat(areas, 1) / areas.sum())
    pts = rng.uniform(-1, 1, size=(n, 3)) * HALF
    sign = rng.choice([-1.0, 1.0], size=n)
    pts[np.arange(n), axis] = sign * HALF[axis]
    return pts


def make_scene(
    kind: str,
    obj: int,
    load: np.ndarray | None,
    rng: np.random.Generator,
    *,
    n_surface: int = 1500,
    n_near: int = 1500,
    n_uniform: int = 1000,
    name: str = "",
) -> Scene:
    nominal_nodes = surface_samples(kind, n_surface, rng)
    xs = torch.from_numpy(nominal_nodes)
    nodes = (xs + displacement(xs, load)).numpy() if load is not None else nominal_nodes
    near = nodes[rng.integers(0, len(nodes), n_near)] + rng.normal(scale=0.06, size=(n_near, 3))
    uni = rng.uniform(-1, 1, size=(n_uniform, 3))
    pts = np.concatenate([nodes, near, uni]).astype(np.float64)
    p = torch.from_numpy(pts).requires_grad_(True)
    s = deformed_sdf(kind, p, load)
    (g,) = torch.autograd.grad(s.sum(), p)
    on = np.zeros(len(pts), bool)
    on[: len(nodes)] = True
    normals = (g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)).numpy()
    normals[~on] = 0
    sdf = s.detach().numpy()
    sdf[on] = 0.0
    contact = reaction = None
    if load is not None:
        top = nodes[nodes[:, 2] > nodes[:, 2].max() - 0.08]
        contact = top[rng.choice(len(top), size=min(24, len(top)), replace=False)]
        reaction = -np.asarray(load, dtype=np.float64)
    return Scene(
        object_index=obj,
        query_points=pts.astype(np.float32),
        query_sdf=sdf.astype(np.float32),
        query_on_surface=on,
        query_normals=normals.astype(np.float32),
        surface_nodes=nodes,
        contact_points=contact,
        reaction_N=reaction,
        name=name or f"{kind}",
    )


KINDS = ("sphere", "box")
TRAIN_LOADS = [
    np.array(v, dtype=float)
    for v in (
        [3, 0, 0],
        [-3, 0, 0],
        [0, 3, 0],
        [0, -3, 0],
        [2, 2, 0],
        [-2, 2, 0],
        [2, -2, 0],
        [-2, -2, 0],
        [1.5, 0, 0],
        [0, -1.5, 0],
    )
]
TEST_LOADS = [np.array(v, dtype=float) for v in ([2.2, 1.0, 0], [-1.0, -2.5, 0], [0.5, 2.0, 0])]


def analytic_data(seed: int = 0, *, loads: list[np.ndarray] | None = None) -> TrainingData:
    rng = np.random.default_rng(seed)
    objects = []
    nominal = []
    train = []
    val = []
    for i, kind in enumerate(KINDS):
        verts = surface_samples(kind, 50, rng).astype(np.float32)
        objects.append(ObjectInfo(kind, np.zeros(3), 0.1, verts, np.array([[0, 1, 2]])))
        nominal.append(make_scene(kind, i, None, rng, name=f"{kind}/nominal"))
        for j, load in enumerate(loads or TRAIN_LOADS):
            train.append(make_scene(kind, i, load, rng, name=f"{kind}/bc{j}"))
        for j, load in enumerate(TEST_LOADS):
            val.append(make_scene(kind, i, load, rng, name=f"{kind}/test{j}"))
    return TrainingData(objects=objects, nominal=nominal, train=train, val=val)


def heldout_sdf_error(model: VirdoModel, data: TrainingData, *, band: float = 0.1) -> tuple[float, float]:
    """(mean |s − s*| over held-out query points with |s*| < band, mean |s| on held-out surface points)."""
    errs = []
    surf = []
    for scene in data.val:
        kind = KINDS[scene.object_index]
        load = -np.asarray(scene.reaction_N)
        x = torch.from_numpy(scene.query_points)[None]
        with torch.no_grad():
            obj = [scene.object_index]
            to = model.object_params(obj)
            c = model.contact_feature(torch.from_numpy(scene.contact_points)[None])
            z = model.force_code(c, torch.from_numpy(scene.reaction_N.astype(np.float32))[None])
            s = model.sdf_deformed(x, to, model.deform_params(z, obj))[0].double()
        truth = deformed_sdf(kind, x[0].double(), load)
        near = (truth.abs() < band) & ~torch.from_numpy(scene.query_on_surface)
        errs.append(float((s - truth)[near].abs().mean()))
        surf.append(float(s[torch.from_numpy(scene.query_on_surface)].abs().mean()))
    return float(np.mean(errs)), float(np.mean(surf))
