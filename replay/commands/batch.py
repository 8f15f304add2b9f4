"""``virdo-est batch DIR --out OUT``: replay every log under DIR, serially or as Ray tasks (see :mod:`replay.batch`)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("batch")
@click.argument("folder", metavar="DIR", type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder (created): OUT/<name>.annotated.mcap, .rrd, .report.json and OUT/batch.json.")
@click.option("--engine", type=click.Choice(["serial", "ray"]), default="serial", show_default=True,
              help="serial: one log after the other in this process; ray: one Ray task per log.")
@click.option("--ray-address", help="A running Ray cluster (default: a local Ray started for the run).")
@click.option("--workers", type=click.IntRange(min=1),
              help="Logs replayed at once with --engine ray (default: this machine's cores, or what the cluster "
                   "packs).")
@click.option("--retries", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --engine ray: runs again of a log whose worker process died (a bad log is never retried).")
@click.option("--model", "model", default="default", show_default=True, help="Model file, or 'default'.")
@click.option("--calib", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Calibration TOML, for every log.")
@click.option("--object", "object_name", help="Which of the model's objects is held.")
@click.option("--smooth", type=click.Choice(["none", "rts"]), default="none", show_default=True)
@click.option("--rrd/--no-rrd", default=True, show_default=True, help="Write OUT/<name>.rrd too.")
@click.option("--slices", type=click.IntRange(min=1), default=1, show_default=True,
              help="Split each log into this many time slices replayed at once (for long recordings).")
@click.option("--warmup", "warmup_s", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="With --slices: seconds estimated before each slice and discarded.")
@click.option("--overlap", "overlap_s", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="With --slices and --smooth rts: seconds smoothed past each slice's end and discarded.")
@click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
def command(
    folder: Path,
    out: Path,
    engine: str,
    ray_address: str | None,
    workers: int | None,
    retries: int,
    model: str,
    calib: Path | None,
    object_name: str | None,
    smooth: str,
    rrd: bool,
    slices: int,
    warmup_s: float,
    overlap_s: float,
    quiet: bool,
) -> None:
    """Replay every log under DIR (.mcap files, .bag files, rosbag2 folders; truth sidecars and other files are
    ignored) with the pipeline of 'replay'. Exit status 1 when any log failed, after all the others finished."""
    from replay.batch import BatchOptions, replay_folder

    options = BatchOptions(
        model=model, calib=calib, object_name=object_name, smooth=smooth,  # type: ignore[arg-type]
        rrd=rrd, engine=engine, ray_address=ray_address, workers=workers,  # type: ignore[arg-type]
        retries=retries, progress=not quiet,
    )
    result = replay_folder(folder, out, options, slices=slices, warmup_s=warmup_s, overlap_s=overlap_s)
    failed = [s for s in result.sessions if s.status != "ok"]
    if not quiet:
        for s in result.sessions:
            click.echo(f"{s.status:<6} {s.wall_s:7.1f} s  {s.log}" + (f": {s.error}" if s.error else ""))
        click.echo(f"{len(result.sessions) - len(failed)} of {len(result.sessions)} logs replayed in "
                   f"{result.wall_s:.1f} s ({result.sessions_per_hour:.0f} sessions/h, engine {result.engine}); "
                   f"{out / 'batch.json'}")
    for s in failed if quiet else ():
        click.echo(f"failed: {s.log}: {s.error}", err=True)
    if failed:
        raise SystemExit(1)
