# ruff: noqa: N815  (unit suffixes such as _N, _m are part of the documented field names)
"""What a replay produces: each frame's :class:`FrameResult`, the :class:`StageTimes` and the :class:`ReplayReport`
(re-exported by :mod:`replay.pipeline`).

No torch: a frame's estimate is a :class:`virdo_est.records.ShapeEstimate`, so the writer process and the report's
consumers can name these records without importing the estimator.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.records import ShapeEstimate

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

__all__ = ["FrameResult", "ReplayReport", "StageTimes"]


@dataclass
class StageTimes:
    """Wall time per pipeline stage (s), as the estimating process waits for it: ``read`` is the wait for the
    next aligned frame (small where a prefetching thread reads ahead, i.e. without a writer process), ``write``
    the wait for the writer (a full queue, then its last frames and closing the files); ``start`` everything
    before the first frame (imports, loading the model and the log's index, the tare, starting the writer: a
    fixed cost that a long recording amortises; 1.0–1.4 s from a fresh process here, 0.3 s with the libraries
    already imported)."""

    start: float = 0.0
    read: float = 0.0
    crop: float = 0.0
    solve: float = 0.0
    mesh: float = 0.0
    smooth: float = 0.0
    write: float = 0.0


@dataclass(frozen=True)
class FrameResult:
    """The estimate of one frame and what it was made from (object frame, metres)."""

    index: int
    log_time_ns: int
    stamp_ns: int
    cloud_m: F32
    force_N: F64 | None
    contact_force_sensor_N: F64 | None
    contact_torque_sensor_Nm: F64 | None
    estimate: ShapeEstimate
    note: str = ""
    wrench_frame_id: str = ""
    T_world_object: F64 | None = None
    """(4, 4) pose of the object frame in its TF tree's root at the frame's stamp, None where TF has none."""
    T_world_camera: F64 | None = None
    """(4, 4) pose of the depth camera's frame in the same root, None where TF has none."""


@dataclass(frozen=True)
class ReplayReport:
    """The summary of one replay (``to_dict`` gives the JSON report)."""

    log: str
    frames: int
    frames_estimated: int
    frames_flagged: int
    wall_s: float
    fps: float
    realtime_factor: float
    duration_s: float
    stage_s: dict[str, float]
    align: dict[str, int]
    object: str
    object_frame: str
    model: str
    smooth: str
    tare: str
    topics: dict[str, Any]
    flags: dict[str, int]
    accuracy: dict[str, float] | None
    outputs: dict[str, str]
    options: dict[str, Any]
    evaluation_s: float = 0.0
    """Time of the comparison with the truth sidecar (not part of ``wall_s``: evaluation, not replay)."""
    crop_exclusion: str = ""
    """What the default crop excluded (the gripper's fixture region), or why nothing."""
    model_notes: list[str] = field(default_factory=list)
    """Problems of the model file itself (``virdo_est.evaluate.model_notes``)."""
    tare_rest: dict[str, Any] | None = None
    """``--tare auto``: the rest stretch the bias came from (seconds from the wrench stream's first sample) and
    how still it was (noise, trend and its t per axis, what ended it: :meth:`calibration.rest.RestStretch.to_dict`),
    with the bias; None otherwise."""
    input_notes: dict[str, int] = field(default_factory=dict)
    """What the preprocessing met, frame by frame (``empty_crop``, ``no_tf``, ``no_wrench``, ``wrench_unusable``;
    ``notes``: the preprocessor's notes). ``flags`` counts the flagged frames by their estimate's status (the
    reason a frame was flagged: its counts add up to ``frames_flagged``)."""

    shape_filled: dict[str, int] = field(default_factory=dict)
    """Frames whose mesh had vertices filled from their neighbours, where the inverse deformation did not converge
    (``ShapeConfig.max_filled``): {``frames``: how many, ``vertices_max``: the most in one frame}; {} if none."""

    @property
    def realtime_factor_after_start(self) -> float:
        """Recording duration ÷ the wall time after the start-up (``stage_s["start"]``): the rate a long recording
        approaches, where the fixed start-up no longer counts."""
        steady = self.wall_s - float(self.stage_s.get("start", 0.0))
        return self.duration_s / steady if steady > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (with ``realtime_factor_after_start``)."""
        return {**asdict(self), "realtime_factor_after_start": self.realtime_factor_after_start}
