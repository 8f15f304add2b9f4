"""``virdo-est replay LOG``: estimate the tool's shape over a recorded log, write .rrd / annotated .mcap / reports."""

from __future__ import annotations

from pathlib import Path

import click

from replay.topics import TopicOverrides


def _summary_table(report: object) -> str:
    from replay.pipeline import ReplayReport

    assert isinstance(report, ReplayReport)
    lines = [
        f"log               {report.log}",
        f"object            {report.object} (frame {report.object_frame}), model {report.model}",
        f"frames            {report.frames} ({report.frames_estimated} estimated, {report.frames_flagged} flagged)",
        f"speed             {report.fps:.1f} frames/s, {report.realtime_factor:.2f}x real time "
        f"({report.wall_s:.1f} s for {report.duration_s:.1f} s of recording; "
        f"{report.realtime_factor_after_start:.2f}x after the {report.stage_s.get('start', 0.0):.1f} s start-up)",
        "stages (s)        " + ", ".join(f"{k} {v:.2f}" for k, v in report.stage_s.items()),
        f"F/T compensation  {report.tare}",
        f"crop              {report.crop_exclusion}",
    ]
    lines += [f"model note        {n}" for n in report.model_notes]
    if report.flags:  # flagged frames by reason, largest count first
        lines.append("flagged by reason " + ", ".join(f"{k} {v}" for k, v in report.flags.items()))
    if report.shape_filled:
        lines.append(f"mesh              {report.shape_filled['frames']} frame(s) with vertices filled from their "
                     f"neighbours where the inverse deformation did not converge (at most "
                     f"{report.shape_filled['vertices_max']} in a frame)")
    if report.input_notes:
        lines.append("input notes       " + ", ".join(f"{k} {v}" for k, v in sorted(report.input_notes.items())))
    if report.accuracy is not None:
        a = report.accuracy
        lines.append(
            f"accuracy          CD x1e3 {a['cd_mean'] * 1e3:.3f} (normalised), deflection error "
            f"{a['deflection_err_m_mean'] * 1e3:.2f} mm, tip error {a['tip_deflection_err_m_mean'] * 1e3:.2f} mm "
            f"(true tip deflection {a['tip_deflection_m_mean'] * 1e3:.1f} mm on average)"
        )
        lines.append(
            f"deflections       tip error {100 * a['tip_deflection_err_frac']:.0f} % of the true tip deflection "
            f"over {a['frames_loaded']:.0f} loaded frames, bend at rest {a['bend_at_rest_m_mean'] * 1e3:.2f} mm "
            f"(mean estimated tip deflection, unloaded frames), surface error "
            f"{a['surface_err_m_rms'] * 1e3:.2f} mm RMS (undeformed shape: {a['nominal_surface_err_m_rms'] * 1e3:.2f})"
        )
    for k, v in report.outputs.items():
        lines.append(f"{k:<17} {v}")
    return "\n".join(lines)


@click.command("replay")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--model", "model", default="default", show_default=True, help="Model file, or 'default'.")
@click.option("--calib", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Calibration TOML.")
@click.option("--object", "object_name", help="Which of the model's objects is held.")
@click.option("--object-frame", help="TF frame of the model's object coordinates (default: calib, else 'tool').")
@click.option("--rrd", type=click.Path(dir_okay=False, path_type=Path), help="Write a Rerun recording here.")
@click.option("--mcap", type=click.Path(dir_okay=False, path_type=Path), help="Write the annotated log here.")
@click.option("--smooth", type=click.Choice(["none", "rts"]), default="none", show_default=True)
@click.option("--tare", type=click.Choice(["auto", "off"]), default="auto", show_default=True,
              help="Without [ft] calibration: subtract the mean wrench of the first static stretch.")
@click.option("--time-source", type=click.Choice(["header", "log"]), default="header", show_default=True)
@click.option("--truth", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Ground-truth sidecar (default: LOG.truth.npz when present).")
@click.option("--no-truth", is_flag=True, help="Do not look for a ground-truth sidecar.")
@click.option("--json", "json_report", type=click.Path(dir_okay=False, path_type=Path), help="JSON report.")
@click.option("--png", "png_report", type=click.Path(dir_okay=False, path_type=Path), help="PNG report.")
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after this many frames.")
@click.option("--no-fixture-exclusion", is_flag=True,
              help="Keep the points of the gripper's fixture region (excluded by default: the model file's "
                   "fixture box).")
@click.option("--depth-topic")
@click.option("--camera-info-topic")
@click.option("--wrench-topic")
@click.option("--tf-topic", multiple=True)
@click.option("--topics-config", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TOML file with a [topics] table of overrides.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch threads (the per-frame solves are small: one was fastest on 2 cores).")
@click.option("--quiet", is_flag=True, help="No progress bar and no summary.")
def command(
    log: Path,
    model: str,
    calib: Path | None,
    object_name: str | None,
    object_frame: str | None,
    rrd: Path | None,
    mcap: Path | None,
    smooth: str,
    tare: str,
    time_source: str,
    truth: Path | None,
    no_truth: bool,
    json_report: Path | None,
    png_report: Path | None,
    max_frames: int | None,
    no_fixture_exclusion: bool,
    depth_topic: str | None,
    camera_info_topic: str | None,
    wrench_topic: str | None,
    tf_topic: tuple[str, ...],
    topics_config: Path | None,
    threads: int,
    quiet: bool,
) -> None:
    """Read -> align -> calibrate/crop -> estimate -> write, over LOG (.mcap, .bag or a ROS 2 bag folder)."""
    from replay.pipeline import ReplayOptions, replay_log

    topics = TopicOverrides(
        depth=depth_topic, camera_info=camera_info_topic, wrench=wrench_topic, tf=tf_topic or None
    )
    if topics_config is not None:
        topics = TopicOverrides.from_toml(topics_config).merged(topics)
    options = ReplayOptions(
        model=model,
        calib=calib,
        object_name=object_name,
        object_frame=object_frame,
        tare=tare,  # type: ignore[arg-type]
        smooth=smooth,  # type: ignore[arg-type]
        time_source=time_source,  # type: ignore[arg-type]
        topics=topics,
        rrd=rrd,
        mcap=mcap,
        json_report=json_report,
        png_report=png_report,
        truth=truth,
        use_truth=not no_truth,
        max_frames=max_frames,
        exclude_fixture=not no_fixture_exclusion,
        progress=not quiet,
        threads=threads,
    )
    report = replay_log(log, options)
    if not quiet:
        click.echo(_summary_table(report))
