"""Training data: the scenes (:class:`Scene`, :class:`TrainingData`), their adapter from a dataset directory
(:func:`training_data_from_dataset`), the unloaded scenes of stage 2 and the per-step batches.

All geometry is in the normalised object frame (see docs/interfaces.md), float32.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from virdo_est.errors import ConfigError, DatasetError
from virdo_est.model.virdo import ObjectInfo


@dataclass(frozen=True)
class Scene:
    """One training scene: a nominal shape (no contact) or a deformed one (a boundary condition).

    All arrays in the normalised object frame: ``query_points`` (P, 3) float32; ``query_sdf`` (P,) float32,
    normalised units, negative inside; ``query_on_surface`` (P,) bool; ``query_normals`` (P, 3) float32, unit
    on-surface; ``surface_nodes`` (S, 3) float32 (deformed positions for a BC, in the nominal order);
    ``contact_points`` (Mc, 3) float32 or None (nominal); ``reaction_N`` (3,) float64 newtons, object frame
    (the fixture's force on the tool, the model's u) or None (nominal).
    """

    object_index: int
    query_points: np.ndarray
    query_sdf: np.ndarray
    query_on_surface: np.ndarray
    query_normals: np.ndarray
    surface_nodes: np.ndarray
    contact_points: np.ndarray | None = None
    reaction_N: np.ndarray | None = None  # noqa: N815 (unit suffix, docs/interfaces.md)
    name: str = ""

    def __post_init__(self) -> None:
        label = self.name or f"scene of object {self.object_index}"
        pts = np.asarray(self.query_points, dtype=np.float32)
        p = pts.shape[0] if pts.ndim == 2 else -1
        if pts.ndim != 2 or pts.shape[1] != 3 or p == 0:
            raise DatasetError(f"{label}: query_points must be (P, 3) with P > 0, got {pts.shape}")
        checks: dict[str, tuple[np.ndarray, tuple[int, ...]]] = {
            "query_sdf": (np.asarray(self.query_sdf, dtype=np.float32), (p,)),
            "query_on_surface": (np.asarray(self.query_on_surface, dtype=bool), (p,)),
            "query_normals": (np.asarray(self.query_normals, dtype=np.float32), (p, 3)),
        }
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise DatasetError(f"{label}: {name} must have shape {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)
        nodes = np.asarray(self.surface_nodes, dtype=np.float32)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] == 0:
            raise DatasetError(f"{label}: surface_nodes must be (S, 3) with S > 0, got {nodes.shape}")
        if not (np.isfinite(pts).all() and np.isfinite(self.query_sdf).all() and np.isfinite(nodes).all()):
            raise DatasetError(f"{label}: query_points, query_sdf or surface_nodes hold NaN/inf")
        if not self.query_on_surface.any():
            raise DatasetError(f"{label}: no on-surface query point (query_on_surface is all False)")
        object.__setattr__(self, "query_points", pts)
        object.__setattr__(self, "surface_nodes", nodes)
        if (self.contact_points is None) != (self.reaction_N is None):
            raise DatasetError(f"{label}: contact_points and reaction_N must both be given or both be None")
        if self.contact_points is not None:
            q = np.asarray(self.contact_points, dtype=np.float32)
            if q.ndim != 2 or q.shape[1] != 3 or q.shape[0] == 0:
                raise DatasetError(f"{label}: contact_points must be (Mc, 3) with Mc > 0, got {q.shape}")
            u = np.asarray(self.reaction_N, dtype=np.float64)
            if u.shape != (3,) or not np.isfinite(u).all():
                raise DatasetError(f"{label}: reaction_N must be a finite (3,) vector, got {u!r}")
            object.__setattr__(self, "contact_points", q)
            object.__setattr__(self, "reaction_N", u)

    @property
    def deformed(self) -> bool:
        return self.contact_points is not None


@dataclass(frozen=True)
class TrainingData:
    """Everything training needs: the object table, one nominal scene per object (``nominal[i]`` has
    ``object_index == i``), the deformed training scenes and optional held-out ones (``val``, used for
    early stopping of the deformation stage)."""

    objects: list[ObjectInfo]
    nominal: list[Scene]
    train: list[Scene]
    val: list[Scene] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.objects:
            raise DatasetError("training data has no objects")
        if len(self.nominal) != len(self.objects):
            raise DatasetError(f"training data needs one nominal scene per object ({len(self.objects)}), got "
                               f"{len(self.nominal)}")
        for i, s in enumerate(self.nominal):
            if s.object_index != i or s.deformed:
                raise DatasetError(f"nominal scene {i} must be the undeformed scene of object {i}")
        for s in [*self.train, *self.val]:
            if not s.deformed:
                raise DatasetError(
                    f"{s.name or 'a train/val scene'}: deformed scenes need contact_points and reaction_N"
                )
            if not 0 <= s.object_index < len(self.objects):
                raise DatasetError(
                    f"{s.name}: object_index {s.object_index} outside 0..{len(self.objects) - 1}"
                )


@dataclass(frozen=True)
class _Batch:
    obj: Tensor  # (B,) long
    x: Tensor  # (B, P, 3)
    sdf: Tensor  # (B, P)
    on: Tensor  # (B, P) bool
    normals: Tensor  # (B, P, 3)
    valid: Tensor  # (B, P) bool
    Q: Tensor | None  # (B, Mc, 3)
    Q_mask: Tensor | None  # (B, Mc) bool
    u: Tensor | None  # (B, 3)
    scenes: tuple[Scene, ...]


def _make_batch(scenes: Sequence[Scene], points: int, rng: np.random.Generator) -> _Batch:
    picks = []
    for s in scenes:
        n = s.query_points.shape[0]
        if points <= 0:
            picks.append(np.arange(n))
        else:
            picks.append(rng.choice(n, size=points, replace=n < points))
    P = max(len(p) for p in picks)
    B = len(scenes)
    x = np.zeros((B, P, 3), np.float32)
    sdf = np.zeros((B, P), np.float32)
    on = np.zeros((B, P), bool)
    nrm = np.zeros((B, P, 3), np.float32)
    valid = np.zeros((B, P), bool)
    for b, (s, idx) in enumerate(zip(scenes, picks, strict=True)):
        k = len(idx)
        x[b, :k] = s.query_points[idx]
        sdf[b, :k] = s.query_sdf[idx]
        on[b, :k] = s.query_on_surface[idx]
        nrm[b, :k] = s.query_normals[idx]
        valid[b, :k] = True
    Q = Q_mask = u = None
    if scenes[0].deformed:
        Mc = max(s.contact_points.shape[0] for s in scenes)  # type: ignore[union-attr]
        q = np.zeros((B, Mc, 3), np.float32)
        qm = np.zeros((B, Mc), bool)
        uu = np.zeros((B, 3), np.float32)
        for b, s in enumerate(scenes):
            cp = s.contact_points
            assert cp is not None
            q[b, : len(cp)] = cp
            qm[b, : len(cp)] = True
            uu[b] = np.asarray(s.reaction_N, dtype=np.float32)
        Q, Q_mask, u = torch.from_numpy(q), torch.from_numpy(qm), torch.from_numpy(uu)
    return _Batch(
        obj=torch.tensor([s.object_index for s in scenes], dtype=torch.long),
        x=torch.from_numpy(x), sdf=torch.from_numpy(sdf), on=torch.from_numpy(on),
        normals=torch.from_numpy(nrm), valid=torch.from_numpy(valid), Q=Q, Q_mask=Q_mask, u=u,
        scenes=tuple(scenes),
    )


def _spread(items: Sequence[Scene], k: int) -> list[Scene]:
    if len(items) <= k:
        return list(items)
    idx = np.linspace(0, len(items) - 1, k).round().astype(int)
    return [items[i] for i in idx]


def training_data_from_dataset(
    dataset: Any, *, max_bcs_per_object: int | None = None, val_split: str = "train"
) -> TrainingData:
    """Adapter: a dataset directory (path) or a loaded ``virdo_est.dataset.Dataset`` → :class:`TrainingData`.

    Train-split BCs become ``train`` scenes, ``val``-split BCs (a user tool's validation blends, never trained
    on) ``val`` scenes: early stopping of the deformation stage watches them. ``val_split`` says what it watches
    when there are none: ``"train"`` (default) the training BCs, so the test split stays unseen until
    evaluation; ``"test"`` puts the test-split BCs in ``val`` too (model selection then sees them, which makes
    test metrics optimistic).
    The object table takes ``center_m``/``scale_m`` from the manifest and the nominal mesh from
    ``nominal.npz`` (``mesh_vertices_m`` converted to the normalised frame, ``mesh_faces``).
    """
    if isinstance(dataset, str | os.PathLike):
        from virdo_est.dataset import load_dataset

        dataset = load_dataset(dataset)
    objects: list[ObjectInfo] = []
    nominal: list[Scene] = []
    index: dict[str, int] = {}
    for i, entry in enumerate(dataset.objects):
        arr = entry.nominal()
        center = np.asarray(entry.center_m, dtype=np.float64)
        scale = float(entry.scale_m)
        verts = ((np.asarray(arr["mesh_vertices_m"], np.float64) - center) / scale).astype(np.float32)
        fixture = (getattr(entry, "meta", None) or {}).get("fixture_box_m")
        objects.append(ObjectInfo(name=entry.name, center_m=center, scale_m=scale, mesh_vertices=verts,
                                  mesh_faces=np.asarray(arr["mesh_faces"], np.int32),
                                  fixture_box_m=None if fixture is None else np.asarray(fixture, np.float64)))
        nominal.append(_scene_from_arrays(arr, i, f"{entry.name}/nominal", deformed=False))
        index[entry.name] = i
    if val_split not in ("train", "test"):
        raise ConfigError(f"val_split must be 'train' or 'test', got {val_split!r}")
    train_s: list[Scene] = []
    val_s: list[Scene] = []
    counts: dict[str, int] = {}
    for bc in dataset.bcs:
        if bc.object not in index:
            raise DatasetError(f"BC {bc.bc} names an unknown object {bc.object!r}")
        if bc.split == "test" and val_split != "test":
            continue
        if bc.split == "train" and max_bcs_per_object is not None:
            if counts.get(bc.object, 0) >= max_bcs_per_object:
                continue
            counts[bc.object] = counts.get(bc.object, 0) + 1
        scene = _scene_from_arrays(bc.arrays(), index[bc.object], f"{bc.object}/bc_{bc.bc:03d}",
                                   deformed=True, reaction=np.asarray(bc.reaction_N, np.float64))
        (train_s if bc.split == "train" else val_s).append(scene)
    return TrainingData(objects=objects, nominal=nominal, train=train_s, val=val_s)


def unloaded_scenes(data: TrainingData, per_object: int) -> list[Scene]:
    """``per_object`` unloaded scenes of each object that has training BCs: the nominal scene's query points,
    SDF and surface with u = 0 and the contact set of one of the object's training BCs (spread over them)."""
    out: list[Scene] = []
    for nominal in data.nominal:
        bcs = [s for s in data.train if s.object_index == nominal.object_index and s.contact_points is not None]
        for j, bc in enumerate(_spread(bcs, per_object)):
            out.append(dataclasses.replace(
                nominal, contact_points=bc.contact_points, reaction_N=np.zeros(3),
                name=f"{nominal.name or nominal.object_index}/unloaded_{j}",
            ))
    return out


def _scene_from_arrays(
    arr: dict[str, np.ndarray], obj: int, name: str, *, deformed: bool, reaction: np.ndarray | None = None
) -> Scene:
    try:
        return Scene(
            object_index=obj,
            query_points=arr["query_points"],
            query_sdf=arr["query_sdf"],
            query_on_surface=arr["query_on_surface"],
            query_normals=arr["query_normals"],
            surface_nodes=arr["surface_nodes"],
            contact_points=arr["contact_points"] if deformed else None,
            reaction_N=(reaction if reaction is not None else arr["reaction_N"]) if deformed else None,
            name=name,
        )
    except KeyError as exc:
        raise DatasetError(f"{name}: missing array {exc.args[0]!r}") from None
