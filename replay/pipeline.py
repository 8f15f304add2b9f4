# ruff: noqa: F401  (the names re-exported below are this module's public interface)
"""The session pipeline: read → align → calibrate/crop → estimate → write, over one recorded log.

:func:`replay_log` is the library function behind ``virdo-est replay`` (and ``virdo-est demo``). It streams the
log twice at most: the first pass estimates every frame (keeping only small per-frame results: the cropped cloud
and the estimate), an optional offline RTS pass smooths the latent codes and recomputes the shapes, and the
second pass writes the outputs (the annotated MCAP copies every input message through, so it reads the input
again anyway; the Rerun file gets the depth images from that pass too, so no image is ever held in memory
beyond the aligner's window).

Frames (docs/interfaces.md): the object frame is the model's object frame in metres (the built-in tool's
mesh frame, or the user's mesh frame), named ``object_frame`` in TF; the camera cloud is moved into it with TF
at each frame's stamp. The F/T reading is compensated (calibration file ``[ft]``, or ``tare="auto"``: the mean
over the first rest stretch, :mod:`calibration.rest`) into the contact wrench in the sensor frame, and the model's
force input is the fixture reaction ``u = -R_object_sensor @ f_contact``.

The parts live in their own modules, re-exported here (what ``from replay.pipeline import ...`` has always given):
:mod:`replay.options` (:class:`ReplayOptions`), :mod:`replay.results` (:class:`FrameResult`,
:class:`ReplayReport`, :class:`StageTimes`), :mod:`replay.session` (:class:`~replay.session.ReplaySession`: the
set-up, the estimating pass and the consumers of the frames' results), :mod:`replay.tare` (``--tare auto``),
:mod:`replay.accuracy` (the comparison with a truth sidecar), :mod:`replay.report` (flag counts, the PNG report)
and :mod:`replay.writeout` (the writing pass).
"""

from __future__ import annotations

import os
from pathlib import Path

from replay.accuracy import accuracy_against_truth, match_truth_frames
from replay.options import ReplayOptions, SmoothMode, TareMode
from replay.report import flag_counts, write_png_report
from replay.results import FrameResult, ReplayReport, StageTimes
from replay.session import (
    ReplaySession,
    default_crop_box,
    default_exclusions,
    deflection_scale_for,
)
from replay.tare import (
    TARE_READ_NS,
    TARE_REST,
    TARE_SHORT_NS,
    _tare,
    _tare_rest,
    _wrench_samples,
    auto_tare,
    auto_tare_rest,
)

__all__ = [
    "TARE_READ_NS",
    "TARE_REST",
    "TARE_SHORT_NS",
    "FrameResult",
    "ReplayOptions",
    "ReplayReport",
    "ReplaySession",
    "SmoothMode",
    "StageTimes",
    "TareMode",
    "accuracy_against_truth",
    "auto_tare",
    "auto_tare_rest",
    "default_crop_box",
    "default_exclusions",
    "deflection_scale_for",
    "flag_counts",
    "match_truth_frames",
    "replay_log",
    "write_png_report",
]


def replay_log(log_path: str | os.PathLike[str], options: ReplayOptions | None = None) -> ReplayReport:
    """Estimate the tool's shape at every depth frame of a recorded log and write the requested outputs.

    ``log_path``: a ``.mcap`` file, a ROS 1 ``.bag`` or a ROS 2 bag folder (never modified). Returns the
    :class:`ReplayReport` (also written as JSON when ``options.json_report`` is set). Raises
    :class:`~replay.errors.ReplayError` (or another domain error) with a one-line message for bad input.
    """
    import contextlib

    import torch
    from threadpoolctl import threadpool_limits

    opts = options or ReplayOptions()
    previous = torch.get_num_threads()
    with contextlib.ExitStack() as stack:
        if opts.threads is not None:
            torch.set_num_threads(max(1, opts.threads))
            stack.callback(torch.set_num_threads, previous)
            # numpy's BLAS pool too: its idle threads spin, and with the writer process on the other core they
            # took the CPU from the estimator (22 against 32 frames/s here)
            stack.enter_context(threadpool_limits(limits=max(1, opts.threads)))
        return ReplaySession(Path(log_path), opts).run()
