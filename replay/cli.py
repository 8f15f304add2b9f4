"""The ``virdo-est`` command line: a thin click skin over the library functions.

Sub-commands are loaded lazily (the module is imported only when its command runs), so
``virdo-est --help`` does not pay for importing torch, open3d and rerun. Each command module lives in
:mod:`replay.commands` and exposes a click command or group named ``command``.

Exit codes: 0 ok, 1 bad input (a domain error, printed as one line), 2 usage (click's own).
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any

import click

# see virdo_est/__init__.py: OpenMP threads that spin between open3d's and torch's parallel regions
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# name -> (module, one-line help shown in ``virdo-est --help`` without importing the module)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("replay.commands.demo", "Simulate a short session, replay it with the default model, report accuracy."),
    "dataset": ("replay.commands.dataset", "Build or show a finite-element dataset of deformed tools."),
    "train": ("replay.commands.train", "Train a VIRDO model on a dataset (both stages)."),
    "evaluate": ("replay.commands.evaluate", "Table I metrics of a model on a dataset split."),
    "simulate": ("replay.commands.simulate", "Write a synthetic session (depth + F/T + TF) with ground truth."),
    "inspect": ("replay.commands.inspect", "Topics, types, rates and what replay would use, for a log."),
    "calibrate": ("replay.commands.calibrate", "F/T bias and payload, hand-eye, object pose calibration."),
    "replay": ("replay.commands.replay", "Estimate shapes over a recorded log; write .rrd, annotated .mcap, report."),
    "batch": ("replay.commands.batch", "Replay every log under a folder, serially or on Ray; OUT/batch.json."),
}


def domain_errors() -> tuple[type[BaseException], ...]:
    """The exception types that are user errors: printed as one line, exit status 1."""
    from calibration.errors import CalibrationError
    from replay.errors import ReplayError
    from virdo_est.errors import VirdoError

    return (VirdoError, CalibrationError, ReplayError)


class LazyGroup(click.Group):
    """A click group whose sub-commands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module = importlib.import_module(COMMANDS[cmd_name][0])
        cmd = module.command
        if not isinstance(cmd, click.Command):
            raise TypeError(f"{COMMANDS[cmd_name][0]}.command is not a click command")
        return cmd

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, COMMANDS[name][1]) for name in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx: click.Context) -> Any:
        errors = domain_errors()
        try:
            return super().invoke(ctx)
        except errors as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(1)
        except FileNotFoundError as exc:
            click.echo(f"error: no such file: {exc.filename or exc}", err=True)
            ctx.exit(1)
        except KeyboardInterrupt:
            click.echo("interrupted: no partial output was left behind", err=True)
            ctx.exit(130)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="virdo-est")
def main() -> None:
    """virdo-est: estimate the shape of elastically deformable tools from recorded robot logs."""
    # Two threads by default on small machines; a user can override with OMP_NUM_THREADS.
    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(min(torch.get_num_threads(), max(1, os.cpu_count() or 1)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
