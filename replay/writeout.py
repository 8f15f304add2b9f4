"""The pipeline's writing pass: estimates → annotated log and Rerun recording.

This pass streams the log once more, while the estimator still works on later frames (:class:`ConcurrentWriter`,
a second process) or after it (``write_outputs`` in process): the annotated MCAP copies every input message
through while the estimates are added at their frames' log times, and the Rerun recording gets each frame's depth
image, the cropped cloud, the deformed mesh and the plots. The depth images come with the frames' outputs when the
estimator streams them to the writer (``WriteOptions.depth_attached``: the image the estimator decoded anyway, sent
through the pipe); otherwise (all outputs at once, or smoothed ones) the log's depth stream is re-read here, so no
image is held in memory between the passes. Both sinks write atomically.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from replay.errors import ReplayError
from replay.sinks import FrameOutput

if TYPE_CHECKING:
    from replay.options import ReplayOptions
    from replay.records import DepthImage, Frame
    from replay.results import FrameResult
    from replay.topics import TopicSelection


def frame_output(result: FrameResult, *, object_frame: str) -> FrameOutput:
    """One :class:`FrameOutput` from a frame's result: its estimate and the frame's context (without the depth
    image: see :func:`with_depth`)."""
    return FrameOutput(
        estimate=result.estimate,
        index=result.index,
        log_time_ns=result.log_time_ns,
        stamp_ns=result.stamp_ns,
        frame_id=object_frame,
        wrench_force_N=result.contact_force_sensor_N,
        wrench_torque_Nm=result.contact_torque_sensor_Nm,
        wrench_frame_id=result.wrench_frame_id if result.contact_force_sensor_N is not None else "",
        note=result.note,
        cloud_m=result.cloud_m,
        T_world_object=result.T_world_object,
        T_world_camera=result.T_world_camera,
    )


def camera_matrix(frame: Frame) -> np.ndarray | None:
    """A :class:`~replay.records.Frame`'s intrinsics K (3, 3), None without a CameraInfo."""
    return None if frame.camera_info is None else np.asarray(frame.camera_info.K, dtype=np.float64).reshape(3, 3)


def with_depth(out: FrameOutput, depth: DepthImage, K: np.ndarray | None) -> FrameOutput:
    """``out`` with its frame's depth image (a :class:`~replay.records.DepthImage`) and intrinsics (3, 3) for
    Rerun: a 16UC1 image as recorded, any other as float32 metres."""
    raw = np.asarray(depth.pixels)
    if raw.dtype == np.uint16 and depth.depth_scale_m > 0:
        return replace(out, depth_raw=raw, depth_units_per_m=1.0 / float(depth.depth_scale_m), K=K,
                       camera_frame_id=depth.frame_id)
    return replace(out, depth_m=depth.depth_m, K=K, camera_frame_id=depth.frame_id)


@dataclass(frozen=True)
class WriteOptions:
    """What the writing pass needs of the replay's options (light to send to the writer process)."""

    rrd: Path | None
    mcap: Path | None
    time_source: Literal["header", "log"] = "header"
    max_frames: int | None = None
    depth_attached: bool = False
    """Every output carries its depth image (:func:`with_depth`): the Rerun sink takes it from there instead of
    re-reading the log."""

    @classmethod
    def of(cls, options: ReplayOptions, *, depth_attached: bool = False) -> WriteOptions:
        """From a ``ReplayOptions``."""
        return cls(options.rrd, options.mcap, options.time_source, options.max_frames, depth_attached)


def write_outputs(
    log: Path,
    results: Iterable[FrameOutput],
    *,
    selection: TopicSelection,
    options: WriteOptions | ReplayOptions,
    object_frame: str,
    deflection_scale_m: float | None,
) -> dict[str, str]:
    """Write the annotated log (``options.mcap``) and the Rerun recording (``options.rrd``) in one pass.

    ``results``: the frames' outputs (:func:`frame_output`) in frame order — a list, or a stream that yields
    each one as the estimator finishes it (the pipeline's concurrent writer); frames of the log without one are
    left out of the outputs. ``deflection_scale_m``: the deflection that gets the top colour (None: per frame).
    """
    from replay.align import first_frames
    from replay.sinks import McapAnnotator, RerunSink
    from replay.sources import open_log

    outputs: dict[str, str] = {}
    with contextlib.ExitStack() as stack:
        mcap = (
            stack.enter_context(McapAnnotator(log, options.mcap, deflection_scale_m=deflection_scale_m))
            if options.mcap is not None
            else None
        )
        rrd = (
            stack.enter_context(
                RerunSink(options.rrd, recording_id=f"virdo-est:{log.name}", deflection_scale_m=deflection_scale_m)
            )
            if options.rrd is not None
            else None
        )
        if rrd is None or getattr(options, "depth_attached", False):
            for r in results:
                if rrd is not None:
                    if r.K is None or (r.depth_raw is None and r.depth_m is None):
                        raise ReplayError(f"{log}: frame {r.index} came without its depth image")
                    rrd.write(r)
                if mcap is not None:
                    mcap.write(r)
        else:
            pending = iter(results)
            res = next(pending, None)
            with open_log(log) as source:
                frames, _stats = first_frames(source, selection, time_source=options.time_source,
                                              max_frames=options.max_frames)
                for frame in frames:
                    if res is None:
                        break
                    if frame.index < res.index:
                        continue
                    if frame.index > res.index or res.log_time_ns != frame.log_time_ns:
                        raise ReplayError(
                            f"{log}: frame {res.index} aligned differently on the second pass (log time "
                            f"{frame.log_time_ns} vs {res.log_time_ns}); is the log being written to?"
                        )
                    out = with_depth(res, frame.depth, camera_matrix(frame))
                    rrd.write(out)
                    if mcap is not None:
                        mcap.write(out)
                    res = next(pending, None)
            if res is not None:
                raise ReplayError(f"{log}: frame {res.index} was not found on the second pass")
    if options.mcap is not None:
        outputs["mcap"] = str(options.mcap)
    if options.rrd is not None:
        outputs["rrd"] = str(options.rrd)
    return outputs


_END = "end"
_ABORT = "abort"


class _Abort(Exception):  # noqa: N818 (a signal, not an error)
    """The pipeline failed or went away: the writer stops and its sinks remove their partial files."""


def writer_worker_main() -> int:
    """The writer process of :class:`ConcurrentWriter` (``python -m replay.writeout``).

    Reads from stdin one pickled ``(log, selection, options, object_frame, deflection_scale_m)`` header, then
    the frames' results, then ``"end"`` (or ``"abort"``; end of file counts as abort: the pipeline died);
    answers on stdout with one pickled ``("ok", outputs, busy_s, cpu_s)`` or ``("error", message, busy_s,
    cpu_s)`` (its wall time since the header and the CPU time of the whole process, imports included). The pipe
    is private to the two processes of one replay.
    """
    import pickle
    import sys
    import time

    inp, out = sys.stdin.buffer, sys.stdout.buffer
    t0 = time.perf_counter()

    def answer(*msg: Any) -> int:
        pickle.dump((*msg, time.perf_counter() - t0, time.process_time()), out)
        out.flush()
        return 0

    try:
        log, selection, options, object_frame, scale = pickle.load(inp)
    except (EOFError, pickle.UnpicklingError, ValueError) as exc:
        return answer("error", f"bad header from the pipeline: {exc}")

    ended = False  # the pipeline's "end"/"abort" has been read

    def stream() -> Iterator[FrameOutput]:
        nonlocal ended
        while True:
            try:
                item = pickle.load(inp)
            except EOFError:
                ended = True
                raise _Abort from None
            if isinstance(item, str):
                ended = True
                if item == _END:
                    return
                raise _Abort
            yield item

    try:
        outputs = write_outputs(log, stream(), selection=selection, options=options, object_frame=object_frame,
                                deflection_scale_m=scale)
    except _Abort:
        return 1
    except Exception as exc:  # reported to the pipeline, which raises it as a ReplayError
        msg = str(exc) if isinstance(exc, ReplayError) else f"{type(exc).__name__}: {exc}"
        answer("error", msg)
        with contextlib.suppress(EOFError, pickle.UnpicklingError):
            while not ended and not isinstance(pickle.load(inp), str):  # let the pipeline's feeder finish
                pass
        return 0
    return answer("ok", outputs)


def _widen_pipe(pipe: Any, size: int = 1 << 20) -> None:
    """Give a pipe a ``size``-byte buffer (Linux; the unprivileged limit is 1 MiB; elsewhere a no-op): a frame's
    output (~0.7 MB with its depth image) then passes in one write instead of ~11 of the default 64 KiB, each of
    which woke the writer and handed the GIL back and forth between the feeder thread and the estimator (300
    frames here: 6.5 against 7.4 s in three alternating pairs, but no clear difference in five later pairs on a
    noisier host)."""
    try:
        import fcntl
    except ImportError:
        return
    op = getattr(fcntl, "F_SETPIPE_SZ", None)
    if op is None or pipe is None:
        return
    with contextlib.suppress(OSError):
        fcntl.fcntl(pipe.fileno(), op, size)


class ConcurrentWriter:
    """:func:`write_outputs` in a second process, fed one result at a time as the estimator produces them.

    The writing pass (reading the log's input messages through, compressing, encoding for Rerun; re-reading the
    depth images too unless ``depth_attached``: each output then carries its own) then runs on the second core while
    the frames are estimated. A thread was tried first: it made the replay slower (22 against 29 frames/s here: the
    crop and the writer contend for the GIL). The process is a fresh interpreter (``python -m replay.writeout``) fed
    through a pipe by a feeder thread, so the caller's script is never re-imported (as ``multiprocessing``'s spawn
    would) and no torch or OpenMP state is forked. ``put`` blocks when ``max_pending`` results wait (bounded
    memory); ``finish`` waits for the outputs and raises the writer's error as a :class:`ReplayError`; ``abort``
    stops the writer, whose sinks then delete their partial files — also when the pipeline's process dies (the
    writer reads end of file and aborts).
    """

    def __init__(
        self,
        log: Path,
        *,
        selection: TopicSelection,
        options: ReplayOptions,
        object_frame: str,
        deflection_scale_m: float | None,
        max_pending: int = 32,
        depth_attached: bool = False,
    ) -> None:
        import os
        import pickle
        import queue
        import subprocess
        import sys
        import threading

        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")  # one core for the writer: the estimator has the other
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        root = str(Path(__file__).resolve().parents[1])  # this checkout first, as in the pipeline's process
        env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "replay.writeout"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )
        _widen_pipe(self._proc.stdin)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_pending)
        self._feed_error: BaseException | None = None
        self.busy_s = 0.0
        self.cpu_s = 0.0
        self._closed = False
        header = (log, selection, WriteOptions.of(options, depth_attached=depth_attached), object_frame,
                  deflection_scale_m)

        def feed() -> None:
            assert self._proc.stdin is not None
            try:
                pickle.dump(header, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                while True:
                    item = self._queue.get()
                    pickle.dump(item, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                    if isinstance(item, str):
                        self._proc.stdin.flush()
                        return
            except (BrokenPipeError, OSError) as exc:  # the writer died; finish() reports its answer or exit
                self._feed_error = exc
                while not isinstance(self._queue.get(), str):  # keep put() from blocking forever
                    pass

        self._feeder = threading.Thread(target=feed, name="virdo-est-writer-feed", daemon=True)
        self._feeder.start()

    def put(self, output: FrameOutput) -> None:
        """Queue one frame's output (:func:`frame_output`, in frame order; the writer process then needs no
        torch or estimator import to unpickle it)."""
        if self._closed:
            raise ReplayError("ConcurrentWriter.put after finish/abort")
        self._queue.put(output)

    def finish(self) -> dict[str, str]:
        """Wait for the writer; the written outputs (or its error, raised as a :class:`ReplayError`)."""
        import pickle

        self._closed = True
        self._queue.put(_END)
        self._feeder.join()
        assert self._proc.stdout is not None
        try:
            kind, payload, busy, cpu = pickle.load(self._proc.stdout)
        except (EOFError, pickle.UnpicklingError):
            code = self._proc.wait()
            raise ReplayError(f"the writer process stopped without an answer (exit code {code})") from None
        self._proc.wait()
        self.busy_s = float(busy)
        self.cpu_s = float(cpu)
        if kind != "ok":
            raise ReplayError(f"writing the outputs failed: {payload}")
        return dict(payload)

    def abort(self) -> None:
        """Stop the writer and wait for it to remove its partial files."""
        import subprocess

        if self._closed:
            return
        self._closed = True
        self._queue.put(_ABORT)
        self._feeder.join(timeout=30)
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


if __name__ == "__main__":
    raise SystemExit(writer_worker_main())
