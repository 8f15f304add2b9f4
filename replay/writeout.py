"""The pipeline's writing pass: estimates → annotated log and Rerun recording.

The estimates are computed (and optionally RTS-smoothed) first; this pass then streams the log once more: the
annotated MCAP copies every input message through while the estimates are added at their frames' log times,
and the Rerun recording gets each frame's depth image (re-read here, so no image is held in memory between the
passes), the cropped cloud, the deformed mesh and the plots. Both sinks write atomically.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calibration import CalibrationError, TFBuffer
from replay.errors import ReplayError
from replay.sinks import FrameOutput

if TYPE_CHECKING:
    from replay.pipeline import FrameResult, ReplayOptions
    from replay.topics import TopicSelection


def frame_output(
    result: FrameResult,
    *,
    object_frame: str,
    depth: Any = None,
    K: Any = None,
    tf: TFBuffer | None = None,
) -> FrameOutput:
    """One :class:`FrameOutput` from a frame's result (and, for Rerun, its depth image and the TF buffer)."""
    est = result.estimate
    status = getattr(est.status, "value", str(est.status))
    T_world_object = T_world_camera = None
    camera_frame = ""
    depth_m = None
    if tf is not None:
        root = tf.root_of(object_frame)
        with contextlib.suppress(CalibrationError):
            T_world_object = tf.lookup(root, object_frame, result.stamp_ns).matrix
        if depth is not None:
            camera_frame = depth.frame_id
            depth_m = depth.depth_m
            with contextlib.suppress(CalibrationError):
                T_world_camera = tf.lookup(root, camera_frame, result.stamp_ns).matrix
    return FrameOutput(
        index=result.index,
        log_time_ns=result.log_time_ns,
        stamp_ns=result.stamp_ns,
        frame_id=object_frame,
        vertices_m=np.asarray(est.vertices_m, dtype=np.float32),
        faces=np.asarray(est.faces, dtype=np.int32),
        deflection_m=np.asarray(est.deflection_m, dtype=np.float32),
        latent=np.asarray(est.latent, dtype=np.float64),
        latent_cov=np.asarray(est.latent_cov, dtype=np.float64),
        status=str(status),
        flagged=bool(est.flagged),
        residual=float(est.residual),
        iterations=int(est.iterations),
        wrench_force_N=result.contact_force_sensor_N,
        wrench_torque_Nm=result.contact_torque_sensor_Nm,
        wrench_frame_id=result.wrench_frame_id if result.contact_force_sensor_N is not None else "",
        tip_deflection_m=np.asarray(est.tip_deflection_m, dtype=np.float64),
        reason=str(est.reason or result.note),
        cloud_m=result.cloud_m,
        depth_m=depth_m,
        K=K,
        camera_frame_id=camera_frame,
        T_world_object=T_world_object,
        T_world_camera=T_world_camera,
    )


def write_outputs(
    log: Path,
    results: Sequence[FrameResult],
    *,
    selection: TopicSelection,
    options: ReplayOptions,
    object_frame: str,
    tf: TFBuffer,
) -> dict[str, str]:
    """Write the annotated log (``options.mcap``) and the Rerun recording (``options.rrd``) in one pass."""
    from replay.pipeline import aligned_frames
    from replay.sinks import McapAnnotator, RerunSink
    from replay.sources import open_log

    outputs: dict[str, str] = {}
    by_index = {r.index: r for r in results}
    deflection_scale = max(
        (float(getattr(r.estimate, "max_deflection_m", 0.0)) for r in results), default=0.0
    ) or None
    with contextlib.ExitStack() as stack:
        mcap = (
            stack.enter_context(McapAnnotator(log, options.mcap, deflection_scale_m=deflection_scale))
            if options.mcap is not None
            else None
        )
        rrd = (
            stack.enter_context(
                RerunSink(options.rrd, recording_id=f"virdo-est:{log.name}", deflection_scale_m=deflection_scale)
            )
            if options.rrd is not None
            else None
        )
        if rrd is None:
            for r in results:
                assert mcap is not None
                mcap.write(frame_output(r, object_frame=object_frame))
        else:
            with open_log(log) as source:
                frames, _stats = aligned_frames(source, selection, options)
                for frame in frames:
                    res = by_index.get(frame.index)
                    if res is None:
                        continue
                    if res.log_time_ns != frame.log_time_ns:
                        raise ReplayError(
                            f"{log}: frame {frame.index} aligned differently on the second pass (log time "
                            f"{frame.log_time_ns} vs {res.log_time_ns}); is the log being written to?"
                        )
                    K = None
                    if frame.camera_info is not None:
                        K = np.asarray(frame.camera_info.K, dtype=np.float64).reshape(3, 3)
                    out = frame_output(
                        res, object_frame=object_frame, depth=frame.depth, K=K, tf=tf
                    )
                    rrd.write(out)
                    if mcap is not None:
                        mcap.write(out)
    if options.mcap is not None:
        outputs["mcap"] = str(options.mcap)
    if options.rrd is not None:
        outputs["rrd"] = str(options.rrd)
    return outputs
