"""``virdo-est dataset make|show``: a thin skin over :mod:`virdo_est.dataset` (build and summarise)."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.group(name="dataset")
def command() -> None:
    """Build or show a finite-element dataset of deformed tools."""


@command.command(name="make")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--objects", default=None, help="Comma-separated built-in tools (default: all six; none with --mesh).")
@click.option("--bcs", type=click.IntRange(min=1), default=24, show_default=True, help="BCs per built-in tool.")
@click.option(
    "--mesh",
    "mesh_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Your tool's closed surface mesh (STL/OBJ/PLY), metres.",
)
@click.option(
    "--spec",
    "spec_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="TOML spec of its material, fixture and load cases.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the load plan and SDF samples.")
@click.option("--quick", is_flag=True, help="Coarse 6 mm mesh and 5k SDF points (smoke tests).")
@click.option("--workers", type=click.IntRange(min=1), default=2, show_default=True, help="Processes.")
@click.option(
    "--nonlinear",
    type=click.Choice(["linear", "neo-hookean", "svk"]),
    default="linear",
    show_default=True,
    help="Material model of the solve (nonlinear is slow: minutes per BC).",
)
@click.option("--blends", type=click.IntRange(min=0, max=8), default=2, show_default=True,
              help="Your tool: load cases shared between each pair of nearby training loads of one kind "
                   "(exact by linearity); 0 = the spec's loads only.")
def make(
    out: Path,
    objects: str | None,
    bcs: int,
    mesh_file: Path | None,
    spec_file: Path | None,
    seed: int,
    quick: bool,
    workers: int,
    nonlinear: str,
    blends: int,
) -> None:
    """Build (or resume) the dataset directory OUT."""
    from tqdm import tqdm

    from virdo_est.dataset.build import BuildConfig, make_dataset
    from virdo_est.dataset.tools import BUILTIN_TOOLS

    if objects is None:
        names: tuple[str, ...] = () if mesh_file is not None else tuple(BUILTIN_TOOLS)
    else:
        names = tuple(o.strip() for o in objects.split(",") if o.strip())
    config = BuildConfig(
        objects=names,
        bcs_per_object=bcs,
        seed=seed,
        quick=quick,
        workers=workers,
        nonlinear=nonlinear,
        mesh_file=None if mesh_file is None else str(mesh_file),
        spec_file=None if spec_file is None else str(spec_file),
        blends=blends,
    )
    bar = tqdm(total=None, unit="bc", desc="dataset", dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh()

    try:
        ds = make_dataset(out, config, progress=progress)
    finally:
        bar.close()
    n_test = sum(b.split == "test" for b in ds.bcs)
    n_blend = sum("blend_of" in b.meta for b in ds.bcs)
    n_val = sum(b.split == "val" for b in ds.bcs)
    blended = f", {n_blend} blended from the spec's loads, {n_val} of them validation" if n_blend else ""
    click.echo(f"{out}: {len(ds.objects)} object(s), {len(ds.bcs)} BCs ({n_test} test{blended})")


@command.command(name="show")
@click.argument("path", type=click.Path(file_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@click.option(
    "--png",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Render nominal and deformed shapes to this PNG.",
)
def show(path: Path, as_json: bool, png: Path | None) -> None:
    """Per object and BC: split, load, reaction, max deflection."""
    from virdo_est.dataset.store import load_dataset
    from virdo_est.dataset.summary import bc_summary, object_summary, render_png

    ds = load_dataset(path)
    rows = bc_summary(ds)
    if png is not None:
        render_png(ds, png)
    if as_json:
        click.echo(json.dumps({"path": str(path), "objects": object_summary(ds), "bcs": rows}, indent=1))
        return
    for o in object_summary(ds):
        click.echo(
            f"{o['name']}: {o['material']['name']} (E {o['material']['E_Pa']:.3g} Pa, nu {o['material']['nu']}), "
            f"{o['bcs']} BCs ({o['test_bcs']} test, {o['blended_bcs']} blended, {o['val_bcs']} of them "
            "validation), "
            f"max deflection {1000 * o['max_deflection_m']:.1f} mm"
        )
    click.echo(f"{'object':<16}{'bc':>4} {'split':<6}{'load_N':>28}{'reaction_N':>28}{'max_defl_mm':>12}")
    for r in rows:
        load = " ".join(f"{v:8.3f}" for v in r["load_N"])
        reac = " ".join(f"{v:8.3f}" for v in r["reaction_N"])
        click.echo(
            f"{r['object']:<16}{r['bc']:>4} {r['split']:<6}{load:>28}{reac:>28}{1000 * r['max_deflection_m']:>12.2f}"
        )
    if png is not None:
        click.echo(f"wrote {png}")
