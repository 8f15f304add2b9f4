"""Two-stage VIRDO training from in-memory scenes (or a dataset directory).

Stage 1 (``nominal``) pre-trains the object codes α and the object hyper-network Ψ_o on the nominal shapes.
Stage 2 (``deform``) trains the force module F and the deformation hyper-network Ψ_d with O and α frozen
(``TrainConfig.unfreeze_object`` fine-tunes them too, at ``object_lr``). Both stages: Adam, several scenes
per step, a random subsample of query points per scene and step, seeded (the sampling of epoch e of stage s
depends only on (seed, s, e), so a resumed run continues exactly as an uninterrupted one), a tqdm progress
bar, a validation Chamfer distance every ``val_every`` epochs with early stopping (the best weights are kept),
resumable checkpoints (one safetensors file, JSON state in its metadata; no pickle) and loss curves
(CSV + PNG).

All geometry is in the normalised object frame (see docs/interfaces.md), float32.

Library entry points: :func:`train` (in-memory :class:`TrainingData`), :func:`training_data_from_dataset`
(adapter from a dataset directory written by ``virdo_est.dataset``) and :func:`train_dataset` (both, plus the
outputs next to the model file; the ``virdo-est train`` command is a skin over it).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
import struct
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from virdo_est.errors import ConfigError, DatasetError, ModelFileError
from virdo_est.files import atomic_write, atomic_write_figure
from virdo_est.model.config import ModelConfig, _build
from virdo_est.model.hyper import HypoParams
from virdo_est.model.io import save_model
from virdo_est.model.losses import (
    LossWeights,
    chamfer_distance,
    correction_prior,
    hypo_prior,
    latent_prior,
    sdf_terms,
    spatial_gradient,
)
from virdo_est.model.virdo import ObjectInfo, VirdoModel

CHECKPOINT_FORMAT = "virdo-est-checkpoint"
CHECKPOINT_VERSION = 1
STAGES: tuple[str, ...] = ("nominal", "deform")
MAX_NEAR_FRACTION = 0.3
CPU_SDF_WEIGHT = 3e4
"""On-surface weight of the shipped CPU schedules (equal to the off-surface weight k_inter). The public 6e6
(200× k_inter) drives short schedules into the trivial s ≈ 0 minimum. Measured, 300–600 Adam steps at lr
1e-3: analytic sphere/box (H = 32, 96) off-surface L1 stays 0.20 at 6e6, reaches 0.015–0.025 at 1e5; the
built-in tools (cpu profile, quick dataset, whose off-surface samples are mostly near the surface) stay at
the s ≈ 0 minimum even at 1e5 (off L1 0.048 after 400 steps) and learn at 3e4 (0.010 after 300 steps,
83 % of inside points predicted inside)."""


# ---------------------------------------------------------------------------------------------- data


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


# ---------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class StageConfig:
    """Schedule and losses of one training stage."""

    epochs: int = 100
    """Maximum number of epochs (one epoch = every scene of the stage once)."""
    lr: float = 1e-4
    """Adam learning rate of the trained networks."""
    scenes_per_step: int = 4
    """Scenes per optimiser step (a batch of scenes; the last batch of an epoch may be smaller)."""
    points_per_scene: int = 4000
    """Query points drawn per scene and step (with replacement only if the scene has fewer); 0 = all."""
    val_every: int = 10
    """Validate (Chamfer distance of the reconstruction) every this many epochs, and after the last."""
    patience: int = 0
    """Stop after this many validations without improvement of the best CD (0 = never stop early)."""
    min_improvement: float = 0.01
    """A validation improves on the best only if it is lower by at least this fraction."""
    time_budget_s: float = 0.0
    """Stop the stage after the epoch that passes this many seconds (0 = no limit)."""
    min_steps: int = 0
    """Raise ``epochs`` (and ``val_every`` in proportion, so that early stopping judges the same number of
    steps) until the stage makes at least this many optimiser steps, within ``time_budget_s``: a schedule in
    epochs starves a small dataset (a user's tool with 8 load cases gets a fifteenth of the built-in dataset's
    steps at the same epochs). 0 = epochs as given."""
    losses: LossWeights = field(default_factory=LossWeights)
    """Loss weights of this stage (Chamfer and minimal-correction terms are used by ``deform`` only)."""


@dataclass(frozen=True)
class ValidationConfig:
    """The validation metric: bidirectional mean-squared CD (normalised units²) between the marching-cubes
    vertices of the predicted SDF on a ``resolution``³ grid over [−1, 1]³ and the true surface nodes."""

    resolution: int = 128
    """Grid points per axis (evaluated narrow-band; the built-in tools are ~0.02–0.08 thick, normalised)."""
    max_scenes: int = 6
    """At most this many validation scenes (spread evenly over the list)."""
    max_points: int = 4000
    """Subsample both clouds to at most this many points (seeded)."""


def _nominal_stage() -> StageConfig:
    return StageConfig(epochs=10000, lr=1e-4, scenes_per_step=6, points_per_scene=0, val_every=500,
                       patience=3)


def _deform_stage() -> StageConfig:
    return StageConfig(epochs=4000, lr=5e-5, scenes_per_step=1, points_per_scene=0, val_every=500, patience=3)


@dataclass(frozen=True)
class TrainConfig:
    """The whole training run. Defaults are the public code's schedule (``TrainConfig.for_profile`` gives
    the CPU schedules this project ships)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Network sizes (``ModelConfig.profile``)."""
    nominal: StageConfig = field(default_factory=_nominal_stage)
    """Stage 1: O and α on the nominal shapes."""
    deform: StageConfig = field(default_factory=_deform_stage)
    """Stage 2: F and Ψ_d with O and α frozen."""
    unfreeze_object: bool = False
    """Also fine-tune α and Ψ_o in stage 2 (the paper's "end-to-end"; the public code keeps them frozen)."""
    object_lr: float = 1e-5
    """Adam learning rate of α and Ψ_o when ``unfreeze_object``."""
    seed: int = 300
    """Seed of the network init and of all sampling (the public code's 300)."""
    checkpoint_every: int = 25
    """Write the resumable checkpoint every this many epochs (and at the end of each stage)."""
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    """The validation CD used for early stopping."""
    unloaded_scenes: int = 0
    """Per object, this many unloaded scenes added to stage 2 (u = 0, the nominal shape's SDF as the deformed
    one, the contact set of one of the object's training BCs: zero load deforms nothing, wherever the
    contact): the paper head's only way to learn zero at zero load. The linear head needs none."""

    @classmethod
    def for_profile(cls, profile: str = "cpu", *, quick: bool = False, head: str | None = None) -> TrainConfig:
        """The shipped schedules.

        ``cpu``: the cpu network profile; Adam lr 1e-3 (stage 1) / 5e-4 (stage 2) — the public 1e-4 / 5e-5
        are far too slow for a CPU-hour; on-surface weight :data:`CPU_SDF_WEIGHT`; stage 1 takes 2 scenes ×
        3000 points per step (many small steps fit the nominal shapes faster than few large ones), stage 2
        4 scenes × 3000 points; each stage is capped in wall time (15 + 40 min) so 6 objects × 20 BCs train
        in ≤ 60 min on 2 cores. ``paper``: the paper-sized network with the public code's schedule (GPU-sized).
        ``quick``: ~1 minute in all (smoke runs).
        """
        model = ModelConfig.profile(profile)
        if head is not None:
            model = dataclasses.replace(model, deform_head=head)
        if profile == "paper" and not quick:
            return cls(model=model)
        losses = LossWeights(sdf=CPU_SDF_WEIGHT)
        nominal = StageConfig(epochs=2000, lr=1e-3, scenes_per_step=2, points_per_scene=3000, val_every=100,
                              patience=5, time_budget_s=900.0, losses=losses)
        deform = StageConfig(epochs=150, lr=5e-4, scenes_per_step=4, points_per_scene=3000, val_every=10,
                             patience=5, time_budget_s=2400.0, losses=losses,
                             min_steps=4500)  # the built-in dataset's 120 scenes at 150 epochs
        if quick:
            nominal = dataclasses.replace(nominal, epochs=150, val_every=50, points_per_scene=2000,
                                          time_budget_s=25.0)
            deform = dataclasses.replace(deform, epochs=6, val_every=3, points_per_scene=1500, min_steps=0,
                                         time_budget_s=30.0)
        return cls(model=model, nominal=nominal, deform=deform,
                   validation=ValidationConfig(resolution=64 if quick else 128))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; ConfigError naming a bad key."""
        return _build(cls, data, "train")

    def stage(self, name: str) -> StageConfig:
        return self.nominal if name == "nominal" else self.deform


# ---------------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class EpochRecord:
    """One row of the loss curves: means over the epoch's steps of every loss term; ``val_cd`` where
    validated (NaN otherwise), normalised units²."""

    stage: str
    epoch: int
    steps: int
    seconds: float
    loss: float
    terms: dict[str, float]
    val_cd: float


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns: the trained model (best validated weights of each stage), the loss
    history, the best validation CD per stage (normalised units²), epochs run and wall time per stage."""

    model: VirdoModel
    history: list[EpochRecord]
    best_val_cd: dict[str, float]
    epochs_run: dict[str, int]
    seconds: dict[str, float]
    stopped_early: dict[str, bool]
    config: TrainConfig
    warnings: tuple[str, ...] = ()
    """Problems found at the end of a stage (dead or constant contact features, by object)."""
    notes: tuple[str, ...] = ()
    """How the schedule was adapted to the data (epochs raised for a small dataset, :attr:`StageConfig.min_steps`)."""


def effective_stage(st: StageConfig, scenes: int) -> StageConfig:
    """``st`` with its epochs (and validation period) raised by a whole factor so that ``scenes`` scenes make
    at least ``st.min_steps`` optimiser steps (:attr:`StageConfig.min_steps`); ``st`` itself when they do."""
    per_epoch = max(1, math.ceil(scenes / st.scenes_per_step))
    if st.min_steps <= 0 or st.epochs * per_epoch >= st.min_steps:
        return st
    factor = math.ceil(st.min_steps / (st.epochs * per_epoch))
    return dataclasses.replace(st, epochs=st.epochs * factor, val_every=st.val_every * factor)


# ---------------------------------------------------------------------------------------------- batches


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


# ---------------------------------------------------------------------------------------------- losses


def nominal_loss(model: VirdoModel, batch: _Batch, weights: LossWeights) -> dict[str, Tensor]:
    """Stage-1 loss terms for a batch of nominal scenes (each a weighted scalar; their sum is the loss)."""
    x = batch.x.clone().requires_grad_(True)
    theta_o = model.object_params(batch.obj)
    s = model.sdf_nominal(x, theta_o)
    grad = spatial_gradient(s, x) if weights.normal or weights.eikonal else None
    terms = sdf_terms(s, grad, gt=batch.sdf, on_surface=batch.on, normals=batch.normals, valid=batch.valid,
                      weights=weights)
    terms["hypo"] = weights.hypo * hypo_prior([theta_o])
    terms["latent"] = weights.latent * latent_prior([model.object_codes(batch.obj)])
    return terms


def deform_loss(
    model: VirdoModel,
    batch: _Batch,
    weights: LossWeights,
    *,
    nominal_nodes: Sequence[np.ndarray],
    rng: np.random.Generator,
    object_trainable: bool,
) -> dict[str, Tensor]:
    """Stage-2 loss terms for a batch of deformed scenes.

    SDF terms through D (s = O(x + D(x)), normals w.r.t. x); Chamfer between the scene's on-surface query
    points moved by D and as many points drawn from the object's nominal surface (``nominal_nodes[i]``
    (S, 3)); the minimal-correction prior; hypo prior on θ_d (and θ_o when trainable); latent priors on z,
    c (and α when trainable).
    """
    assert batch.Q is not None
    assert batch.u is not None
    x = batch.x.clone().requires_grad_(True)
    if object_trainable:
        theta_o = model.object_params(batch.obj)
    else:
        with torch.no_grad():
            theta_o = model.object_params(batch.obj).detach()
    alpha = model.object_codes(batch.obj)
    c = model.contact_feature(batch.Q, batch.Q_mask)
    z = model.force_code(c, batch.u)
    theta_d = model.deform_params(z, batch.obj, batch.u, alpha=alpha if object_trainable else alpha.detach())
    D = model.deformation(x, theta_d)
    s = model.sdf_nominal(x + D, theta_o)
    grad = spatial_gradient(s, x) if weights.normal or weights.eikonal else None
    terms = sdf_terms(s, grad, gt=batch.sdf, on_surface=batch.on, normals=batch.normals, valid=batch.valid,
                      weights=weights)
    if weights.chamfer:
        cds = []
        for b, scene in enumerate(batch.scenes):
            sel = batch.on[b] & batch.valid[b]
            moved = (x[b] + D[b])[sel]
            target_all = nominal_nodes[scene.object_index]
            n = int(moved.shape[0])
            pick = rng.choice(len(target_all), size=min(n, len(target_all)), replace=False)
            target = torch.from_numpy(target_all[pick])
            tree = cKDTree(target_all[pick].astype(np.float64))
            cds.append(chamfer_distance(moved, target, tree_b=tree))
        terms["chamfer"] = weights.chamfer * torch.stack(cds).mean()
    if weights.correction:
        terms["correction"] = weights.correction * correction_prior(D, batch.valid, batch.on,
                                                                    weights.correction_form)
    hyp = [theta_d, theta_o] if object_trainable else [theta_d]
    terms["hypo"] = weights.hypo * sum(hypo_prior([p]) for p in hyp)  # type: ignore[assignment]
    codes = [z, c, alpha] if object_trainable else [z, c]
    terms["latent"] = weights.latent * latent_prior(codes)
    return terms


# ---------------------------------------------------------------------------------------------- validation


def reconstruction_cd(
    sdf_fn: Callable[[Tensor], Tensor], truth: np.ndarray, *, resolution: int, max_points: int,
    rng: np.random.Generator, inside_points: np.ndarray | None = None,
) -> float:
    """Bidirectional mean-squared CD (normalised units²) between the marching-cubes vertices of ``sdf_fn``
    on a ``resolution``³ grid over [−1, 1]³ and ``truth`` (S, 3); ``inf`` when the zero level set is empty.

    sdf_fn maps points (1, N, 3) → SDF (1, N). The grid is evaluated coarse-to-fine near the surface
    (:func:`virdo_est.meshing.reconstruct`), so thin tools (a few hundredths thick in normalised units) get
    the fine resolution they need at a fraction of R³ evaluations. ``inside_points`` (K, 3), points known
    to be inside the true shape: if the SDF is positive at all of them the shape has not formed yet and
    ``inf`` is returned without meshing. Likewise when more than :data:`MAX_NEAR_FRACTION` of a 33³ grid
    lies within one coarse cell diagonal of the zero level (an untrained SDF is near 0 everywhere, which
    would make the narrow band refine the whole grid; a distance-like field of a tool has a few %).
    """
    from virdo_est.meshing import GridConfig, reconstruct

    def numpy_sdf(points: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return sdf_fn(torch.from_numpy(np.ascontiguousarray(points, np.float32))[None])[0].numpy()

    if inside_points is not None and len(inside_points) and not (numpy_sdf(inside_points) < 0).any():
        return math.inf
    axis = np.linspace(-1.0, 1.0, 33, dtype=np.float32)
    coarse = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    near = float(np.mean(np.abs(numpy_sdf(coarse)) < 2.0 * np.sqrt(3.0) / 32))
    if near > MAX_NEAR_FRACTION:
        return math.inf
    mesh, _ = reconstruct(numpy_sdf, GridConfig(resolution=resolution))
    verts = mesh.vertices.astype(np.float64)
    if len(verts) == 0:
        return math.inf
    if len(verts) > max_points:
        verts = verts[rng.choice(len(verts), size=max_points, replace=False)]
    gt = truth if len(truth) <= max_points else truth[rng.choice(len(truth), size=max_points, replace=False)]
    d1, _ = cKDTree(gt).query(verts)
    d2, _ = cKDTree(verts).query(gt)
    return float(np.mean(d1**2) + np.mean(d2**2))


def _spread(items: Sequence[Scene], k: int) -> list[Scene]:
    if len(items) <= k:
        return list(items)
    idx = np.linspace(0, len(items) - 1, k).round().astype(int)
    return [items[i] for i in idx]


def _inside(scene: Scene) -> np.ndarray:
    return scene.query_points[scene.query_sdf < 0]


def _nominal_fn(model: VirdoModel, theta_o: HypoParams, x: Tensor) -> Tensor:
    return model.sdf_nominal(x, theta_o)


def _deformed_fn(model: VirdoModel, theta_o: HypoParams, theta_d: HypoParams, x: Tensor) -> Tensor:
    return model.sdf_deformed(x, theta_o, theta_d)


def validate(model: VirdoModel, stage: str, data: TrainingData, config: TrainConfig, epoch: int) -> float:
    """Mean validation CD of the stage's validation scenes (nominal shapes / held-out BCs, else train BCs)."""
    vc = config.validation
    rng = np.random.default_rng([config.seed, 7, STAGES.index(stage), epoch])
    model.eval()
    cds = []
    if stage == "nominal":
        for scene in _spread(data.nominal, vc.max_scenes):
            with torch.no_grad():
                theta_o = model.object_params([scene.object_index])
            fn = functools.partial(_nominal_fn, model, theta_o)
            cds.append(reconstruction_cd(fn, scene.surface_nodes, resolution=vc.resolution,
                                         max_points=vc.max_points, rng=rng, inside_points=_inside(scene)))
    else:
        for scene in _spread(data.val or data.train, vc.max_scenes):
            obj = [scene.object_index]
            with torch.no_grad():
                theta_o = model.object_params(obj)
                c = model.contact_feature(torch.from_numpy(np.asarray(scene.contact_points))[None])
                u = torch.from_numpy(np.asarray(scene.reaction_N, np.float32))[None]
                theta_d = model.deform_params(model.force_code(c, u), obj, u)
            fn = functools.partial(_deformed_fn, model, theta_o, theta_d)
            cds.append(reconstruction_cd(fn, scene.surface_nodes, resolution=vc.resolution,
                                         max_points=vc.max_points, rng=rng, inside_points=_inside(scene)))
    model.train()
    return float(np.mean(cds)) if cds else math.nan


# ---------------------------------------------------------------------------------------------- checkpoints


def _trainable(
    model: VirdoModel, stage: str, config: TrainConfig
) -> list[tuple[str, list[torch.nn.Parameter], float]]:
    st = config.stage(stage)
    if stage == "nominal":
        return [("object", [*model.object_codes.parameters(), *model.object_hyper.parameters()], st.lr)]
    groups = [("deform", [*model.force.parameters(), *model.deform_hyper.parameters()], st.lr)]
    if config.unfreeze_object:
        groups.append(("object", [*model.object_codes.parameters(), *model.object_hyper.parameters()],
                       config.object_lr))
    return groups


def _make_optimizer(model: VirdoModel, stage: str, config: TrainConfig) -> torch.optim.Adam:
    groups = _trainable(model, stage, config)
    return torch.optim.Adam([{"params": p, "lr": lr, "name": n} for n, p, lr in groups])


@dataclass
class _State:
    stage: str = "nominal"
    epoch: int = 0  # epochs completed in this stage
    best: float = math.inf
    bad_validations: int = 0
    stage_seconds: float = 0.0
    finished: list[str] = field(default_factory=list)
    history: list[EpochRecord] = field(default_factory=list)
    best_val_cd: dict[str, float] = field(default_factory=dict)
    epochs_run: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    stopped_early: dict[str, bool] = field(default_factory=dict)


def _state_to_json(state: _State) -> str:
    d = dataclasses.asdict(state)
    return json.dumps(d, allow_nan=True)


def _state_from_json(text: str) -> _State:
    d = json.loads(text)
    d["history"] = [EpochRecord(**r) for r in d["history"]]
    return _State(**d)


def save_checkpoint(
    path: Path, model: VirdoModel, optimizer: torch.optim.Adam, *, best_state: dict[str, Tensor] | None,
    state: _State, config: TrainConfig,
) -> None:
    """Write the resumable checkpoint (one safetensors file; JSON state and config in its metadata)."""
    from safetensors.torch import save as st_save

    tensors: dict[str, Tensor] = {
        f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()
    }
    if best_state is not None:
        tensors.update({f"best.{k}": v.contiguous().clone() for k, v in best_state.items()})
    opt = optimizer.state_dict()
    for pid, st in opt["state"].items():
        for key, value in st.items():
            tensors[f"optim.{pid}.{key}"] = torch.as_tensor(value).detach().contiguous().clone().reshape(-1) \
                if key == "step" else value.detach().contiguous().clone()
    groups = [dict(g) for g in opt["param_groups"]]
    meta = {
        "format": CHECKPOINT_FORMAT,
        "format_version": str(CHECKPOINT_VERSION),
        "config": json.dumps(config.to_dict()),
        "state": _state_to_json(state),
        "optimizer_groups": json.dumps(groups),
        "objects": json.dumps([{"name": o.name} for o in model.objects]),
    }
    atomic_write(path, st_save(tensors, metadata=meta))


def load_checkpoint(path: Path) -> tuple[dict[str, str], dict[str, Tensor]]:
    """Read a checkpoint written by :func:`save_checkpoint` → (metadata, tensors); ModelFileError if bad."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    try:
        data = path.read_bytes()
        tensors = st_load(data)
        (n,) = struct.unpack("<Q", data[:8])
        meta = json.loads(data[8 : 8 + n]).get("__metadata__", {})
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no checkpoint to resume from") from None
    except (SafetensorError, ValueError, OSError, struct.error) as exc:
        raise ModelFileError(f"{path}: corrupt checkpoint ({' '.join(str(exc).split())})") from None
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("format_version") != str(CHECKPOINT_VERSION):
        raise ModelFileError(f"{path}: not a virdo-est checkpoint of version {CHECKPOINT_VERSION}")
    return meta, tensors


def _restore_optimizer(optimizer: torch.optim.Adam, meta: dict[str, str], tensors: dict[str, Tensor]) -> None:
    groups = json.loads(meta["optimizer_groups"])
    state: dict[int, dict[str, Tensor]] = {}
    for name, value in tensors.items():
        if not name.startswith("optim."):
            continue
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = value.reshape(()) if key == "step" else value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def _config_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_differences(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}")
    return out


# ---------------------------------------------------------------------------------------------- training


def train(
    data: TrainingData,
    *,
    config: TrainConfig | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[EpochRecord], None] | None = None,
) -> TrainResult:
    """Train a VIRDO model on ``data`` (both stages) and return it with its loss history.

    checkpoint: path of the resumable checkpoint file (written every ``config.checkpoint_every`` epochs and
    at each stage's end; None = no checkpoints); resume: continue from it (ModelFileError if it is missing
    or bad, ConfigError if it was made with another config, apart from epoch counts and time budgets);
    progress: show a tqdm bar; on_epoch: called with every epoch's record. Resuming a finished run with
    more deformation epochs continues that stage (unless it had stopped early); finished stages are not
    re-run otherwise.
    """
    config = config or TrainConfig.for_profile("cpu")
    ckpt = Path(checkpoint) if checkpoint is not None else None
    torch.manual_seed(config.seed)
    model = VirdoModel(config.model, data.objects)
    reactions = np.stack([np.asarray(s.reaction_N) for s in data.train]) if data.train else np.zeros((1, 3))
    model.set_force_statistics(reactions)  # before the unloaded scenes: their zeros carry no scale
    if config.unloaded_scenes > 0:
        data = dataclasses.replace(data, train=data.train + unloaded_scenes(data, config.unloaded_scenes))
    state = _State()
    resumed: tuple[dict[str, str], dict[str, Tensor]] | None = None
    if resume:
        if ckpt is None:
            raise ConfigError("resume needs a checkpoint path")
        meta, tensors = load_checkpoint(ckpt)
        saved_cfg = json.loads(meta["config"])
        diffs = [d for d in _config_differences(saved_cfg, json.loads(json.dumps(config.to_dict())))
                 if not d.endswith((".epochs", ".time_budget_s"))]
        if diffs:
            raise ConfigError(f"{ckpt}: the checkpoint was made with another training config (differs in "
                              f"{', '.join(diffs[:3])})")
        names = [o["name"] for o in json.loads(meta["objects"])]
        if names != [o.name for o in data.objects]:
            raise ConfigError(f"{ckpt}: the checkpoint's objects {names} differ from the data's")
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        state = _state_from_json(meta["state"])
        resumed = (meta, tensors)
        final = STAGES[-1]
        planned = effective_stage(config.stage(final), len(data.train)).epochs
        if (final in state.finished and state.stage == final and not state.stopped_early.get(final, False)
                and planned > state.epochs_run.get(final, 0)):
            state.finished.remove(final)  # a finished run asked for more epochs: continue its last stage

    nominal_nodes = [s.surface_nodes for s in data.nominal]
    notes: list[str] = []
    for stage in STAGES:
        if stage in state.finished:
            continue
        if not data.train and stage == "deform":
            state.finished.append(stage)
            continue
        scenes = data.nominal if stage == "nominal" else data.train
        st = effective_stage(config.stage(stage), len(scenes))
        if st.epochs != config.stage(stage).epochs:
            notes.append(f"stage {stage}: {len(scenes)} scenes, so {st.epochs} epochs instead of "
                         f"{config.stage(stage).epochs} (at least {st.min_steps} optimiser steps)")
        optimizer = _make_optimizer(model, stage, config)
        best_state: dict[str, Tensor] | None = None
        if resumed is not None and state.stage == stage:
            meta, tensors = resumed
            _restore_optimizer(optimizer, meta, tensors)
            best = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")}
            best_state = best or None
            resumed = None
        else:
            state.stage, state.epoch, state.best, state.bad_validations, state.stage_seconds = (
                stage, 0, math.inf, 0, 0.0)
        object_trainable = stage == "nominal" or config.unfreeze_object
        model.train()
        stopped = False
        bar = _progress(progress, total=st.epochs, initial=state.epoch, desc=f"stage {stage}")
        try:
            while state.epoch < st.epochs:
                epoch = state.epoch
                t0 = time.perf_counter()
                rng = np.random.default_rng([config.seed, STAGES.index(stage), epoch])
                order = rng.permutation(len(scenes))
                sums: dict[str, float] = {}
                steps = 0
                for start in range(0, len(order), st.scenes_per_step):
                    batch = _make_batch([scenes[i] for i in order[start : start + st.scenes_per_step]],
                                        st.points_per_scene, rng)
                    if stage == "nominal":
                        terms = nominal_loss(model, batch, st.losses)
                    else:
                        terms = deform_loss(model, batch, st.losses, nominal_nodes=nominal_nodes, rng=rng,
                                            object_trainable=object_trainable)
                    loss = torch.stack(list(terms.values())).sum()
                    if not torch.isfinite(loss):
                        raise ConfigError(f"stage {stage}, epoch {epoch}: the loss became {float(loss)} "
                                          "(lower the learning rate)")
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    steps += 1
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
                    sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
                state.epoch += 1
                val_cd = math.nan
                last = state.epoch >= st.epochs
                if state.epoch % st.val_every == 0 or last:
                    val_cd = validate(model, stage, data, config, epoch)
                    if val_cd < state.best * (1.0 - st.min_improvement):
                        state.best, state.bad_validations = val_cd, 0
                        best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                    elif math.isfinite(state.best):  # no surface yet (CD = inf) does not use up patience
                        state.bad_validations += 1
                seconds = time.perf_counter() - t0
                state.stage_seconds += seconds
                total = sums.pop("loss") / steps
                record = EpochRecord(stage=stage, epoch=epoch, steps=steps, seconds=seconds, loss=total,
                                     terms={k: v / steps for k, v in sums.items()}, val_cd=val_cd)
                state.history.append(record)
                if on_epoch is not None:
                    on_epoch(record)
                bar.update(1)
                bar.set_postfix(loss=f"{record.loss:.4g}", val_cd=f"{state.best:.3g}")
                if st.patience and state.bad_validations >= st.patience:
                    stopped = True
                if st.time_budget_s and state.stage_seconds >= st.time_budget_s:
                    stopped = True
                if ckpt is not None and (state.epoch % config.checkpoint_every == 0):
                    save_checkpoint(ckpt, model, optimizer, best_state=best_state, state=state, config=config)
                if stopped:
                    break
        finally:
            bar.close()
        if best_state is not None:
            model.load_state_dict(best_state)
        state.best_val_cd[stage] = state.best
        state.epochs_run[stage] = state.epoch
        state.seconds[stage] = state.stage_seconds
        state.stopped_early[stage] = stopped
        state.finished.append(stage)
        if ckpt is not None:
            save_checkpoint(ckpt, model, optimizer, best_state=best_state, state=state, config=config)
    model.eval()
    problems = contact_feature_health(model, data) if data.train else []
    for line in problems:  # the estimator's prior on c is then degenerate and the contact is ignored
        warnings.warn(f"training: {line}; the model ignores where the contact is (retrain with "
                      "contact_activation='leaky_relu' or another seed)", UserWarning, stacklevel=2)
    return TrainResult(model=model, history=state.history, best_val_cd=dict(state.best_val_cd),
                       epochs_run=dict(state.epochs_run), seconds=dict(state.seconds),
                       stopped_early=dict(state.stopped_early), config=config, warnings=tuple(problems),
                       notes=tuple(notes))


def _progress(enabled: bool, *, total: int, initial: int, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="epoch", dynamic_ncols=True, disable=not enabled)


# ---------------------------------------------------------------------------------------------- outputs


def write_loss_curves(history: Sequence[EpochRecord], csv_path: Path, png_path: Path | None = None) -> None:
    """Write the loss history as CSV (one row per epoch, a column per term) and optionally a PNG plot."""
    terms = sorted({k for r in history for k in r.terms})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["stage", "epoch", "steps", "seconds", "loss", *terms, "val_cd"])
    for r in history:
        writer.writerow([r.stage, r.epoch, r.steps, f"{r.seconds:.4f}", f"{r.loss:.6g}",
                         *[f"{r.terms[t]:.6g}" if t in r.terms else "" for t in terms],
                         "" if math.isnan(r.val_cd) else f"{r.val_cd:.6g}"])
    atomic_write(csv_path, buf.getvalue())
    if png_path is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(STAGES), figsize=(6 * len(STAGES), 7), squeeze=False)
    for j, stage in enumerate(STAGES):
        rows = [r for r in history if r.stage == stage]
        ax, axv = axes[0][j], axes[1][j]
        ax.set_title(f"stage {stage}: loss terms")
        axv.set_title(f"stage {stage}: validation CD (normalised²)")
        if rows:
            ep = [r.epoch for r in rows]
            ax.semilogy(ep, [max(r.loss, 1e-12) for r in rows], label="total", color="k")
            for t in terms:
                vals = [r.terms.get(t, math.nan) for r in rows]
                if any(v > 0 for v in vals if not math.isnan(v)):
                    ax.semilogy(ep, [max(v, 1e-12) for v in vals], label=t, lw=0.8)
            ax.legend(fontsize=7)
            vv = [(r.epoch, r.val_cd) for r in rows if math.isfinite(r.val_cd)]
            if vv:
                axv.semilogy(*zip(*vv, strict=True), marker="o")
        ax.set_xlabel("epoch")
        axv.set_xlabel("epoch")
    fig.tight_layout()
    atomic_write_figure(fig, png_path, dpi=90)


def output_paths(model_path: str | os.PathLike[str]) -> dict[str, Path]:
    """The files written next to a model ``M.safetensors``: ``M.losses.csv``, ``M.losses.png``,
    ``M.config.json`` (the resolved training config) and ``M.ckpt.safetensors`` (the checkpoint)."""
    p = Path(model_path)
    stem = p.name.removesuffix(".safetensors")
    return {
        "model": p,
        "csv": p.with_name(f"{stem}.losses.csv"),
        "png": p.with_name(f"{stem}.losses.png"),
        "config": p.with_name(f"{stem}.config.json"),
        "checkpoint": p.with_name(f"{stem}.ckpt.safetensors"),
    }


# ---------------------------------------------------------------------------------------------- datasets


def training_data_from_dataset(
    dataset: Any, *, max_bcs_per_object: int | None = None, val_split: str = "train"
) -> TrainingData:
    """Adapter: a dataset directory (path) or a loaded ``virdo_est.dataset.Dataset`` → :class:`TrainingData`.

    Train-split BCs become ``train`` scenes. ``val_split`` picks what early stopping of the deformation
    stage watches: ``"train"`` (default) validates on (a spread of) the training BCs, so the test split stays
    unseen until evaluation; ``"test"`` puts the test-split BCs in ``val`` (model selection then sees them,
    which makes test metrics optimistic).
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
        if bc.split != "train" and val_split != "test":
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


def contact_feature_health(model: VirdoModel, data: TrainingData) -> list[str]:
    """Problems of the contact features c over each object's training contact sets, one line each: units that
    are dead (c = 0 for every BC: a ReLU unit whose pre-activation is negative everywhere) or constant (std
    below 1e-6 of the features' scale: c then carries no contact information). Empty when healthy."""
    problems: list[str] = []
    k = model.config.contact_dim
    for i, obj in enumerate(model.objects):
        sets = [s.contact_points for s in data.train if s.object_index == i and s.contact_points is not None]
        if len(sets) < 2:
            continue
        with torch.no_grad():
            codes = np.stack([model.contact_feature(torch.as_tensor(q)[None])[0].double().numpy() for q in sets])
        std = codes.std(axis=0)
        scale = max(float(np.abs(codes).max()), 1e-12)
        dead = [j for j in range(k) if np.all(codes[:, j] == 0.0)]
        flat = [j for j in range(k) if j not in dead and std[j] <= 1e-6 * scale]
        if dead:
            problems.append(f"object {obj.name!r}: contact feature unit(s) {dead} of {k} are dead (0 for all "
                            f"{len(sets)} training BCs)")
        if flat:
            problems.append(f"object {obj.name!r}: contact feature unit(s) {flat} of {k} are constant over the "
                            f"{len(sets)} training BCs (std {', '.join(f'{std[j]:.1e}' for j in flat)})")
    return problems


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


@dataclass(frozen=True)
class TrainOutputs:
    """Paths written by :func:`train_dataset` and the training result."""

    result: TrainResult
    paths: dict[str, Path]


def train_dataset(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    profile: str = "cpu",
    epochs: int | None = None,
    resume: bool = False,
    quick: bool = False,
    progress: bool = True,
    config: TrainConfig | None = None,
    minutes: float | None = None,
    head: str | None = None,
    unloaded: int | None = None,
    seed: int | None = None,
) -> TrainOutputs:
    """Train on a dataset directory and write the model plus, next to it, the loss curves (CSV + PNG), the
    resolved config (JSON) and the checkpoint (see :func:`output_paths`).

    epochs: overrides both stages' maximum epochs (``--epochs``); quick: the ~1-minute schedule;
    minutes: the total wall-time budget of both stages (``--minutes``), split between them in the profile's
    proportion; head: the deformation head (``--head``: ``linear`` or ``paper``; None: ``linear``, or the
    given config's);
    unloaded: unloaded scenes per object (``--unloaded``; None: the config's); seed: the training seed.
    """
    if config is None:
        config = TrainConfig.for_profile(profile, quick=quick, head=head or "linear")
    elif head is not None:
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, deform_head=head))
    if unloaded is not None:
        if unloaded < 0:
            raise ConfigError(f"--unloaded must be >= 0, got {unloaded}")
        config = dataclasses.replace(config, unloaded_scenes=int(unloaded))
    if seed is not None:
        config = dataclasses.replace(config, seed=int(seed))
    if minutes is not None:
        if not minutes > 0:
            raise ConfigError(f"--minutes must be > 0, got {minutes}")
        total = config.nominal.time_budget_s + config.deform.time_budget_s
        share = config.nominal.time_budget_s / total if total > 0 else 0.25
        config = dataclasses.replace(
            config,
            nominal=dataclasses.replace(config.nominal, time_budget_s=60.0 * minutes * share),
            deform=dataclasses.replace(config.deform, time_budget_s=60.0 * minutes * (1.0 - share)),
        )
    if epochs is not None:
        if epochs < 1:
            raise ConfigError(f"--epochs must be >= 1, got {epochs}")
        config = dataclasses.replace(config, nominal=dataclasses.replace(config.nominal, epochs=epochs),
                                     deform=dataclasses.replace(config.deform, epochs=epochs))
    paths = output_paths(out)
    if not str(paths["model"]).endswith(".safetensors"):
        raise ConfigError(f"--out must end in .safetensors, got {paths['model']}")
    data = training_data_from_dataset(dataset)
    atomic_write(paths["config"], json.dumps(config.to_dict(), indent=2, sort_keys=True))
    history: list[EpochRecord] = []
    if resume and paths["checkpoint"].is_file():  # keep the curves of the interrupted part of the run
        history = list(_state_from_json(load_checkpoint(paths["checkpoint"])[0]["state"]).history)

    def log(record: EpochRecord) -> None:
        history.append(record)
        if record.epoch % 10 == 0 or not math.isnan(record.val_cd):
            write_loss_curves(history, paths["csv"])

    result = train(data, config=config, checkpoint=paths["checkpoint"], resume=resume, progress=progress,
                   on_epoch=log)
    write_loss_curves(result.history, paths["csv"], paths["png"])
    summary = {
        "training": config.to_dict(),
        "best_val_cd": {k: (v if math.isfinite(v) else None) for k, v in result.best_val_cd.items()},
        "epochs_run": result.epochs_run,
        "seconds": result.seconds,
        "dataset": str(Path(dataset)),
        "train_scenes": len(data.train),
        "val_scenes": len(data.val),
        "unloaded_scenes_per_object": config.unloaded_scenes,
        "warnings": list(result.warnings),
    }
    contact_sets: dict[int, list[np.ndarray]] = {}
    for sc in data.train:
        if sc.contact_points is not None:
            contact_sets.setdefault(sc.object_index, []).append(sc.contact_points)
    result.model.record_code_statistics(contact_sets)  # the estimator's default prior on c
    reactions: dict[int, list[np.ndarray]] = {}
    for sc in data.train:
        if sc.reaction_N is not None:
            reactions.setdefault(sc.object_index, []).append(np.asarray(sc.reaction_N, np.float64))
    result.model.record_force_range({i: np.stack(u) for i, u in reactions.items()})
    save_model(result.model, paths["model"], metadata=summary)
    return TrainOutputs(result=result, paths=paths)

