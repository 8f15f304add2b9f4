"""``virdo-est simulate``: write a synthetic recorded session (depth + F/T + TF) and its ground truth."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal, cast

import click

from replay.simulate import FORMATS, LogFormat, SessionConfig, SessionInfo, simulate_session
from virdo_est.errors import ConfigError

_ROLES = ("depth", "camera_info", "wrench", "tf", "tf_static")


def _topic_overrides(values: tuple[str, ...]) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values:
        role, sep, name = v.partition("=")
        if not sep or role not in _ROLES or not name:
            raise ConfigError(f"--topic expects ROLE=NAME with ROLE one of {', '.join(_ROLES)}, got {v!r}")
        out[role] = name
    return out


def build_config(
    *,
    fmt: str,
    obj: str | None,
    frames: int,
    seed: int,
    depth_encoding: str,
    drop_depth: float,
    jitter_ms: float,
    extra_topics: bool,
    topics: tuple[str, ...],
    mesh_size: float | None,
    overwrite: bool,
    ft_calibration_poses: int = 0,
    depth_transport: str = "raw",
    mesh: Path | None = None,
    spec: Path | None = None,
    dataset: Path | None = None,
    loads: str | None = None,
    gripper: bool = True,
    sensor_roll: float = 0.0,
    static_s: float | None = None,
    ramp_s: float | None = None,
    peak_force: float | None = None,
) -> SessionConfig:
    """The :class:`SessionConfig` the command line describes (defaults elsewhere)."""
    base = SessionConfig()
    obj = _object_name(obj, mesh=mesh, spec=spec, dataset=dataset)
    cfg = replace(
        base,
        format=cast("LogFormat", fmt),
        object=obj,
        mesh_file=None if mesh is None else str(mesh),
        spec_file=None if spec is None else str(spec),
        dataset=None if dataset is None else str(dataset),
        frames=frames,
        seed=seed,
        overwrite=overwrite,
        camera=replace(base.camera, encoding=cast("Literal['16UC1', '32FC1']", depth_encoding),
                       transport=cast("Literal['raw', 'compressedDepth']", depth_transport)),
        robustness=replace(
            base.robustness, drop_depth_fraction=drop_depth, jitter_ms=jitter_ms, extra_topics=extra_topics
        ),
        topics=replace(base.topics, **_topic_overrides(topics)),
        rig=replace(base.rig, ft_calibration_poses=ft_calibration_poses, gripper=gripper,
                    sensor_roll_deg=sensor_roll),
        load=replace(base.load, static_s=static_s, ramp_s=ramp_s, peak_force_N=peak_force,
                     spec_loads=_load_indices(loads)),
    )
    if mesh_size is not None:
        if dataset is not None:
            raise ConfigError("--mesh-size does not apply with --dataset (the dataset's own FEM mesh is used)")
        cfg = replace(cfg, mesh_size_m=mesh_size)
    return cfg


def _object_name(obj: str | None, *, mesh: Path | None, spec: Path | None, dataset: Path | None) -> str:
    """The ``--object`` a tool source implies: a built-in (default spatula), the dataset's only object, or none
    with a mesh + spec (the spec names the tool)."""
    if (mesh is None) != (spec is None):
        raise ConfigError("--mesh and --spec go together (the user's surface mesh and its TOML spec)")
    if mesh is not None:
        if dataset is not None:
            raise ConfigError("give either --dataset DIR --object NAME or --mesh FILE --spec FILE, not both")
        if obj is not None:
            raise ConfigError("--object does not apply with --mesh/--spec: the spec's name names the tool")
        return SessionConfig().object
    if dataset is not None and obj is None:
        from virdo_est.dataset.store import load_dataset

        names = [o.name for o in load_dataset(dataset).objects]
        if len(names) != 1:
            raise ConfigError(f"dataset {dataset} holds {len(names)} objects ({', '.join(names)}): choose one with "
                              "--object")
        return names[0]
    return obj if obj is not None else SessionConfig().object


def _load_indices(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        out = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--loads expects comma-separated load indices such as 0,3,5, got {text!r}") from None
    if not out:
        raise ConfigError(f"--loads expects comma-separated load indices such as 0,3,5, got {text!r}")
    return out


@click.command("simulate")
@click.argument("out", type=click.Path(path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    default="mcap",
    show_default=True,
    help="ROS 2 MCAP file, ROS 1 .bag or ROS 2 bag folder.",
)
@click.option("--object", "obj", default=None,
              help="Built-in tool name (default spatula), or the object of --dataset (default: its only one).")
@click.option("--mesh", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A user's tool: its surface mesh (STL/OBJ/PLY, metres; the tool frame is the mesh frame).")
@click.option("--spec", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A user's tool: its TOML spec (material, [fixture] = where the gripper holds it, [[load]]s).")
@click.option("--dataset", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A dataset directory (dataset make): simulate its --object with its FEM mesh and load cases.")
@click.option("--loads", metavar="I,J,...",
              help="User's tool: the load cases ([[load]] indices / BC numbers) the contact visits, in order "
                   "(default: the largest group of training loads within 30 degrees of one direction).")
@click.option("--no-gripper", is_flag=True, help="Do not render the gripper's palm and fingers.")
@click.option("--sensor-roll", type=float, default=0.0, show_default=True,
              help="Turn the F/T sensor's frame about the tool axis by this many degrees.")
@click.option("--static-s", type=click.FloatRange(min=0.0), help="Unloaded seconds at the start (default 20 %%).")
@click.option("--ramp-s", type=click.FloatRange(min=0.0, min_open=True),
              help="Seconds over which the load ramps up (default 20 %% of the session).")
@click.option("--peak-force", type=click.FloatRange(min=0.0),
              help="Peak load, N (user's tool: each load case's force scaled to it; default: the cases' forces).")
@click.option("--frames", type=click.IntRange(min=2), default=20, show_default=True, help="Depth frames (30 Hz).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every random stream.")
@click.option(
    "--depth-encoding",
    type=click.Choice(["16UC1", "32FC1"]),
    default="16UC1",
    show_default=True,
    help="16UC1 millimetres or 32FC1 metres.",
)
@click.option(
    "--depth-transport",
    type=click.Choice(["raw", "compressedDepth"]),
    default="raw",
    show_default=True,
    help="raw sensor_msgs/Image, or image_transport's <depth topic>/compressedDepth (PNG).",
)
@click.option(
    "--drop-depth",
    type=click.FloatRange(0.0, 1.0, max_open=True),
    default=0.0,
    show_default=True,
    help="Fraction of depth frames left out.",
)
@click.option(
    "--jitter-ms",
    type=click.FloatRange(0.0, 100.0),
    default=0.0,
    show_default=True,
    help="Uniform timestamp jitter (stamps and log times), ms.",
)
@click.option("--extra-topics", is_flag=True, help="Also write unrelated topics.")
@click.option(
    "--topic",
    "topics",
    multiple=True,
    metavar="ROLE=NAME",
    help=f"Rename a topic; ROLE is one of {', '.join(_ROLES)}. Repeatable.",
)
@click.option("--mesh-size", type=float, default=None, help="FEM element size in metres (default 0.0045).")
@click.option(
    "--ft-calibration-poses",
    type=click.IntRange(0, 8),
    default=0,
    show_default=True,
    help="Unloaded wrist orientations held before the session (for `calibrate ft`).",
)
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
def command(
    out: Path,
    *,
    fmt: str,
    obj: str | None,
    frames: int,
    seed: int,
    depth_encoding: str,
    depth_transport: str,
    drop_depth: float,
    jitter_ms: float,
    extra_topics: bool,
    topics: tuple[str, ...],
    mesh_size: float | None,
    ft_calibration_poses: int,
    overwrite: bool,
    mesh: Path | None,
    spec: Path | None,
    dataset: Path | None,
    loads: str | None,
    no_gripper: bool,
    sensor_roll: float,
    static_s: float | None,
    ramp_s: float | None,
    peak_force: float | None,
) -> None:
    """Write a synthetic session OUT (+ OUT's .truth.npz sidecar): a robot holds a tool, a load deforms it.

    The tool is a built-in (--object), a user's (--mesh FILE --spec SPEC.toml: held over the spec's [fixture] box,
    loaded at its [[load]] patches with their forces), or a dataset's object (--dataset DIR [--object NAME]: its FEM
    mesh and load cases)."""
    cfg = build_config(
        fmt=fmt,
        obj=obj,
        frames=frames,
        seed=seed,
        depth_encoding=depth_encoding,
        depth_transport=depth_transport,
        drop_depth=drop_depth,
        jitter_ms=jitter_ms,
        extra_topics=extra_topics,
        topics=topics,
        mesh_size=mesh_size,
        overwrite=overwrite,
        ft_calibration_poses=ft_calibration_poses,
        mesh=mesh,
        spec=spec,
        dataset=dataset,
        loads=loads,
        gripper=not no_gripper,
        sensor_roll=sensor_roll,
        static_s=static_s,
        ramp_s=ramp_s,
        peak_force=peak_force,
    )
    from tqdm import tqdm

    with tqdm(total=frames, unit="frame", desc="simulate", leave=False, disable=None) as bar:
        info = simulate_session(out, config=cfg, progress=lambda done, total: bar.update(done - bar.n))
    click.echo(_summary(info))


def _summary(info: SessionInfo) -> str:
    counts = ", ".join(f"{t} {n}" for t, n in info.message_counts.items())
    return (
        f"wrote {info.log_path} ({info.format}, {info.object}, "
        f"{info.depth_frames_written}/{info.frames} depth frames, {info.duration_s:.2f} s; "
        f"peak load {info.peak_force_N:.2f} N, max deflection "
        f"{1000 * info.max_deflection_m:.1f} mm) in {info.wall_s:.1f} s\n"
        f"truth: {info.truth_path}\nmessages: {counts}"
    )
