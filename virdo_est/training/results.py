"""What a training run returns: one :class:`EpochRecord` per epoch (the loss curves' rows) and the
:class:`TrainResult`.
"""

from __future__ import annotations

from dataclasses import dataclass

from virdo_est.model.virdo import VirdoModel
from virdo_est.training.config import TrainConfig


@dataclass(frozen=True)
class EpochRecord:
    """One row of the loss curves: means over the epoch's steps of every loss term; ``val`` where
    validated (NaN otherwise), normalised units²."""

    stage: str
    epoch: int
    steps: int
    seconds: float
    loss: float
    terms: dict[str, float]
    val: float


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns: the trained model (best validated weights of each stage), the loss
    history, the best validation metric per stage (see :class:`EpochRecord`), epochs run and wall time per
    stage."""

    model: VirdoModel
    history: list[EpochRecord]
    best_val: dict[str, float]
    epochs_run: dict[str, int]
    seconds: dict[str, float]
    stopped_early: dict[str, bool]
    config: TrainConfig
    warnings: tuple[str, ...] = ()
    """Problems found at the end of a stage (dead or constant contact features, by object)."""
