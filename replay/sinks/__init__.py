"""Output sinks: the annotated log (:class:`McapAnnotator`) and the Rerun recording (:class:`RerunSink`).

Both take a stream of :class:`FrameOutput` records (one per replayed frame, built by the pipeline from a
:class:`~virdo_est.records.ShapeEstimate` and its :class:`~replay.records.Frame`'s context), in non-decreasing
``log_time_ns`` order, and both write atomically: everything goes to a temporary file in the output's directory,
renamed onto the output path only when the ``with`` block exits cleanly, so an interrupted run leaves no file that
looks complete.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from replay.errors import ReplayError
from virdo_est.records import EstimateStatus, ShapeEstimate

if TYPE_CHECKING:
    from replay.sinks.mcap_sink import McapAnnotator
    from replay.sinks.rerun_sink import RerunSink

__all__ = ["FrameOutput", "McapAnnotator", "RerunSink", "deflection_colors"]


def _arr(name: str, value: object, shape: tuple[int | None, ...], dtype: type, index: int) -> NDArray[Any]:
    a: NDArray[Any] = np.asarray(value, dtype=dtype)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ReplayError(f"FrameOutput {index}: {name} has shape {a.shape}, expected {want}")
    return a


@dataclass(frozen=True)
class FrameOutput:
    """One replayed frame as the sinks write it: the frame's :class:`~virdo_est.records.ShapeEstimate` and the
    frame's context (its times, frame ids, the wrench used, the cloud and depth image for the Rerun view).

    It is what crosses into the writer process, so it is checked here (shapes, index ranges, times) and its
    estimate's arrays brought to the dtypes the sinks write: ``vertices_m`` / ``deflection_m`` (V, 3) float32,
    ``faces`` (F, 3) int32 (same topology every frame), ``latent`` (k,) / ``latent_cov`` (k, k) /
    ``tip_deflection_m`` (3,) float64. The estimate's fields are read through it (``vertices_m``, ``status``
    as its name, ``flagged``, ``residual``: metres, mean |SDF|, ``iterations``; ``reason``: the estimate's, or
    the frame's ``note`` when it gives none).

    Times: ``log_time_ns`` is the log time of the frame's depth image (the annotated log writes every
    estimate message at exactly this log time), ``stamp_ns`` the frame's aligned stamp (header clock).
    Geometry is in ``frame_id``, the object frame, metres (nominal = vertices - deflection).
    Wrench: the compensated contact wrench used, ``wrench_force_N`` (3,), ``wrench_torque_Nm`` (3,) in
    ``wrench_frame_id`` (None when the frame had no F/T).
    Optional, for the Rerun view: ``cloud_m`` (N, 3) float32 cropped object cloud in ``frame_id``;
    ``depth_m`` (H, W) float32 metres with ``K`` (3, 3) intrinsics and ``camera_frame_id``, or instead the
    recorded integer image ``depth_raw`` (H, W) uint16 with ``depth_units_per_m`` (1000 for millimetres: half
    the bytes to encode, no conversion);
    ``T_world_object`` and ``T_world_camera`` (4, 4) float64 poses in the world frame.
    """

    estimate: ShapeEstimate
    index: int
    log_time_ns: int
    stamp_ns: int
    frame_id: str
    wrench_force_N: NDArray[np.float64] | None = None  # noqa: N815 (unit suffix, as in docs/interfaces.md)
    wrench_torque_Nm: NDArray[np.float64] | None = None  # noqa: N815
    wrench_frame_id: str = ""
    note: str = ""
    """What the frame's preprocessing met (an empty crop, no TF), shown as ``reason`` where the estimate has none."""
    cloud_m: NDArray[np.float32] | None = None
    depth_m: NDArray[np.float32] | None = None
    K: NDArray[np.float64] | None = None
    camera_frame_id: str = ""
    T_world_object: NDArray[np.float64] | None = None
    T_world_camera: NDArray[np.float64] | None = None
    depth_raw: NDArray[np.uint16] | None = None
    depth_units_per_m: float = 1000.0

    def __post_init__(self) -> None:
        i = self.index
        s = object.__setattr__
        est = self.estimate
        if not isinstance(est, ShapeEstimate) or not isinstance(est.status, EstimateStatus):
            raise ReplayError(f"FrameOutput {i}: estimate must be a ShapeEstimate, got {type(est).__name__}")
        vertices = _arr("vertices_m", est.vertices_m, (None, 3), np.float32, i)
        faces = _arr("faces", est.faces, (None, 3), np.int32, i)
        v = vertices.shape[0]
        deflection = _arr("deflection_m", est.deflection_m, (v, 3), np.float32, i)
        if faces.size and (faces.min() < 0 or faces.max() >= v):
            raise ReplayError(f"FrameOutput {i}: faces index outside the {v} vertices")
        latent = _arr("latent", est.latent, (None,), np.float64, i)
        k = latent.shape[0]
        s(self, "estimate", replace(
            est, vertices_m=vertices, faces=faces, deflection_m=deflection, latent=latent,
            latent_cov=_arr("latent_cov", est.latent_cov, (k, k), np.float64, i),
            tip_deflection_m=_arr("tip_deflection_m", est.tip_deflection_m, (3,), np.float64, i),
            residual=float(est.residual), iterations=int(est.iterations), flagged=bool(est.flagged),
        ))
        for name in ("wrench_force_N", "wrench_torque_Nm"):
            if getattr(self, name) is not None:
                s(self, name, _arr(name, getattr(self, name), (3,), np.float64, i))
        if (self.wrench_force_N is None) != (self.wrench_torque_Nm is None):
            raise ReplayError(f"FrameOutput {i}: give both wrench_force_N and wrench_torque_Nm, or neither")
        if self.cloud_m is not None:
            s(self, "cloud_m", _arr("cloud_m", self.cloud_m, (None, 3), np.float32, i))
        if self.depth_m is not None:
            s(self, "depth_m", _arr("depth_m", self.depth_m, (None, None), np.float32, i))
        if self.depth_raw is not None:
            s(self, "depth_raw", _arr("depth_raw", self.depth_raw, (None, None), np.uint16, i))
            if not (np.isfinite(self.depth_units_per_m) and self.depth_units_per_m > 0):
                raise ReplayError(f"FrameOutput {i}: depth_units_per_m must be > 0, got {self.depth_units_per_m}")
        if self.K is not None:
            s(self, "K", _arr("K", self.K, (3, 3), np.float64, i))
        for name in ("T_world_object", "T_world_camera"):
            if getattr(self, name) is not None:
                s(self, name, _arr(name, getattr(self, name), (4, 4), np.float64, i))
        if self.log_time_ns < 0:
            raise ReplayError(f"FrameOutput {i}: log_time_ns {self.log_time_ns} is negative")

    # the estimate's fields, as the sinks read them
    @property
    def vertices_m(self) -> NDArray[np.float32]:
        """(V, 3) float32 deformed mesh vertices (m)."""
        return self.estimate.vertices_m

    @property
    def faces(self) -> NDArray[np.int32]:
        """(F, 3) int32 triangles."""
        return self.estimate.faces

    @property
    def deflection_m(self) -> NDArray[np.float32]:
        """(V, 3) float32 per-vertex displacement from the nominal shape (m)."""
        return self.estimate.deflection_m

    @property
    def latent(self) -> NDArray[np.float64]:
        """(k,) latent code."""
        return self.estimate.latent

    @property
    def latent_cov(self) -> NDArray[np.float64]:
        """(k, k) its covariance."""
        return self.estimate.latent_cov

    @property
    def tip_deflection_m(self) -> NDArray[np.float64]:
        """(3,) tip deflection (m)."""
        return self.estimate.tip_deflection_m

    @property
    def status(self) -> str:
        """The estimate's status, by name (``EstimateStatus`` value)."""
        return str(self.estimate.status.value)

    @property
    def flagged(self) -> bool:
        return self.estimate.flagged

    @property
    def residual(self) -> float:
        return self.estimate.residual

    @property
    def iterations(self) -> int:
        return self.estimate.iterations

    @property
    def reason(self) -> str:
        """Why the frame is flagged (the estimate's reason, else the frame's note)."""
        return str(self.estimate.reason or self.note)

    @property
    def deflection_norm_m(self) -> NDArray[np.float32]:
        """(V,) float32 metres: per-vertex deflection magnitude."""
        return np.linalg.norm(self.deflection_m, axis=1).astype(np.float32)

    @property
    def tip(self) -> NDArray[np.float64]:
        """``tip_deflection_m`` (3,) metres."""
        return self.tip_deflection_m


def deflection_colors(magnitude_m: NDArray[np.floating], *, scale_m: float) -> NDArray[np.uint8]:
    """(V, 4) RGBA uint8 colours for deflection magnitudes: blue (0) through green to red (>= ``scale_m``)."""
    x = np.clip(np.asarray(magnitude_m, dtype=np.float64) / max(scale_m, 1e-12), 0.0, 1.0)
    r = np.clip(2.0 * x - 0.5, 0.0, 1.0)
    g = np.clip(1.5 - np.abs(4.0 * x - 2.0), 0.0, 1.0)
    b = np.clip(1.5 - 2.0 * x, 0.0, 1.0)
    rgba = np.stack([r, g, b, np.ones_like(x)], axis=-1)
    return np.round(rgba * 255.0).astype(np.uint8)


def __getattr__(name: str) -> object:
    # the sinks import mcap/rosbags and rerun: load them only when asked for
    if name == "McapAnnotator":
        from replay.sinks.mcap_sink import McapAnnotator

        return McapAnnotator
    if name == "RerunSink":
        from replay.sinks.rerun_sink import RerunSink

        return RerunSink
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
