"""``virdo-est inspect LOG [--json]``: a thin skin over :func:`replay.sources.summary.inspect_log`."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.command(name="inspect")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON instead of a table.")
@click.option("--depth-topic", help="Use this depth image topic.")
@click.option("--camera-info-topic", help="Use this CameraInfo topic.")
@click.option("--wrench-topic", help="Use this wrench topic.")
@click.option("--tf-topic", multiple=True, help="Use these TF topics (repeatable).")
@click.option(
    "--topics-config",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="TOML file with a [topics] table of overrides.",
)
def command(
    log: Path,
    as_json: bool,
    depth_topic: str | None,
    camera_info_topic: str | None,
    wrench_topic: str | None,
    tf_topic: tuple[str, ...],
    topics_config: Path | None,
) -> None:
    """Topics, types, counts, rates and time range of LOG (.mcap, .bag or a ROS 2 bag folder), and which
    topics replay would use and why."""
    from replay.sources.summary import inspect_log
    from replay.topics import TopicOverrides

    overrides = TopicOverrides(
        depth=depth_topic, camera_info=camera_info_topic, wrench=wrench_topic, tf=tf_topic or None
    )
    if topics_config is not None:
        overrides = TopicOverrides.from_toml(topics_config).merged(overrides)
    report = inspect_log(log, overrides)
    if as_json:
        click.echo(json.dumps(report.as_dict(), indent=2))
    else:
        click.echo(report.text())
