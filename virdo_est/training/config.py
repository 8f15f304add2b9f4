"""The training configuration: a stage's schedule and loss weights (:class:`StageConfig`), the validation
metric's settings (:class:`ValidationConfig`), the whole run (:class:`TrainConfig`, with the shipped
profiles).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from virdo_est.errors import ConfigError
from virdo_est.model.config import ModelConfig, _build
from virdo_est.model.losses import LossWeights

STAGES: tuple[str, ...] = ("nominal", "deform")
CPU_SDF_WEIGHT = 3e4
"""On-surface weight of the shipped CPU schedules (equal to the off-surface weight k_inter). The public 6e6
(200× k_inter) drives short schedules into the trivial s ≈ 0 minimum. Measured, 300–600 Adam steps at lr
1e-3: analytic sphere/box (H = 32, 96) off-surface L1 stays 0.20 at 6e6, reaches 0.015–0.025 at 1e5; the
built-in tools (cpu profile, quick dataset, whose off-surface samples are mostly near the surface) stay at
the s ≈ 0 minimum even at 1e5 (off L1 0.048 after 400 steps) and learn at 3e4 (0.010 after 300 steps,
83 % of inside points predicted inside)."""

CPU_NODE_WEIGHT = 1e3
"""Weight of the node-correspondence term (``LossWeights.nodes``) in the shipped CPU schedules: stage 2 also fits
y + D(y) to each FEM surface node's nominal position. The SDF and Chamfer terms cannot see a point slide along
the surface, and on the user tools they left it free: with each training BC's own contact code a three-tined
fork's deformation field was 20 % off at its most displaced nodes, mostly across the true displacement. Measured
(``benchmarks/user_tools.py``, the same datasets and sessions, seed 300): replayed tip error fork 23 → 16 %, wide
blade 18 → 4 %, spatula 4 → 3 %, surfaces 0.20 / 0.18 / 0.14 → 0.14 / 0.10 / 0.11 mm; fork seeds 302 / 1: 43 → 21
%, 27 → 14 %. At 3e3 the fork read 23 % (seed 300), at 3e4 (the on-surface weight) the field folded and the
mesh step failed. The paper profile keeps the paper's losses (0)."""

LR_FINAL_REL = 0.05
"""Where the shipped CPU schedule's stage 2 learning rate ends (a fraction of its 5e-4, half-cosine decay over
the stage's epoch cap; :attr:`StageConfig.lr_final_rel`). At a constant 5e-4 a user tool's validation error
jumped by 2–3× between validations 300 steps apart to the end of the stage (a wide blade's: 0.41–1.22 ×10⁻³),
so which checkpoint early stopping kept was luck."""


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
    """Validate (the metric of :class:`ValidationConfig`) every this many epochs, and after the last."""
    patience: int = 0
    """Stop after this many validations without improvement of the best (0 = never stop early)."""
    min_improvement: float = 0.01
    """A validation improves on the best only if it is lower by at least this fraction."""
    time_budget_s: float = 0.0
    """Stop the stage after the epoch that passes this many seconds (0 = no limit)."""
    min_steps: int = 0
    """Raise the epoch cap so that the stage may take at least this many optimiser steps (0 = ``epochs``
    alone), where early stopping watches held-out scenes (a user tool's validation blends): an epoch of a small
    dataset is a few steps (150 epochs of a user tool's 18 scenes are 750 steps, of the built-in 120 scenes
    4500), and only held-out scenes tell when more steps stop paying."""
    min_steps_needs_held_out: bool = True
    """``min_steps`` applies only where the stage has held-out validation scenes (False: always; ``--steps``)."""
    val_every_steps: int = 0
    """Validate no more often than every this many optimiser steps (``val_every`` epochs at the least), so
    that ``patience`` means the same amount of training on a small dataset as on a large one."""
    lr_final_rel: float = 1.0
    """The learning rate falls from ``lr`` to ``lr_final_rel × lr`` along a half cosine over the stage's epoch
    cap (:meth:`schedule`), set at the start of each epoch (a resumed run continues it); 1 = constant."""
    losses: LossWeights = field(default_factory=LossWeights)
    """Loss weights of this stage (Chamfer and minimal-correction terms are used by ``deform`` only)."""

    def __post_init__(self) -> None:
        if not 0 < self.lr_final_rel <= 1:
            raise ConfigError(f"stage config: lr_final_rel must be in (0, 1], got {self.lr_final_rel!r}")

    def schedule(self, n_scenes: int, *, held_out: bool = True) -> tuple[int, int]:
        """(epoch cap, validate every this many epochs) for a stage of ``n_scenes`` scenes (``held_out``: its
        validation scenes are not training ones; else ``min_steps`` applies only without
        ``min_steps_needs_held_out``)."""
        steps_per_epoch = max(1, -(-n_scenes // max(1, self.scenes_per_step)))
        epochs = self.epochs
        if held_out or not self.min_steps_needs_held_out:
            epochs = max(epochs, -(-self.min_steps // steps_per_epoch))
        every = max(self.val_every, -(-self.val_every_steps // steps_per_epoch))
        return epochs, every

    def lr_factor(self, epoch: int, max_epochs: int) -> float:
        """The learning rate's fraction of ``lr`` in epoch ``epoch`` (0-based) of a stage capped at
        ``max_epochs``: 1 at the start, ``lr_final_rel`` in the last epoch (a half cosine between)."""
        if self.lr_final_rel == 1.0 or max_epochs <= 1:
            return 1.0
        t = min(1.0, max(0.0, epoch / (max_epochs - 1)))
        return self.lr_final_rel + (1.0 - self.lr_final_rel) * 0.5 * (1.0 + math.cos(math.pi * t))


DEFORM_METRICS: dict[str, tuple[str, str]] = {
    "surface": ("surface error", "on-surface |SDF|"),
    "correspondence": ("correspondence error", "correspondence error"),
    "deflection": ("deflection error", "relative deflection error"),
    "estimate": ("estimate error", "estimated deflection error"),
    "cd": ("CD", "CD (normalised²)"),
}
"""The deformation stage's validation metrics (``ValidationConfig.deform_metric``): (the train command's short
name, the loss plot's title)."""


@dataclass(frozen=True)
class ValidationConfig:
    """The validation metric of early stopping. Nominal stage: bidirectional mean-squared CD (normalised
    units²) between the marching-cubes vertices of the predicted SDF on a ``resolution``³ grid over [−1, 1]³
    and the true surface nodes. Deformation stage: ``deform_metric``."""

    deform_metric: str = "surface"
    """``surface``: the mean |s(x)| of the deformed SDF at the scenes' true deformed surface nodes (normalised
    units; 0 = every node on the predicted surface). ``correspondence``: the mean distance of x + D(x) from
    the node's nominal position, over those nodes (normalised units; the deformation field's own error,
    tangential parts included, which |s| cannot see). ``deflection``: that error at the ``deflection_top``
    fraction of the nodes that the scene displaces most (at least 10), relative to their mean true
    displacement (a tip-deflection error), with the code of the scene's own contact set. ``estimate``: the same
    error with the code the estimator finds from the scene's surface (c solved cold from the best training code,
    :func:`~virdo_est.training.validation.estimated_deflection_error`, on ``estimate_points`` of the scene's
    deformed surface nodes with the true reaction): what a replay delivers, where the other metrics feed the true
    contacts the estimator never has. ``cd``: the nominal stage's CD.

    Measured on a three-tined fork's session (tip error of the replay, seeds 300 / 1 / 2): ``surface`` 23 / 27 /
    20 %, ``deflection`` 25 / 34 / 34 % (its noise ran out the patience after 1800–3300 steps),
    ``correspondence`` 28 % (seed 300), ``estimate`` 23 / 34 / 34 % (seed 300 kept the ``surface`` run's
    checkpoint; seeds 1 and 2 their first, after 300 steps: the estimate error of a barely bent field is no
    worse than that of later ones, and patience ran out): the default stays. The CD
    cannot see a deformation: its floor is the marching-cubes grid (a cell of 2/128 normalised units is ~2 mm on
    a 25 cm tool, more than a user tool's whole error), so on a small dataset it stopped the stage after 160
    Adam steps with the deformation a third learnt; the on-surface error falls as long as the fit improves.
    ``train`` reports the final model's ``estimate`` error (:func:`~virdo_est.training.outputs.estimate_check`)."""

    deflection_top: float = 0.05
    """See ``deform_metric`` (``deflection``, ``estimate``)."""
    estimate_points: int = 300
    """See ``deform_metric`` (``estimate``): surface nodes per scene, the same draw at every validation."""

    def metric_name(self, stage: str, *, long: bool = False) -> str:
        """The name of a stage's validation metric: the CD for the nominal stage, else ``deform_metric``'s
        (:data:`DEFORM_METRICS`; ``long``: as the loss plot titles it)."""
        return DEFORM_METRICS["cd" if stage == "nominal" else self.deform_metric][1 if long else 0]
    resolution: int = 128
    """Grid points per axis (evaluated narrow-band; the built-in tools are ~0.02–0.08 thick, normalised)."""
    max_scenes: int = 6
    """At most this many validation scenes (spread evenly over the list)."""
    max_points: int = 4000
    """Subsample both clouds to at most this many points (seeded)."""

    def __post_init__(self) -> None:
        if self.deform_metric not in DEFORM_METRICS:
            raise ConfigError(f"validation.deform_metric must be one of {', '.join(map(repr, DEFORM_METRICS))}, "
                              f"got {self.deform_metric!r}")
        if self.estimate_points < 10:
            raise ConfigError(f"validation.estimate_points must be >= 10, got {self.estimate_points!r}")
        if not 0 < self.deflection_top <= 1:
            raise ConfigError(f"validation.deflection_top must be in (0, 1], got {self.deflection_top!r}")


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
    """The validation metrics of early stopping."""
    unloaded_scenes: int = 0
    """Per object, this many unloaded scenes added to stage 2 (u = 0, the nominal shape's SDF as the deformed
    one, the contact set of one of the object's training BCs: zero load deforms nothing, wherever the
    contact): the paper head's only way to learn zero at zero load. The linear head needs none."""

    @classmethod
    def for_profile(cls, profile: str = "cpu", *, quick: bool = False, head: str | None = None) -> TrainConfig:
        """The shipped schedules.

        ``cpu``: the cpu network profile; Adam lr 1e-3 (stage 1) / 5e-4 (stage 2) — the public 1e-4 / 5e-5 are far
        too slow for a CPU-hour; on-surface weight :data:`CPU_SDF_WEIGHT`, node-correspondence weight
        :data:`CPU_NODE_WEIGHT`; stage 1 takes 2 scenes × 3000 points per step (many small steps fit the nominal
        shapes faster than few large ones), stage 2 4 scenes × 3000 points; each stage is capped in wall time (15 +
        40 min) so 6 objects × 20 BCs train in ≤ 60 min on 2 cores. Stage 2 is validated every 300 steps at the most
        often, on the on-surface error (:class:`ValidationConfig`): with the CD a user tool's stage 2 ended after
        160–300 steps, its deformation a third to a half learnt (on a three-tined fork's training loads, with their
        own contact codes, 43 % error at the loaded tine's end against 11 % after 620 steps). Where there are
        held-out validation scenes (a user tool's validation blends) it may take 4500 steps whatever the dataset's
        size (150 epochs of the built-in dataset; a user tool's 18 scenes: 900 epochs), stopped when they stop
        improving; its learning rate decays to :data:`LR_FINAL_REL` of 5e-4 over the stage (half cosine).
        ``paper``: the paper-sized network with the public code's schedule (GPU-sized).
        ``quick``: ~1 minute in all (smoke runs).
        """
        model = ModelConfig.profile(profile)
        if head is not None:
            model = dataclasses.replace(model, deform_head=head)
        if profile == "paper" and not quick:
            return cls(model=model)
        losses = LossWeights(sdf=CPU_SDF_WEIGHT, nodes=CPU_NODE_WEIGHT)  # (the nodes term acts in stage 2 only)
        nominal = StageConfig(epochs=2000, lr=1e-3, scenes_per_step=2, points_per_scene=3000, val_every=100,
                              patience=5, time_budget_s=900.0, losses=losses)
        deform = StageConfig(epochs=150, lr=5e-4, scenes_per_step=4, points_per_scene=3000, val_every=10,
                             patience=5, time_budget_s=2400.0, losses=losses, min_steps=4500,
                             val_every_steps=300, lr_final_rel=LR_FINAL_REL)
        if quick:
            nominal = dataclasses.replace(nominal, epochs=150, val_every=50, points_per_scene=2000,
                                          time_budget_s=25.0)
            deform = dataclasses.replace(deform, epochs=6, val_every=3, points_per_scene=1500,
                                         time_budget_s=30.0, min_steps=0, val_every_steps=0, lr_final_rel=1.0)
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

