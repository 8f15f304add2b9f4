"""``virdo-est train DATASET --out MODEL.safetensors``: train a VIRDO model on a dataset (both stages).

A thin skin over :func:`virdo_est.train.train_dataset`; next to the model it writes ``MODEL.losses.csv``,
``MODEL.losses.png``, ``MODEL.config.json`` (the resolved training config) and the resumable checkpoint
``MODEL.ckpt.safetensors``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click


@click.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="Model file to write (.safetensors).")
@click.option("--profile", type=click.Choice(["cpu", "paper"]), default="cpu", show_default=True,
              help="Network size and schedule: cpu (small, ≤ 60 min on 2 cores) or paper (the public sizes).")
@click.option("--epochs", type=int, default=None, help="Maximum epochs of each stage (overrides the profile).")
@click.option("--steps", type=int, default=None,
              help="Optimiser steps of the deformation stage, whatever the dataset's size (default: the "
                   "profile's epochs; early stopping and the time budget still apply).")
@click.option("--minutes", type=float, default=None,
              help="Total wall-time budget of both stages (default: the profile's, 55 min for cpu).")
@click.option("--head", type=click.Choice(["paper", "linear"]), default="linear", show_default=True,
              help="Deformation head: linear (D = J(x; c)·u: zero at zero load, linear in the load; held-out tip "
                   "error 9 % against 22 % for the paper's on the built-in dataset) or paper (the paper's).")
@click.option("--unloaded", type=int, default=None,
              help="Unloaded scenes (u = 0, nominal shape) added per object to stage 2 (default 0).")
@click.option("--seed", type=int, default=None, help="Training seed (default: the profile's, 300).")
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True,
              help="Train this many seeds (--seed, --seed + 1, …) and keep the model whose estimator check on the "
                   "validation blends is lowest (a user tool's dataset; N times the training time).")
@click.option("--resume", is_flag=True, help="Continue from MODEL.ckpt.safetensors.")
@click.option("--quick", is_flag=True, help="A ~1-minute schedule (smoke runs, CI).")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def command(dataset: Path, out: Path, profile: str, epochs: int | None, steps: int | None, minutes: float | None,
            head: str,
            unloaded: int | None, seed: int | None, seeds: int, resume: bool, quick: bool, as_json: bool,
            no_progress: bool) -> None:
    """Train a VIRDO model on DATASET (stage 1 nominal shapes, stage 2 deformations)."""
    from virdo_est.train import train_best_seed, train_dataset

    kwargs: dict[str, Any] = {
        "profile": profile, "epochs": epochs, "resume": resume, "quick": quick,
        "progress": not (no_progress or as_json), "minutes": minutes, "head": head, "unloaded": unloaded,
        "steps": steps,
    }
    if seeds > 1:
        outputs = train_best_seed(dataset, out, seeds=seeds, seed=seed, **kwargs)
    else:
        outputs = train_dataset(dataset, out, seed=seed, **kwargs)
    res = outputs.result
    summary = {
        "model": str(outputs.paths["model"]),
        "files": {k: str(v) for k, v in outputs.paths.items() if k != "model"},
        "profile": profile,
        "epochs_run": res.epochs_run,
        "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
        "best_val": {k: (v if math.isfinite(v) else None) for k, v in res.best_val.items()},
        "stopped_early": res.stopped_early,
        "deform_head": res.config.model.deform_head,
        "warnings": list(res.warnings),
        "estimate_check": outputs.estimate_check,
        "seed": res.config.seed,
        "seed_checks": outputs.seed_checks,
    }
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(f"wrote {summary['model']}")
    for stage, n in res.epochs_run.items():
        best = res.best_val.get(stage, math.nan)
        best_text = f"{best:.3e}" if math.isfinite(best) else "n/a"
        metric = res.config.validation.metric_name(stage)
        click.echo(f"  stage {stage}: {n} epochs in {res.seconds.get(stage, 0.0):.0f} s, best validation {metric} "
                   f"{best_text}{' (early stop)' if res.stopped_early.get(stage) else ''}")
    if outputs.seed_checks:
        click.echo("  seeds: " + ", ".join(f"{s} {100 * v:.0f} %" for s, v in outputs.seed_checks.items())
                   + f" (estimator check): kept seed {res.config.seed}")
    check = outputs.estimate_check
    if check is not None:
        click.echo(f"  estimator check: c solved from the surface of the {int(check['scenes'])} validation scenes "
                   f"bends their most displaced nodes {100 * check['mean']:.0f} % off "
                   f"(worst {100 * check['max']:.0f} %)")
    click.echo(f"  loss curves: {outputs.paths['csv']}, {outputs.paths['png']}; config: {outputs.paths['config']}")
    for line in res.warnings:
        click.echo(f"  warning: {line}", err=True)
