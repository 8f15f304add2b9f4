"""Training a dataset directory into files (:func:`train_dataset`): the model and, next to it
(:func:`output_paths`), the loss curves (:func:`write_loss_curves`, CSV + PNG), the resolved config and
the checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from virdo_est.errors import ConfigError
from virdo_est.files import atomic_write, atomic_write_figure
from virdo_est.meshing import SHAPE_MAX_EDGE_M, SHAPE_MAX_VERTICES
from virdo_est.model.io import save_model
from virdo_est.model.virdo import VirdoModel
from virdo_est.training.checkpoint import _state_from_json, load_checkpoint
from virdo_est.training.config import STAGES, TrainConfig, ValidationConfig
from virdo_est.training.data import TrainingData, training_data_from_dataset
from virdo_est.training.loop import train
from virdo_est.training.results import EpochRecord, TrainResult


def write_loss_curves(history: Sequence[EpochRecord], csv_path: Path, png_path: Path | None = None, *,
                      deform_metric: str = "surface") -> None:
    """Write the loss history as CSV (one row per epoch, a column per term, ``val`` the validation metric) and
    optionally a PNG plot (``deform_metric``: the deformation stage's validation metric, for its title)."""
    terms = sorted({k for r in history for k in r.terms})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["stage", "epoch", "steps", "seconds", "loss", *terms, "val"])
    for r in history:
        writer.writerow([r.stage, r.epoch, r.steps, f"{r.seconds:.4f}", f"{r.loss:.6g}",
                         *[f"{r.terms[t]:.6g}" if t in r.terms else "" for t in terms],
                         "" if math.isnan(r.val) else f"{r.val:.6g}"])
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
        metric = ValidationConfig(deform_metric=deform_metric).metric_name(stage, long=True)
        axv.set_title(f"stage {stage}: validation {metric}")
        if rows:
            ep = [r.epoch for r in rows]
            ax.semilogy(ep, [max(r.loss, 1e-12) for r in rows], label="total", color="k")
            for t in terms:
                vals = [r.terms.get(t, math.nan) for r in rows]
                if any(v > 0 for v in vals if not math.isnan(v)):
                    ax.semilogy(ep, [max(v, 1e-12) for v in vals], label=t, lw=0.8)
            ax.legend(fontsize=7)
            vv = [(r.epoch, r.val) for r in rows if math.isfinite(r.val)]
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


@dataclass(frozen=True)
class TrainOutputs:
    """Paths written by :func:`train_dataset` and the training result."""

    result: TrainResult
    paths: dict[str, Path]
    estimate_check: dict[str, float] | None = None
    """:func:`estimate_check` of the trained model on the run's validation scenes (None: there were none)."""
    seed_checks: dict[int, float] | None = None
    """With :func:`train_best_seed`: each seed's :func:`estimate_check` mean (the model kept is the lowest's)."""


def estimate_check(model: VirdoModel, data: TrainingData, *, seed: int) -> dict[str, float] | None:
    """What the estimator will make of the trained model: the deflection error of c solved from each held-out
    validation scene's surface (:func:`~virdo_est.training.validation.estimated_deflection_error`: 300 of its
    surface nodes, the true force, cold from the training codes), at the 5 % of its nodes that it displaces most,
    relative to their displacement — ``{"scenes", "mean", "max"}``; None without held-out scenes, or where their
    nodes are not the nominal shape's. Measured on ``benchmarks/user_tools.py``'s tools, one model per seed
    (check / replay tip error): a three-tined fork's seeds 300, 1, 2, 301, 302 22 / 23, 36 / 27, 19 / 20, 33 / 41,
    24 / 43 %; a wide blade's 300, 1, 2, 301 17 / 18, 10 / 10.5, 8 / 6.3, 19 / 32 %: the lowest check was the best
    replay of each tool, but the check misorders some of the rest (it sees the whole surface of loads between the
    spec's, the replay a partial view at the spec's own loads)."""
    from virdo_est.training.validation import estimated_deflection_error

    if not data.val or any(s.surface_nodes.shape != data.nominal[s.object_index].surface_nodes.shape
                           for s in data.val):
        return None
    errs = estimated_deflection_error(model, data, data.val, points=300, top=0.05, seed=seed)
    return {"scenes": float(len(errs)), "mean": float(np.mean(errs)), "max": float(np.max(errs))}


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
    steps: int | None = None,
) -> TrainOutputs:
    """Train on a dataset directory and write the model plus, next to it, the loss curves (CSV + PNG), the
    resolved config (JSON) and the checkpoint (see :func:`output_paths`).

    epochs: overrides both stages' maximum epochs (``--epochs``; and their ``min_steps``); quick: the ~1-minute
    schedule;
    minutes: the total wall-time budget of both stages (``--minutes``), split between them in the profile's
    proportion; head: the deformation head (``--head``: ``linear`` or ``paper``; None: ``linear``, or the
    given config's);
    unloaded: unloaded scenes per object (``--unloaded``; None: the config's); seed: the training seed;
    steps: the deformation stage's optimiser steps (``--steps``: its epoch cap becomes what gives that many on
    this dataset, validations at most every 300 steps or ``steps`` / 5; after ``epochs``).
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
        config = dataclasses.replace(config, nominal=dataclasses.replace(config.nominal, epochs=epochs, min_steps=0),
                                     deform=dataclasses.replace(config.deform, epochs=epochs, min_steps=0))
    if steps is not None:
        if steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {steps}")
        config = dataclasses.replace(config, deform=dataclasses.replace(
            config.deform, epochs=1, min_steps=int(steps), min_steps_needs_held_out=False, val_every=1,
            val_every_steps=min(300, max(1, int(steps) // 5))))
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
        if record.epoch % 10 == 0 or not math.isnan(record.val):
            write_loss_curves(history, paths["csv"])

    result = train(data, config=config, checkpoint=paths["checkpoint"], resume=resume, progress=progress,
                   on_epoch=log)
    write_loss_curves(result.history, paths["csv"], paths["png"], deform_metric=config.validation.deform_metric)
    summary = {
        "training": config.to_dict(),
        "best_val": {k: (v if math.isfinite(v) else None) for k, v in result.best_val.items()},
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
    result.model.record_shape_meshes(SHAPE_MAX_VERTICES, SHAPE_MAX_EDGE_M)  # the estimator's default mesh
    check = estimate_check(result.model, data, seed=config.seed)
    if check is not None:
        summary["estimate_check"] = check
    save_model(result.model, paths["model"], metadata=summary)
    return TrainOutputs(result=result, paths=paths, estimate_check=check)


def train_best_seed(dataset: str | os.PathLike[str], out: str | os.PathLike[str], *, seeds: int,
                    seed: int | None = None, **kwargs: Any) -> TrainOutputs:
    """Train ``seeds`` models of ``dataset`` (the training seeds ``seed``, ``seed`` + 1, …; ``seed`` None: the
    config's) as :func:`train_dataset` does, and keep the one whose :func:`estimate_check` is lowest: its model
    and side files are moved to ``out``'s paths (each by one rename), the others' deleted. The dataset must have
    held-out validation scenes (a user tool's validation blends): without them there is nothing to choose by.
    See :func:`estimate_check` for how well its figure foretells a replay's."""
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    if kwargs.get("resume"):
        raise ConfigError("--resume cannot be combined with --seeds (resume the chosen seed's run with --seed)")
    config = kwargs.get("config")
    first = int(seed) if seed is not None else (config.seed if config is not None else
                                                TrainConfig.for_profile(kwargs.get("profile", "cpu")).seed)
    final = output_paths(out)
    if not str(final["model"]).endswith(".safetensors"):
        raise ConfigError(f"--out must end in .safetensors, got {final['model']}")
    stem = final["model"].name.removesuffix(".safetensors")
    runs: dict[int, TrainOutputs] = {}
    try:
        for k in range(seeds):
            s = first + k
            runs[s] = train_dataset(dataset, final["model"].with_name(f"{stem}.seed{s}.safetensors"), seed=s,
                                    **kwargs)
            if runs[s].estimate_check is None:
                raise ConfigError(f"{dataset}: --seeds needs held-out validation scenes to choose by (a user "
                                  "tool's validation blends, dataset make --blends >= 1); this dataset has none")
        best = min(runs, key=lambda s: runs[s].estimate_check["mean"])  # type: ignore[index]
        for key, path in runs[best].paths.items():
            if path.exists():
                os.replace(path, final[key])
    finally:
        for s, run in runs.items():
            for path in run.paths.values():
                if path.name.startswith(f"{stem}.seed{s}.") and path.exists():
                    path.unlink()
    checks = {s: float(run.estimate_check["mean"]) for s, run in runs.items()}  # type: ignore[index]
    return dataclasses.replace(runs[best], paths=final, seed_checks=checks)
