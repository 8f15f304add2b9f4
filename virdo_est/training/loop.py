"""The training loop: both stages, Adam over a stage's trainable groups, seeded sampling, validation with
early stopping, checkpoints and resume (:func:`train`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from virdo_est.errors import ConfigError
from virdo_est.model.virdo import VirdoModel
from virdo_est.training.checkpoint import (
    _config_differences,
    _restore_optimizer,
    _State,
    _state_from_json,
    load_checkpoint,
    save_checkpoint,
)
from virdo_est.training.config import STAGES, TrainConfig
from virdo_est.training.data import TrainingData, _make_batch, unloaded_scenes
from virdo_est.training.health import contact_feature_health
from virdo_est.training.losses import deform_loss, nominal_loss
from virdo_est.training.results import EpochRecord, TrainResult
from virdo_est.training.validation import validate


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
        if (final in state.finished and state.stage == final and not state.stopped_early.get(final, False)
                and config.stage(final).schedule(len(data.train), held_out=bool(data.val))[0]
                > state.epochs_run.get(final, 0)):
            state.finished.remove(final)  # a finished run asked for more epochs: continue its last stage

    nominal_nodes = [s.surface_nodes for s in data.nominal]
    for stage in STAGES:
        if stage in state.finished:
            continue
        if not data.train and stage == "deform":
            state.finished.append(stage)
            continue
        scenes = data.nominal if stage == "nominal" else data.train
        st = config.stage(stage)
        max_epochs, val_every = st.schedule(len(scenes), held_out=stage == "deform" and bool(data.val))
        optimizer = _make_optimizer(model, stage, config)
        base_lrs = [lr for _, _, lr in _trainable(model, stage, config)]  # the decay's reference, per group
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
        bar = _progress(progress, total=max_epochs, initial=state.epoch, desc=f"stage {stage}")
        try:
            while state.epoch < max_epochs:
                epoch = state.epoch
                t0 = time.perf_counter()
                lr_factor = st.lr_factor(epoch, max_epochs)
                for group, base_lr in zip(optimizer.param_groups, base_lrs, strict=True):
                    group["lr"] = base_lr * lr_factor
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
                val = math.nan
                last = state.epoch >= max_epochs
                if state.epoch % val_every == 0 or last:
                    val = validate(model, stage, data, config, epoch)
                    if val < state.best * (1.0 - st.min_improvement):
                        state.best, state.bad_validations = val, 0
                        best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                    elif math.isfinite(state.best):  # no surface yet (CD = inf) does not use up patience
                        state.bad_validations += 1
                seconds = time.perf_counter() - t0
                state.stage_seconds += seconds
                total = sums.pop("loss") / steps
                record = EpochRecord(stage=stage, epoch=epoch, steps=steps, seconds=seconds, loss=total,
                                     terms={k: v / steps for k, v in sums.items()}, val=val)
                state.history.append(record)
                if on_epoch is not None:
                    on_epoch(record)
                bar.update(1)
                bar.set_postfix(loss=f"{record.loss:.4g}", val=f"{state.best:.3g}")
                # early: patience or the time budget ended the stage before its epoch cap (not at the cap)
                if not last and st.patience and state.bad_validations >= st.patience:
                    stopped = True
                if not last and st.time_budget_s and state.stage_seconds >= st.time_budget_s:
                    stopped = True
                if ckpt is not None and (state.epoch % config.checkpoint_every == 0):
                    save_checkpoint(ckpt, model, optimizer, best_state=best_state, state=state, config=config)
                if stopped:
                    break
        finally:
            bar.close()
        if best_state is not None:
            model.load_state_dict(best_state)
        state.best_val[stage] = state.best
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
    return TrainResult(model=model, history=state.history, best_val=dict(state.best_val),
                       epochs_run=dict(state.epochs_run), seconds=dict(state.seconds),
                       stopped_early=dict(state.stopped_early), config=config, warnings=tuple(problems))


def _progress(enabled: bool, *, total: int, initial: int, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="epoch", dynamic_ncols=True, disable=not enabled)
