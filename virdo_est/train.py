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

The parts live in :mod:`virdo_est.training`: ``config`` (stage and run configs, the shipped profiles),
``data`` (scenes, the dataset adapter, batches), ``losses`` (the two stages' losses), ``validation`` (the
reconstruction CD of early stopping), ``checkpoint`` (the resumable checkpoint), ``loop`` (:func:`train`),
``results`` (epoch records, the result), ``health`` (contact-feature checks) and ``outputs``
(:func:`train_dataset` and the files it writes). This module keeps their public names in one place.
"""

from __future__ import annotations

from virdo_est.model.losses import LossWeights
from virdo_est.training.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, load_checkpoint, save_checkpoint
from virdo_est.training.config import (
    CPU_SDF_WEIGHT,
    STAGES,
    StageConfig,
    TrainConfig,
    ValidationConfig,
)
from virdo_est.training.data import (
    Scene,
    TrainingData,
    _Batch,
    _make_batch,
    training_data_from_dataset,
    unloaded_scenes,
)
from virdo_est.training.health import contact_feature_health
from virdo_est.training.loop import train
from virdo_est.training.losses import deform_loss, nominal_loss
from virdo_est.training.outputs import (
    TrainOutputs,
    output_paths,
    train_best_seed,
    train_dataset,
    write_loss_curves,
)
from virdo_est.training.results import EpochRecord, TrainResult
from virdo_est.training.validation import MAX_NEAR_FRACTION, reconstruction_cd, validate

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CPU_SDF_WEIGHT",
    "MAX_NEAR_FRACTION",
    "STAGES",
    "EpochRecord",
    "LossWeights",
    "Scene",
    "StageConfig",
    "TrainConfig",
    "TrainOutputs",
    "TrainResult",
    "TrainingData",
    "ValidationConfig",
    "_Batch",
    "_make_batch",
    "contact_feature_health",
    "deform_loss",
    "load_checkpoint",
    "nominal_loss",
    "output_paths",
    "reconstruction_cd",
    "save_checkpoint",
    "train",
    "train_best_seed",
    "train_dataset",
    "training_data_from_dataset",
    "unloaded_scenes",
    "validate",
    "write_loss_curves",
]
