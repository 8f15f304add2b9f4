"""The Rerun recording (``.rrd``) of a replay.

Entities (world frame ``world``, right-handed, z up; object geometry under ``world/object``, placed by
``T_world_object`` when given):

- ``world/camera`` (Transform3D from ``T_world_camera``), ``world/camera/depth``: Pinhole (K, once; again if
  it changes) and DepthImage (metres);
- ``world/object``: Transform3D; ``world/object/mesh``: Mesh3D, triangle indices once (static, fixed topology),
  vertex positions and deflection colours per frame; ``world/object/deflection``: Arrows3D from the
  nominal to the deformed vertex positions; ``world/object/cloud``: Points3D, the cropped object cloud;
- ``plots/wrench/force`` and ``plots/wrench/torque`` (N, N·m, 3 series), ``plots/latent`` (k series),
  ``plots/latent_std`` (square roots of the covariance diagonal), ``plots/solver/residual``,
  ``plots/solver/iterations``, ``plots/tip_deflection`` (m, norm): Scalars;
- ``status``: TextLog per frame (WARN when the estimate is flagged).

Timelines: ``ros_time`` (the frame's stamp on the source clock, a timestamp), ``source_log_time`` (the
depth image's log time) and ``frame`` (the frame sequence). Rerun's own wall-clock ``log_time`` and
``log_tick`` timelines are switched off, so a file depends only on its inputs.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import rerun as rr

from replay.errors import ReplayError
from replay.sinks import FrameOutput, deflection_colors
from virdo_est.files import atomic_path

MAX_ARROWS = 2000


class RerunSink:
    """Write :class:`FrameOutput` records to a Rerun ``.rrd`` file (atomically; see the module docstring).

    ``application_id`` / ``recording_id`` name the recording (a fixed ``recording_id`` makes files
    reproducible); ``deflection_scale_m``: deflection (m) shown red (None: each frame's largest).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        application_id: str = "virdo-est",
        recording_id: str | None = None,
        deflection_scale_m: float | None = None,
    ) -> None:
        self.path = Path(path)
        self.application_id = application_id
        self.recording_id = recording_id
        self.deflection_scale_m = deflection_scale_m
        self.frames = 0
        self._open = False

    def __enter__(self) -> Self:
        parent = self.path.parent
        if not parent.is_dir():
            raise ReplayError(f"{self.path}: the output directory {parent} does not exist")
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path))  # renamed onto the path when all went well
        try:
            rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id, send_properties=False)
            rec.set_log_time_enabled(False)
            rec.set_log_tick_enabled(False)
            rec.save(self._tmp)
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for path, names in (
                ("plots/wrench/force", ["fx", "fy", "fz"]),
                ("plots/wrench/torque", ["tx", "ty", "tz"]),
            ):
                rec.log(path, rr.SeriesLines(names=names), static=True)
            self._rec = rec
        except BaseException as exc:
            self._stack.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._faces: np.ndarray | None = None
        self._K: np.ndarray | None = None
        self._latent_dim: int | None = None
        self._open = True
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self._open:
            return
        self._open = False
        try:
            self._rec.flush()
            self._rec.disconnect()
        except BaseException as err:
            self._stack.__exit__(type(err), err, err.__traceback__)
            raise
        self._stack.__exit__(exc_type, exc, tb)  # the recording renamed onto the path, or removed after an error

    def write(self, out: FrameOutput) -> None:
        """Log one frame (see the module docstring for the entities)."""
        if not self._open:
            raise ReplayError("RerunSink.write called outside its with block")
        rec = self._rec
        rec.set_time("frame", sequence=out.index)
        rec.set_time("ros_time", timestamp=np.datetime64(out.stamp_ns, "ns"))
        rec.set_time("source_log_time", timestamp=np.datetime64(out.log_time_ns, "ns"))

        if out.T_world_camera is not None:
            rec.log("world/camera", _transform(out.T_world_camera))
        image = out.depth_raw if out.depth_raw is not None else out.depth_m
        if out.K is not None and image is not None:
            h, w = image.shape
            if self._K is None or not np.array_equal(self._K, out.K):
                self._K = out.K.copy()
                rec.log(
                    "world/camera/depth",
                    rr.Pinhole(image_from_camera=out.K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF),
                )
        if out.depth_raw is not None:  # as recorded (0 = no depth)
            rec.log("world/camera/depth", rr.DepthImage(out.depth_raw, meter=float(out.depth_units_per_m)))
        elif out.depth_m is not None:
            depth = np.where(np.isfinite(out.depth_m), out.depth_m, 0.0).astype(np.float32)
            rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0))

        if out.T_world_object is not None:
            rec.log("world/object", _transform(out.T_world_object))
        if self._faces is None or not np.array_equal(self._faces, out.faces):
            if self._faces is not None:
                raise ReplayError(f"FrameOutput {out.index}: mesh topology changed; it must be fixed across frames")
            self._faces = out.faces.copy()
            rec.log(
                "world/object/mesh", rr.Mesh3D.from_fields(triangle_indices=out.faces.astype(np.uint32)), static=True
            )
        mag = out.deflection_norm_m
        scale = self.deflection_scale_m or max(float(mag.max(initial=0.0)), 1e-6)
        colors = deflection_colors(mag, scale_m=scale)
        rec.log("world/object/mesh", rr.Mesh3D.from_fields(vertex_positions=out.vertices_m, vertex_colors=colors))
        step = max(1, -(-out.vertices_m.shape[0] // MAX_ARROWS))
        tips = out.vertices_m[::step]
        vec = out.deflection_m[::step]
        rec.log("world/object/deflection", rr.Arrows3D(origins=tips - vec, vectors=vec, colors=colors[::step]))
        if out.cloud_m is not None:
            rec.log("world/object/cloud", rr.Points3D(out.cloud_m, radii=0.001))

        if out.wrench_force_N is not None and out.wrench_torque_Nm is not None:
            rec.log("plots/wrench/force", rr.Scalars(out.wrench_force_N))
            rec.log("plots/wrench/torque", rr.Scalars(out.wrench_torque_Nm))
        k = out.latent.shape[0]
        if self._latent_dim != k:
            self._latent_dim = k
            names = [f"c{i}" for i in range(k)]
            rec.log("plots/latent", rr.SeriesLines(names=names), static=True)
            rec.log("plots/latent_std", rr.SeriesLines(names=[f"σ{i}" for i in range(k)]), static=True)
        rec.log("plots/latent", rr.Scalars(out.latent))
        rec.log("plots/latent_std", rr.Scalars(np.sqrt(np.clip(np.diag(out.latent_cov), 0.0, None))))
        rec.log("plots/solver/residual", rr.Scalars(float(out.residual)))
        rec.log("plots/solver/iterations", rr.Scalars(float(out.iterations)))
        rec.log("plots/tip_deflection", rr.Scalars(float(np.linalg.norm(out.tip))))
        text = f"frame {out.index}: {out.status}" + (f" ({out.reason})" if out.reason else "")
        level = rr.TextLogLevel.WARN if out.flagged else rr.TextLogLevel.INFO
        rec.log("status", rr.TextLog(text, level=level))
        self.frames += 1


def _transform(T: np.ndarray) -> Any:
    """A 4x4 pose as a Rerun Transform3D (child to parent)."""
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])
