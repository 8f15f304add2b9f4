"""``virdo-est demo``: simulate a short session, replay it with the default model, print the accuracy."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True, help="Folder for the session and the outputs.")
@click.option("--object", "object_name", help="A built-in tool known to the default model (default: its first).")
@click.option("--frames", type=click.IntRange(min=10), default=90, show_default=True,
              help="Depth frames to simulate (30 Hz).")
@click.option("--model", default="default", show_default=True, help="Model file, or 'default'.")
@click.option("--smooth", type=click.Choice(["none", "rts"]), default="rts", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
def command(out_dir: Path, object_name: str | None, frames: int, model: str, smooth: str, seed: int) -> None:
    """Simulate a session (depth + F/T + TF, ground truth beside it), replay it, write .rrd/.mcap/PNG."""
    from replay.demo import run_demo

    result = run_demo(out_dir, object_name=object_name, frames=frames, model=model, smooth=smooth, seed=seed)
    click.echo(result.summary())
