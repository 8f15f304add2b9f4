"""What ``virdo-est replay`` is asked to do: :class:`ReplayOptions` (re-exported by :mod:`replay.pipeline`).

A module of its own so that the writer process (:mod:`replay.writeout`) and the session can both name the options
without importing each other.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from replay.topics import TopicOverrides

if TYPE_CHECKING:
    from replay.sinks import FrameOutput

__all__ = ["ReplayOptions", "SmoothMode", "TareMode"]

SmoothMode = Literal["none", "rts"]
TareMode = Literal["auto", "off"]


@dataclass(frozen=True)
class ReplayOptions:
    """What ``virdo-est replay`` was asked to do; every field has a default that works on simulated sessions."""

    model: str = "default"
    """A model file path, or ``default`` for the model shipped in the package."""
    calib: Path | None = None
    """A calibration TOML (``[camera]``, ``[extrinsics]``, ``[ft]``, ``[crop]``, ``[object]``); None: none."""
    object_name: str | None = None
    """Which of the model's objects is held; None: the model's only object, or the one named in the log's
    ground-truth sidecar or calibration file."""
    object_frame: str | None = None
    """TF frame of the model's object coordinates; None: from the calibration file's ``[object]``, else
    ``tool``."""
    tare: TareMode = "auto"
    """With no ``[ft]`` calibration: ``auto`` subtracts the mean wrench of the first unloaded rest stretch;
    ``off`` uses the raw reading (only right for a pre-compensated wrench topic)."""
    smooth: SmoothMode = "none"
    """``rts``: an offline Rauch–Tung–Striebel pass over the latent codes, shapes recomputed from them."""
    time_source: Literal["header", "log"] = "header"
    """Align streams on header stamps or on log times."""
    topics: TopicOverrides = field(default_factory=TopicOverrides)
    """Topic overrides (None fields: discovered by message type)."""
    rrd: Path | None = None
    """Rerun output (.rrd)."""
    mcap: Path | None = None
    """Annotated log output (.mcap, or .bag for ROS 1 input)."""
    json_report: Path | None = None
    """JSON report output."""
    png_report: Path | None = None
    """PNG report output (deflection over time, residual, latent)."""
    truth: Path | None = None
    """Ground-truth sidecar (.truth.npz); None: ``LOG.truth.npz`` if it exists."""
    use_truth: bool = True
    """Look for the sidecar next to the log when ``truth`` is None."""
    max_frames: int | None = None
    """Stop after this many frames (None: all)."""
    exclude_fixture: bool = True
    """Drop the points of the gripper's fixture region (the model file's fixture box) from every cloud."""
    start_ns: int | None = None
    """A time window (log time, ns): only the frames with ``start_ns <= log time < end_ns`` are kept (written,
    reported, compared with the truth); None: no bound. Frames before the window's warm-up are read (their TF
    kept) but not estimated; reading stops after its overlap. The time slices of :mod:`replay.batch`."""
    end_ns: int | None = None
    """See ``start_ns``."""
    warmup_ns: int = 0
    """Frames in ``[start_ns - warmup_ns, start_ns)`` are estimated and discarded: the filter's state settles
    before the first kept frame."""
    overlap_ns: int = 0
    """Frames in ``[end_ns, end_ns + overlap_ns)`` are estimated and discarded: with ``smooth="rts"`` the
    backward pass over the kept frames has the frames after them."""
    on_frame: Callable[[FrameOutput], None] | None = None
    """Called with each kept frame's output (:func:`replay.writeout.frame_output`, no depth image; smoothed with
    ``smooth="rts"``) in frame order: how a time slice hands its estimates back."""
    crop_margin_m: float = 0.03
    """Margin around the nominal shape's bounding box of the default crop box (m); the deflection of the tool
    must stay inside it."""
    progress: bool = True
    """Show a progress bar on stderr."""
    deflection_scale_m: float | None = None
    """The deflection (m) shown in the outputs' top colour; None: 5 % of the tool's length."""
    wrench_window_s: float = 0.02
    """Each frame's wrench is the mean of the F/T samples within this window centred on its stamp (at least
    two; else the samples either side interpolated): ten samples of a 500 Hz sensor, so a third of the noise of
    one interpolated sample, and no lag on a load that changes linearly over 20 ms; shorter than a 30 Hz depth
    frame's period, so no sample serves two frames. 0: interpolate (the F/T noise of one sample per frame, the
    cause of most of the bend estimated at rest). At most 0.04 s (twice the aligner's tolerance)."""
    concurrent_write: bool = True
    """Write the outputs in a second process while the frames are estimated (with ``--smooth rts``, while the
    smoothed shapes are recomputed); False: in this process, after the estimation."""
    threads: int | None = 1
    """torch threads during the replay (restored after); None: leave torch's setting. The per-frame problems are
    small (a few hundred points): one thread was fastest here (18.7 frames/s against 17.0 with two, and 11.5 with
    two and OpenMP's active waiting)."""
