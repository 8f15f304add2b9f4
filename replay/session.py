"""One replay as a session: set up once, then each frame's result handed to the consumers that keep what they need.

:class:`ReplaySession` does what :func:`replay.pipeline.replay_log` promises, in three steps:

1. set-up (:meth:`ReplaySession.__init__`): the outputs checked, the truth sidecar found, the topics, the model
   and the object, the crop (the default box around the nominal shape, the gripper's fixture region excluded);
2. the estimating pass (:meth:`ReplaySession.run`): the tare (``--tare auto``), the preprocessor and the
   estimator, the writer (a second process, or in this one at the end), a prefetching reader, then each frame
   cropped and estimated (:func:`process_frame`); with ``smooth="rts"`` the forward frames' context is kept and the
   smoothed estimates replace theirs after the pass;
3. every kept frame's final result goes to each :class:`FrameConsumer` in turn (:meth:`FrameConsumer.take`):
   the ``on_frame`` callback, the writer (:class:`StreamingWriter` / :class:`DeferredWriter`), the accuracy
   accumulator (only with a truth sidecar: :class:`AccuracyAccumulator`) and the report's
   (:class:`ReportAccumulator`), each keeping what it needs and no more (the writer process keeps nothing; the
   accuracy the shapes; the report the scalars), so memory stays bounded on long logs without the session
   deciding for them.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from calibration import CalibrationError, CalibrationFile, CropBox, CropSection, FTCalibration
from calibration.session import OBJECT_FRAME, PreprocessConfig, SessionPreprocessor, reaction_force_in_object
from replay import writeout
from replay.accuracy import accuracy_against_truth
from replay.align import Prefetch, first_frames
from replay.errors import ReplayError
from replay.options import ReplayOptions
from replay.records import Frame
from replay.report import filled_counts, flag_counts, write_png_report
from replay.results import FrameResult, ReplayReport, StageTimes
from replay.tare import auto_tare_rest
from virdo_est.files import atomic_write
from virdo_est.records import without_shape

if TYPE_CHECKING:
    from replay.sinks import FrameOutput
    from replay.sources.base import LogSource
    from replay.topics import TopicSelection
    from virdo_est.estimator import Estimator
    from virdo_est.model import VirdoModel

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

__all__ = [
    "AccuracyAccumulator",
    "CallbackConsumer",
    "DeferredWriter",
    "FrameConsumer",
    "ReplaySession",
    "ReportAccumulator",
    "StreamingWriter",
    "default_crop_box",
    "default_exclusions",
    "deflection_scale_for",
    "process_frame",
]


# ---------------------------------------------------------------------------------------------------------
# set-up
# ---------------------------------------------------------------------------------------------------------
def resolve_object(model: VirdoModel, options: ReplayOptions, calib: CalibrationFile | None, truth: Path | None) -> str:
    names = [o.name for o in model.objects]
    if options.object_name is not None:
        if options.object_name not in names:
            raise ReplayError(
                f"--object {options.object_name!r}: the model knows {', '.join(names)}"
            )
        return options.object_name
    if calib is not None and calib.object is not None and calib.object.name:
        if calib.object.name not in names:
            raise ReplayError(
                f"{options.calib}: [object] name {calib.object.name!r} is not in the model ({', '.join(names)})"
            )
        return calib.object.name
    if truth is not None:
        with np.load(truth, allow_pickle=False) as z:
            if "object" in z.files and str(z["object"]) in names:
                return str(z["object"])
    if len(names) == 1:
        return names[0]
    raise ReplayError(f"the model holds several objects ({', '.join(names)}): choose one with --object")


def deflection_scale_for(options: ReplayOptions, nominal_m: F64) -> float:
    """The deflection (m) shown in the outputs' top colour: ``options.deflection_scale_m``, else 5 % of the
    tool's length (its nominal shape's largest extent)."""
    return options.deflection_scale_m or 0.05 * float(np.ptp(nominal_m, axis=0).max())


def default_crop_box(nominal_m: F64, *, frame: str, margin_m: float) -> CropBox:
    """The crop box around a nominal shape (V, 3), metres, object frame: its bounding box plus ``margin_m``,
    and across the blade (y, z) room for a deflection of up to 18 % of the tool's length."""
    lo, hi = nominal_m.min(axis=0), nominal_m.max(axis=0)
    length = float(np.max(hi - lo))
    pad = np.array([margin_m, margin_m + 0.18 * length, margin_m + 0.18 * length])
    return CropBox.from_bounds(lo - pad, hi + pad, frame=frame)


def default_exclusions(
    info: Any, *, frame: str, margin_m: float = 0.01, reach_m: float = 0.05
) -> tuple[tuple[CropBox, ...], str]:
    """The region that holds the gripper, not the tool, in the object frame, and a line saying where it came
    from: the fixture box of the model file (``ObjectInfo.fixture_box_m``: the spec's ``[fixture]`` or the
    built-in recipe's; for older model files of a built-in tool, the recipe's), as a slab across the whole
    cross-section over the fixture's stretch of the handle, extended by ``margin_m`` towards the tip and by
    ``margin_m + reach_m`` past the handle's end (the fingers and the flange). None when the model records no
    fixture box (give ``[[crop.exclude]]`` boxes in the calibration file)."""
    box = getattr(info, "fixture_box_m", None)
    source = "the model file's fixture box"
    if box is None:
        from virdo_est.dataset.tools import BUILTIN_TOOLS

        recipe = BUILTIN_TOOLS.get(getattr(info, "name", ""))
        if recipe is None:
            return (), "none (the model file records no fixture box; add [[crop.exclude]] boxes)"
        box = [*recipe.fixture.lo, *recipe.fixture.hi]
        source = "the built-in recipe's fixture box"
    box = np.asarray(box, dtype=np.float64)
    big = 10.0  # m: across the whole crop box
    lo = np.array([box[0] - margin_m - reach_m, -big, -big])
    hi = np.array([box[3] + margin_m, big, big])
    return ((CropBox.from_bounds(lo, hi, frame=frame),),
            f"gripper excluded: x in [{lo[0]:.3f}, {hi[0]:.3f}] m of frame {frame!r} ({source})")


def check_outputs(log: Path, opts: ReplayOptions) -> None:
    """Refuse, before any work, an output whose folder does not exist or that would replace the input log."""
    for flag, path in (("--rrd", opts.rrd), ("--mcap", opts.mcap), ("--json", opts.json_report),
                       ("--png", opts.png_report)):
        if path is None:
            continue
        p = Path(path)
        if not p.parent.is_dir():
            raise ReplayError(f"{flag} {p}: the output directory {p.parent} does not exist")
        if p.exists() and (p.resolve() == log.resolve() or log.resolve() in p.resolve().parents):
            raise ReplayError(f"{flag} {p}: the output would overwrite the input log {log}")


def in_window(log_time_ns: int, opts: ReplayOptions, *, margins: bool = False) -> bool:
    """Whether a frame is in ``opts``' time window (``margins``: its warm-up and overlap included)."""
    lo, hi = opts.start_ns, opts.end_ns
    if margins:
        lo = None if lo is None else lo - opts.warmup_ns
        hi = None if hi is None else hi + opts.overlap_ns
    return (lo is None or log_time_ns >= lo) and (hi is None or log_time_ns < hi)


def options_dict(opts: ReplayOptions) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in asdict(replace(opts, on_frame=None)).items():
        out[k] = str(v) if isinstance(v, Path) else v
    return out


# ---------------------------------------------------------------------------------------------------------
# one frame
# ---------------------------------------------------------------------------------------------------------
def process_frame(frame: Frame, pre: SessionPreprocessor, estimator: Estimator, flags: dict[str, int],
                   times: StageTimes, *, poses: bool = True) -> FrameResult:
    """Crop the object cloud and compensate the wrench of one frame, then estimate its shape (``poses``: look up
    the object's and the camera's world poses too, which only the Rerun recording shows)."""

    def flag(key: str) -> None:
        flags[key] = flags.get(key, 0) + 1

    t0 = time.perf_counter()
    pre.add_transforms(frame.transforms)
    note = ""
    cloud = np.zeros((0, 3), dtype=np.float32)
    if frame.camera_info is None:
        raise ReplayError(
            f"frame {frame.index}: no CameraInfo received before the depth image at log time {frame.log_time_ns}"
        )
    try:
        oc = pre.object_cloud(frame.depth, frame.camera_info, stamp_ns=frame.stamp_ns)
        if oc.empty:
            note = f"empty crop: {oc.reason}"
            flag("empty_crop")
        cloud = np.asarray(oc.points_m, dtype=np.float32)
    except CalibrationError as exc:  # TF not connected / not yet buffered at this stamp
        note = f"no object cloud: {exc}"
        flag("no_tf")
    T_world_object, T_world_camera = _world_poses(pre, frame) if poses else (None, None)
    t1 = time.perf_counter()
    times.crop += t1 - t0

    force_N: F64 | None = None
    f_c: F64 | None = None
    t_c: F64 | None = None
    w_frame = ""
    if frame.wrench is None:
        flag("no_wrench")
    else:
        try:
            cw = pre.contact_wrench(frame.wrench, stamp_ns=frame.stamp_ns)
            f_c, t_c = np.asarray(cw.force_N, dtype=np.float64), np.asarray(cw.torque_Nm, dtype=np.float64)
            w_frame = cw.frame
            T_obj_sensor = pre.tf.lookup(pre.config.object_frame, cw.frame, frame.stamp_ns)
            force_N = reaction_force_in_object(f_c, T_obj_sensor)
        except CalibrationError as exc:
            note = note or f"wrench unusable: {exc}"
            flag("wrench_unusable")
    t2 = time.perf_counter()
    times.crop += t2 - t1

    est = estimator.step(cloud, force_N, frame.stamp_ns)
    step_s = time.perf_counter() - t2
    solve_s = min(step_s, est.solve_time_s)
    times.solve += solve_s
    times.mesh += step_s - solve_s  # the estimator's shape: the nominal mesh mapped through the deformation
    return FrameResult(
        index=frame.index,
        log_time_ns=frame.log_time_ns,
        stamp_ns=frame.stamp_ns,
        cloud_m=cloud,
        force_N=force_N,
        contact_force_sensor_N=f_c,
        contact_torque_sensor_Nm=t_c,
        estimate=est,
        note=note,
        wrench_frame_id=w_frame,
        T_world_object=T_world_object,
        T_world_camera=T_world_camera,
    )


def _world_poses(pre: SessionPreprocessor, frame: Frame) -> tuple[F64 | None, F64 | None]:
    """The object's and the camera's poses (4, 4) in the object's TF root at the frame's stamp (for Rerun)."""
    tf = pre.tf
    obj = pre.config.object_frame
    try:
        root = tf.root_of(obj)
    except CalibrationError:
        return None, None
    out: list[F64 | None] = []
    for child in (obj, str(getattr(frame.depth, "frame_id", "") or "").strip("/")):
        try:
            out.append(tf.lookup(root, child, frame.stamp_ns).matrix if child else None)
        except CalibrationError:
            out.append(None)
    return out[0], out[1]


# ---------------------------------------------------------------------------------------------------------
# the consumers of the frames' results
# ---------------------------------------------------------------------------------------------------------
class FrameConsumer(Protocol):
    """Something that takes each kept frame's final result, in frame order (with ``smooth="rts"``: the smoothed
    result, after the estimating pass)."""

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        """One frame's result; ``frame``: its aligned input (the depth image) when the result comes during the
        estimating pass, None when it comes later (smoothed)."""
        ...


class CallbackConsumer:
    """``ReplayOptions.on_frame``: called with each kept frame's :class:`~replay.sinks.FrameOutput` (no depth
    image): how a time slice of :mod:`replay.batch` hands its estimates back."""

    def __init__(self, on_frame: Callable[[FrameOutput], None], *, object_frame: str) -> None:
        self._on_frame = on_frame
        self._object_frame = object_frame

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        self._on_frame(writeout.frame_output(result, object_frame=self._object_frame))


class StreamingWriter:
    """The outputs written by the writer process (:class:`~replay.writeout.ConcurrentWriter`) as the frames come:
    each output carries its depth image when it comes with its frame (the writer then need not read the depth
    stream again); the smoothed ones come after the pass, when the images are gone, and the writer re-reads them
    (``depth_attached=False``). Keeps nothing. ``wait_s``: the time the estimator waited for it."""

    def __init__(self, writer: writeout.ConcurrentWriter, *, object_frame: str) -> None:
        self.writer = writer
        self._object_frame = object_frame
        self.wait_s = 0.0

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        t0 = time.perf_counter()
        out = writeout.frame_output(result, object_frame=self._object_frame)
        if frame is not None:
            out = writeout.with_depth(out, frame.depth, writeout.camera_matrix(frame))
        self.writer.put(out)
        self.wait_s += time.perf_counter() - t0  # only the time the estimator waits for it

    def finish(self) -> dict[str, str]:
        return self.writer.finish()

    def abort(self) -> None:
        self.writer.abort()


class DeferredWriter:
    """The outputs written in this process after the estimation (``concurrent_write=False``): keeps each frame's
    output (shape and cloud, no depth image: :func:`~replay.writeout.write_outputs` re-reads the log)."""

    def __init__(self, log: Path, *, selection: TopicSelection, options: ReplayOptions, object_frame: str,
                 deflection_scale_m: float) -> None:
        self._log, self._selection, self._options = log, selection, options
        self._object_frame, self._scale = object_frame, deflection_scale_m
        self._outputs: list[FrameOutput] = []
        self.wait_s = 0.0

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        self._outputs.append(writeout.frame_output(result, object_frame=self._object_frame))

    def finish(self) -> dict[str, str]:
        outputs = writeout.write_outputs(self._log, self._outputs, selection=self._selection, options=self._options,
                                         object_frame=self._object_frame, deflection_scale_m=self._scale)
        self._outputs = []
        return outputs

    def abort(self) -> None:
        self._outputs = []


class AccuracyAccumulator:
    """The comparison with the truth sidecar (:func:`~replay.accuracy.accuracy_against_truth`): keeps each frame's
    times and estimate with its shape (not its cloud) until :meth:`finish` compares them all (the frames are
    matched to the truth's as a whole)."""

    def __init__(self, truth: Path, *, scale_m: float) -> None:
        self.truth = truth
        self._scale_m = scale_m
        self._results: list[FrameResult] = []

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        self._results.append(replace(result, cloud_m=np.zeros((0, 3), dtype=np.float32)))

    def finish(self) -> dict[str, float]:
        return accuracy_against_truth(self._results, self.truth, scale_m=self._scale_m)


class ReportAccumulator:
    """What the report and the PNG need of each kept frame: its times and its estimate's scalars (the estimate
    without its shape arrays, the result without its cloud)."""

    def __init__(self) -> None:
        self.results: list[FrameResult] = []

    def take(self, result: FrameResult, frame: Frame | None) -> None:
        self.results.append(replace(result, estimate=without_shape(result.estimate),
                                    cloud_m=np.zeros((0, 3), dtype=np.float32)))

    @property
    def frames(self) -> int:
        return len(self.results)

    @property
    def flagged(self) -> int:
        return sum(1 for r in self.results if r.estimate.flagged)

    @property
    def duration_s(self) -> float:
        """The recording's duration over the kept frames, one frame period past the last frame."""
        res = self.results
        if len(res) < 2:
            return 0.0
        duration = (res[-1].log_time_ns - res[0].log_time_ns) / 1e9
        return duration + duration / (len(res) - 1)

    def flag_counts(self) -> dict[str, int]:
        return flag_counts(self.results)

    def filled_counts(self) -> dict[str, int]:
        return filled_counts(self.results)

    def write_png(self, path: Path, *, truth_path: Path | None, title: str) -> None:
        write_png_report(self.results, path, truth_path=truth_path, title=title)


# ---------------------------------------------------------------------------------------------------------
# the session
# ---------------------------------------------------------------------------------------------------------
def _progress(total: int | None, enabled: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="frame", leave=False, dynamic_ncols=True)


def _depth_count(source: LogSource, topic: str) -> int | None:
    try:
        return int(source.topic(topic).count)
    except Exception:  # a count is only for the progress bar
        return None


class ReplaySession:
    """One replay of one log (:func:`replay.pipeline.replay_log` is ``ReplaySession(log, options).run()``).

    The constructor does the set-up that needs no pass over the frames and names a bad input before any work (in
    this order: the log, the outputs, the truth sidecar, the log's topics, the calibration file, the model and the
    object); :meth:`run` estimates every frame, feeds the consumers and returns the
    :class:`~replay.results.ReplayReport`.
    """

    def __init__(self, log: Path, options: ReplayOptions) -> None:
        from replay.simulate import find_truth
        from replay.sources import open_log
        from replay.topics import select_topics
        from virdo_est.model.io import load_model

        self.log, self.options = log, options
        opts = options
        if not log.exists():
            raise ReplayError(f"{log}: no such log file or folder")
        check_outputs(log, opts)
        self.wall0 = time.perf_counter()
        self.times = StageTimes()
        truth = opts.truth
        if truth is None and opts.use_truth:
            truth = find_truth(log)
        if truth is not None and not Path(truth).exists():
            raise ReplayError(f"--truth {truth}: no such file")
        self.truth: Path | None = None if truth is None else Path(truth)
        # the log first: a file that is not a usable log is named before any question about the model
        with open_log(log) as source:
            select_topics(source, opts.topics, require_wrench=False, warn=False)
        self.calib = CalibrationFile.load(opts.calib) if opts.calib is not None else None
        self.model: VirdoModel = load_model(opts.model)
        self.object_name = resolve_object(self.model, opts, self.calib, truth)
        self.info = self.model.objects[self.model.object_index(self.object_name)]
        info = self.info
        self.nominal_m: F64 = np.asarray(info.mesh_vertices, dtype=np.float64) * float(info.scale_m) + np.asarray(
            info.center_m, dtype=np.float64
        )
        self.object_frame = opts.object_frame or (
            OBJECT_FRAME if self.calib is not None and self.calib.object is not None else "tool"
        )
        self.deflection_scale_m = deflection_scale_for(opts, self.nominal_m)
        self.calib_file, self.pre_config, self.exclusion_note = self._crop()

    def _crop(self) -> tuple[CalibrationFile, PreprocessConfig, str]:
        """The calibration with a crop box (the default one around the nominal shape where it gives none), the
        preprocessing config (the gripper's fixture region excluded) and a line saying what was excluded."""
        opts, frame = self.options, self.object_frame
        calib_file = self.calib or CalibrationFile()
        if calib_file.crop is None:
            calib_file = calib_file.with_section(
                crop=CropSection(box=default_crop_box(self.nominal_m, frame=frame, margin_m=opts.crop_margin_m))
            )
        fixture_boxes: tuple[CropBox, ...] = ()
        if not opts.exclude_fixture:
            note = "off (--no-fixture-exclusion)"
        elif calib_file.crop is not None and not calib_file.crop.exclude_fixture:
            note = "off ([crop] exclude_fixture = false)"
        else:
            fixture_boxes, note = default_exclusions(self.info, frame=frame)
        return calib_file, PreprocessConfig(object_frame=frame, exclude_object=fixture_boxes), note

    def _tare(self, source: LogSource, selection: TopicSelection) -> tuple[FTCalibration, str, dict[str, Any] | None]:
        """The F/T compensation: the calibration file's ``[ft]``, the bias of the first rest stretch (``--tare
        auto``) or none; a line saying which, and the rest stretch's figures for the report."""
        ft = self.calib.ft if self.calib is not None else None
        if ft is not None:
            return ft, "calibration file [ft]", None
        if self.options.tare == "auto" and selection.wrench is not None:
            try:
                ft, rest, rest_origin = auto_tare_rest(source, selection.wrench)
            except CalibrationError as exc:
                raise ReplayError(
                    f"{self.log}: --tare auto found no unloaded rest stretch in {selection.wrench} ({exc}); "
                    "give an F/T calibration with --calib or use --tare off"
                ) from exc
            tare_rest = {**rest.to_dict(rest_origin), "bias_force_N": ft.bias_force_N.tolist(),
                         "bias_torque_Nm": ft.bias_torque_Nm.tolist()}
            note = (
                f"auto: mean of {selection.wrench} at rest over {rest.describe(rest_origin)} of the stream; "
                f"bias {np.round(ft.bias_force_N, 3).tolist()} N"
            )
            return ft, note, tare_rest
        return FTCalibration(bias_force_N=np.zeros(3), bias_torque_Nm=np.zeros(3)), "none (raw wrench)", None

    def _writer(self, selection: TopicSelection) -> StreamingWriter | DeferredWriter | None:
        """The consumer that writes the outputs: a second process while the frames are estimated, or this one at
        the end (``concurrent_write=False``); None without an .rrd or .mcap output."""
        opts = self.options
        if opts.rrd is None and opts.mcap is None:
            return None
        if not opts.concurrent_write:
            return DeferredWriter(self.log, selection=selection, options=opts, object_frame=self.object_frame,
                                  deflection_scale_m=self.deflection_scale_m)
        # streamed outputs carry their depth image; smoothed ones come when the images are gone: re-read
        writer = writeout.ConcurrentWriter(self.log, selection=selection, options=opts,
                                           object_frame=self.object_frame, deflection_scale_m=self.deflection_scale_m,
                                           depth_attached=opts.smooth == "none")
        return StreamingWriter(writer, object_frame=self.object_frame)

    def run(self) -> ReplayReport:
        """Estimate every frame, hand each kept one to the consumers, write the report."""
        from replay.sources import open_log
        from replay.topics import select_topics
        from virdo_est.estimator import Estimator, EstimatorConfig
        from virdo_est.model.virdo import model_notes

        opts, log, times = self.options, self.log, self.times
        report = ReportAccumulator()
        accuracy = (None if self.truth is None
                    else AccuracyAccumulator(self.truth, scale_m=float(self.info.scale_m)))
        flags: dict[str, int] = {}
        with open_log(log) as source:
            selection = select_topics(source, opts.topics, require_wrench=False)
            ft, tare_note, tare_rest = self._tare(source, selection)
            pre = SessionPreprocessor(calibration=self.calib_file, ft=ft, config=self.pre_config)
            # bounded memory on long logs: the estimator's history keeps no shape arrays (smoothing recomputes them)
            estimator = Estimator(self.model, object=self.object_name, config=EstimatorConfig(keep_shapes=False))
            writer = self._writer(selection)
            consumers: list[FrameConsumer] = [
                *([CallbackConsumer(opts.on_frame, object_frame=self.object_frame)] if opts.on_frame else []),
                *([writer] if writer is not None else []),
                *([accuracy] if accuracy is not None else []),
                report,
            ]
            try:
                align_stats, forward = self._estimate(
                    source, selection, pre=pre, estimator=estimator, consumers=consumers, flags=flags,
                    prefetch=not isinstance(writer, StreamingWriter),
                )
                if opts.smooth == "rts":
                    t0 = time.perf_counter()
                    waited = writer.wait_s if writer is not None else 0.0
                    for r, est in zip(forward, estimator.iter_smoothed(), strict=True):
                        if in_window(r.log_time_ns, opts):  # not a warm-up or overlap frame
                            self._feed(consumers, replace(r, estimate=est), None)
                    del forward
                    waited = (writer.wait_s if writer is not None else 0.0) - waited
                    times.smooth += time.perf_counter() - t0 - waited
                if report.frames == 0:
                    raise ReplayError(f"{log}: no depth frame in the time window [{opts.start_ns}, {opts.end_ns})")
            except BaseException:
                if writer is not None:
                    writer.abort()
                raise

        outputs: dict[str, str] = {}
        writer_stages: dict[str, float] = {}
        t0 = time.perf_counter()
        if writer is not None:
            times.write += writer.wait_s
            outputs.update(writer.finish())
            if isinstance(writer, StreamingWriter):
                writer_stages = {"writer_process": writer.writer.busy_s, "writer_process_cpu": writer.writer.cpu_s}
        times.write += time.perf_counter() - t0

        # the comparison with the truth is evaluation, not replay: timed apart (``evaluation_s``), outside wall_s
        t_eval = time.perf_counter()
        acc = None
        if accuracy is not None:
            acc = accuracy.finish()
            outputs["truth"] = str(accuracy.truth)
        evaluation_s = time.perf_counter() - t_eval
        if opts.png_report is not None:
            t0 = time.perf_counter()
            report.write_png(opts.png_report, truth_path=self.truth, title=f"{log.name}: {self.object_name}")
            outputs["png"] = str(opts.png_report)
            times.write += time.perf_counter() - t0

        wall = time.perf_counter() - self.wall0 - evaluation_s
        frames, flagged, duration = report.frames, report.flagged, report.duration_s
        result = ReplayReport(
            log=str(log),
            frames=frames,
            frames_estimated=frames - flagged,
            frames_flagged=flagged,
            wall_s=wall,
            fps=frames / wall if wall > 0 else math.inf,
            realtime_factor=duration / wall if wall > 0 else math.inf,
            duration_s=duration,
            stage_s={**asdict(times), **writer_stages},
            align=align_stats,
            object=self.object_name,
            object_frame=self.object_frame,
            model=str(opts.model),
            smooth=opts.smooth,
            tare=tare_note,
            crop_exclusion=self.exclusion_note,
            model_notes=model_notes(self.model),
            topics=selection.as_dict(),
            flags=report.flag_counts(),
            accuracy=acc,
            outputs=outputs,
            options=options_dict(opts),
            evaluation_s=evaluation_s,
            tare_rest=tare_rest,
            input_notes={**flags, **({'notes': len(pre.notes)} if pre.notes else {})},
            shape_filled=report.filled_counts(),
        )
        if opts.json_report is not None:
            atomic_write(opts.json_report, json.dumps(result.to_dict(), indent=2, default=str) + "\n")
            outputs["json"] = str(opts.json_report)
        return result

    def _feed(self, consumers: list[FrameConsumer], result: FrameResult, frame: Frame | None) -> None:
        for consumer in consumers:
            consumer.take(result, frame)

    def _estimate(self, source: LogSource, selection: TopicSelection, *, pre: SessionPreprocessor, estimator: Estimator,
                  consumers: list[FrameConsumer], flags: dict[str, int],
                  prefetch: bool) -> tuple[dict[str, int], list[FrameResult]]:
        """The estimating pass: every frame in the window (its warm-up and overlap included) cropped and estimated;
        the kept ones handed to the consumers at once (without smoothing), or, with ``smooth="rts"``, every frame's
        result without its shape kept for the smoothed estimates. Returns the aligner's counts and those results."""
        opts, times = self.options, self.times
        smoothing = opts.smooth == "rts"
        forward: list[FrameResult] = []
        estimated = 0
        bar = _progress(_depth_count(source, selection.depth), opts.progress, "estimating")
        reader: Prefetch[Frame] | None = None
        try:
            t_read = time.perf_counter()
            times.start = t_read - self.wall0
            frames_iter, stats = first_frames(source, selection, time_source=opts.time_source,
                                              max_frames=opts.max_frames,
                                              wrench_window_ns=round(opts.wrench_window_s * 1e9))
            if prefetch:  # a core is free: a thread reads and decodes the next frames meanwhile (beside the
                # writer process it only competed for the cores, no faster); closed below, before the log
                frames_iter = reader = Prefetch(frames_iter, depth=4)
            while True:
                try:
                    frame = next(frames_iter)
                except StopIteration:
                    break
                t_got = time.perf_counter()
                times.read += t_got - t_read
                if not in_window(frame.log_time_ns, opts, margins=True):  # before the warm-up, or past the end
                    # (frames come in stamp order: one whose log time is late may still follow for a second)
                    if opts.end_ns is not None and frame.log_time_ns >= opts.end_ns + opts.overlap_ns + 10**9:
                        break
                    pre.add_transforms(frame.transforms)
                    t_read = time.perf_counter()
                    continue
                result = process_frame(frame, pre, estimator, flags, times, poses=opts.rrd is not None)
                estimated += 1
                if smoothing:  # what the smoothed result needs of the frame: everything but the forward shape
                    forward.append(replace(result, estimate=without_shape(result.estimate)))
                elif in_window(frame.log_time_ns, opts):
                    self._feed(consumers, result, frame)
                bar.update(1)
                t_read = time.perf_counter()
            if estimated == 0:
                where = "" if opts.start_ns is None and opts.end_ns is None else " in the time window"
                raise ReplayError(f"{self.log}: no depth frame could be aligned{where} (topic {selection.depth})")
            return dict(stats.as_dict()), forward
        finally:
            if reader is not None:
                reader.close()
            bar.close()
