"""``virdo-est evaluate``: a thin skin over :func:`virdo_est.evaluate.evaluate` and ``interpolate``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import cast

import click


@click.command(name="evaluate")
@click.argument("model", type=str)
@click.argument("dataset", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--split",
    type=click.Choice(["train", "test"]),
    default="test",
    show_default=True,
    help="Which BCs form the deformed block.",
)
@click.option(
    "--resolution",
    type=click.IntRange(min=8, max=2048),
    default=None,
    help="SDF grid samples per axis [default: 256 for metrics, 192 with --interpolate; the paper: 400].",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
@click.option(
    "--interpolate",
    "interp",
    nargs=2,
    type=str,
    default=None,
    metavar="A B",
    help="Instead of the metrics: decode force codes between BCs A and B (OBJECT:N) and write meshes "
    "and a PNG strip to --out.",
)
@click.option(
    "--steps",
    type=click.IntRange(min=2),
    default=5,
    show_default=True,
    help="Codes decoded by --interpolate (evenly over t = -0.5 … 1.5).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder for evaluation.json (metrics) or the interpolation outputs [default: ./interpolation].",
)
@click.option("--full-grid", is_flag=True, help="Evaluate every grid point (no narrow band; slower).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(
    model: str,
    dataset: Path,
    split: str,
    resolution: int | None,
    as_json: bool,
    interp: tuple[str, str] | None,
    steps: int,
    out_dir: Path | None,
    full_grid: bool,
    quiet: bool,
) -> None:
    """Table I metrics of MODEL (a .safetensors file, or 'default') on the DATASET directory.

    Prints CD (bidirectional, the paper's), the notebook's one-sided CD, CD in m², L1 on and off the surface
    (normalised and in metres) for the nominal and deformed shapes, and the nominal↔deformed correspondence
    error in metres. Values are unscaled in --json; the table prints them ×10³ like the paper.
    """
    from virdo_est.dataset import load_dataset
    from virdo_est.evaluate import EvaluateConfig, Split, evaluate, interpolate, write_json
    from virdo_est.meshing import GridConfig
    from virdo_est.model import load_model

    net = load_model(model)
    ds = load_dataset(dataset)
    grid = GridConfig(narrow_band=not full_grid)
    if interp is not None:
        res = interpolate(
            net,
            ds,
            interp[0],
            interp[1],
            out_dir=out_dir or Path("interpolation"),
            steps=steps,
            resolution=resolution or 192,
            grid=grid,
        )
        if as_json:
            click.echo(json.dumps(res.to_json_dict(), indent=2))
        else:
            for s in res.steps:
                click.echo(
                    f"t = {s.t:+.2f}  max deflection {s.max_deflection_m * 1e3:7.2f} mm  "
                    f"{s.mesh_path or '(no surface)'}"
                )
            click.echo(f"strip: {res.png_path}")
        return
    result = evaluate(
        net,
        ds,
        cast("Split", split),
        resolution or 256,
        config=EvaluateConfig(grid=grid),
        progress=not quiet,
    )
    data = result.to_json_dict()
    if out_dir is not None:
        write_json(out_dir / "evaluation.json", data)
    if as_json:
        click.echo(json.dumps(data, indent=2, allow_nan=False))
    else:
        click.echo(result.table())
