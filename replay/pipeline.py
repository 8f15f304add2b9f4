# ruff: noqa: N815  (unit suffixes such as _N, _m are part of the documented field names)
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
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from calibration import (
    CalibrationError,
    CalibrationFile,
    CropBox,
    CropSection,
    FTCalibration,
)
from calibration.rest import RestConfig, RestStretch, find_rest, tare_at_rest
from calibration.session import OBJECT_FRAME, PreprocessConfig, SessionPreprocessor, reaction_force_in_object
from replay.align import Prefetch, first_frames
from replay.errors import ReplayError
from replay.records import Frame
from replay.topics import TopicOverrides
from virdo_est.files import atomic_write, atomic_write_figure

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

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
    on_frame: Callable[[Any], None] | None = None
    """Called with each kept frame's output (:func:`replay.writeout.frame_output`, no depth image; smoothed with
    ``smooth="rts"``) in frame order: how a time slice hands its estimates back."""
    crop_margin_m: float = 0.03
    """Margin around the nominal shape's bounding box of the default crop box (m); the deflection of the tool
    must stay inside it."""
    progress: bool = True
    """Show a progress bar on stderr."""
    deflection_scale_m: float | None = None
    """The deflection (m) shown in the outputs' top colour; None: 5 % of the tool's length."""
    concurrent_write: bool = True
    """Write the outputs in a second process while the frames are estimated (with ``--smooth rts``, while the
    smoothed shapes are recomputed); False: in this process, after the estimation."""
    threads: int | None = 1
    """torch threads during the replay (restored after); None: leave torch's setting. The per-frame problems are
    small (a few hundred points): one thread was fastest here (18.7 frames/s against 17.0 with two, and 11.5 with
    two and OpenMP's active waiting)."""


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


TARE_REST = (
    RestConfig(),
    # short sessions: 60 ms still averages 30+ samples of a 500 Hz-1 kHz sensor
    RestConfig(min_duration_ns=60_000_000, block_ns=20_000_000),
)
"""Rest detectors tried in turn by ``--tare auto`` (:mod:`calibration.rest`: no trend and no level change
against the stream's own noise; the default first, then, for a wrench stream shorter than
:data:`TARE_SHORT_NS`, a short-session one)."""
TARE_SHORT_NS = 2_000_000_000
"""Wrench streams shorter than this may rest for only 60 ms (a test session of 20 frames); longer ones need the
default 0.5 s (60 ms of a vigorously shaken tool can look as still as rest)."""


def _tare_rest(stamps: NDArray[np.int64], forces: F64, torques: F64, *,
               frame: str) -> tuple[FTCalibration, RestStretch]:
    """The bias of the first rest stretch and the stretch, with the detectors of :data:`TARE_REST` in turn."""
    last: CalibrationError | None = None
    short = len(stamps) > 0 and int(stamps[-1]) - int(stamps[0]) < TARE_SHORT_NS
    for cfg in TARE_REST if short else TARE_REST[:1]:
        try:
            return tare_at_rest(stamps, forces, torques, frame=frame, config=cfg)
        except CalibrationError as exc:
            last = exc
    assert last is not None
    raise last


def _tare(stamps: NDArray[np.int64], forces: F64, torques: F64, *, frame: str) -> FTCalibration:
    """The bias of the first rest stretch (:func:`_tare_rest` without the stretch)."""
    return _tare_rest(stamps, forces, torques, frame=frame)[0]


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
    estimate: Any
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

    @property
    def realtime_factor_after_start(self) -> float:
        """Recording duration ÷ the wall time after the start-up (``stage_s["start"]``): the rate a long recording
        approaches, where the fixed start-up no longer counts."""
        steady = self.wall_s - float(self.stage_s.get("start", 0.0))
        return self.duration_s / steady if steady > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (with ``realtime_factor_after_start``)."""
        return {**asdict(self), "realtime_factor_after_start": self.realtime_factor_after_start}


# ---------------------------------------------------------------------------------------------------------
# set-up
# ---------------------------------------------------------------------------------------------------------
def _resolve_object(model: Any, options: ReplayOptions, calib: CalibrationFile | None, truth: Path | None) -> str:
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


TARE_READ_NS = (3_000_000_000, 30_000_000_000)
"""``--tare auto`` reads the wrench stream's first 3 s, and its first 30 s only when those hold no settled
static stretch (reading a wrench topic decompresses the log's chunks, depth images and all)."""


def auto_tare(source: Any, topic: str) -> FTCalibration:
    """The bias of the first rest stretch of ``topic`` within the log's first 30 s (``--tare auto``)."""
    return auto_tare_rest(source, topic)[0]


def auto_tare_rest(source: Any, topic: str) -> tuple[FTCalibration, RestStretch, int]:
    """:func:`auto_tare` with the rest stretch it used and the stamp (ns) of the stream's first sample.

    The same answer as reading all 30 s, sooner: a rest stretch that the default detector ends on a change (a
    trend, a level or noise change) more than a block before the end of a shorter read is found the same way in
    the longer one (every decision of the detector depends only on the samples up to the block it tests);
    otherwise the read grows."""
    first = TARE_REST[0]
    short, full = TARE_READ_NS
    stamps, forces, torques, frame = _wrench_samples(source, topic, short)
    rest = find_rest(stamps, forces, torques, config=first)
    if rest is not None and rest.ended_by == "change" and rest.stop_ns + 2 * first.block_ns < int(stamps[-1]):
        cal = FTCalibration(bias_force_N=rest.mean_force_N, bias_torque_Nm=rest.mean_torque_Nm, frame=frame,
                            n_segments=1)
        return cal, rest, int(stamps[0])
    stamps, forces, torques, frame = _wrench_samples(source, topic, full)
    cal, rest = _tare_rest(stamps, forces, torques, frame=frame)
    return cal, rest, int(stamps[0])


def _wrench_samples(source: Any, topic: str, limit_ns: int) -> tuple[NDArray[np.int64], F64, F64, str]:
    """The first ``limit_ns`` of the wrench stream (for the tare): stamps, forces, torques, frame id."""
    stamps: list[int] = []
    forces: list[F64] = []
    torques: list[F64] = []
    frame = ""
    start: int | None = None
    for rec in source.messages([topic]):
        if not hasattr(rec, "force"):
            continue
        start = rec.log_time_ns if start is None else start
        if rec.log_time_ns - start > limit_ns:
            break
        stamps.append(rec.header_stamp_ns)
        forces.append(rec.force)
        torques.append(rec.torque)
        frame = rec.frame_id or frame
    if not stamps:
        raise ReplayError(f"{source.path}: topic {topic} holds no wrench sample")
    order = np.argsort(np.asarray(stamps), kind="stable")
    return (
        np.asarray(stamps, dtype=np.int64)[order],
        np.asarray(forces)[order],
        np.asarray(torques)[order],
        frame,
    )


def _check_outputs(log: Path, opts: ReplayOptions) -> None:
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


def flag_counts(results: list[FrameResult]) -> dict[str, int]:
    """Flagged frames by reason (their estimate's status value, e.g. ``out_of_envelope``), largest count first:
    the counts add up to the number of flagged frames."""
    counts: dict[str, int] = {}
    for r in results:
        if bool(getattr(r.estimate, "flagged", False)):
            status = getattr(r.estimate, "status", None)
            key = str(getattr(status, "value", status or "flagged"))
            counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def _process_frame(frame: Frame, pre: SessionPreprocessor, estimator: Any, flags: dict[str, int],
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
    solve_s = min(step_s, float(getattr(est, "solve_time_s", step_s)))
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


def _slimmed(result: FrameResult, *, shape: bool, cloud: bool) -> FrameResult:
    """``result`` without its estimate's vertex arrays (``shape=False``) and without its cloud (``cloud=False``):
    what the pipeline holds of a frame that has been written."""
    from virdo_est.estimator import without_shape

    if not shape:
        result = replace(result, estimate=without_shape(result.estimate))
    if not cloud:
        result = replace(result, cloud_m=np.zeros((0, 3), dtype=np.float32))
    return result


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
# accuracy against a ground-truth sidecar
# ---------------------------------------------------------------------------------------------------------
def match_truth_frames(
    results: list[FrameResult], log_times: NDArray[np.int64], stamps: NDArray[np.int64] | None, keep: NDArray[np.bool_]
) -> dict[int, tuple[int, str]]:
    """Which truth frame each result is: ``{result index: (truth index, "stamp" | "log_time")}``.

    Frames are identified by their header stamps, as everywhere in ROS (a log re-recorded through another rig keeps
    them; receive times move by milliseconds): a result is the truth frame whose ``frame_stamp_ns`` is nearest its
    ``stamp_ns``, within half a frame period (the median spacing of the truth's frames). Stamp-less data (a stamp of
    0, or a sidecar without ``frame_stamp_ns``) is matched the same way by log time. Truth frames not written to the
    log (``keep`` False) match nothing; each truth frame matches one result at most (the nearest)."""
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return {}
    candidates: list[tuple[int, int, int, str]] = []  # (distance, result, truth, by)
    for by, clock in (("stamp", stamps), ("log_time", log_times)):
        if clock is None:
            continue
        t = clock[idx]
        order = np.argsort(t, kind="stable")
        t_sorted, i_sorted = t[order], idx[order]
        gaps = np.diff(t_sorted)
        gaps = gaps[gaps > 0]
        half = int(np.median(gaps)) // 2 if gaps.size else np.iinfo(np.int64).max
        for k, r in enumerate(results):
            own = int(r.stamp_ns) if by == "stamp" else int(r.log_time_ns)
            if by == "stamp" and own == 0:
                continue
            if by == "log_time" and stamps is not None and int(r.stamp_ns) != 0:
                continue  # stamped: matched by stamp or not at all
            j = int(np.searchsorted(t_sorted, own))
            near = [c for c in (j - 1, j) if 0 <= c < len(t_sorted)]
            c = min(near, key=lambda c: abs(int(t_sorted[c]) - own))
            dist = abs(int(t_sorted[c]) - own)
            if dist <= half:
                candidates.append((dist, k, int(i_sorted[c]), by))
    out: dict[int, tuple[int, str]] = {}
    taken: set[int] = set()
    for _dist, k, i, by in sorted(candidates):
        if k not in out and i not in taken:
            out[k] = (i, by)
            taken.add(i)
    return out


def accuracy_against_truth(results: list[FrameResult], truth_path: Path, *, scale_m: float) -> dict[str, float]:
    """Accuracy of the estimates against the simulator's sidecar, frames matched as :func:`match_truth_frames`
    says (by header stamp, log time for stamp-less frames; ``frames_matched_by_stamp`` and
    ``frames_matched_by_log_time`` count which was used).

    ``cd_mean``: mean over frames of the bidirectional mean-squared Chamfer distance between area-uniform
    samples of the estimated deformed mesh and the true deformed surface (the sidecar's dense
    ``surface_points_m``, else its vertices; as many samples on each side), in the model's normalised frame
    (÷ ``scale_m``²);
    ``deflection_err_m_mean``: mean over frames and true surface vertices of ‖estimated − true deflection‖ (m),
    the estimate taken at the nominal vertex nearest each true vertex; ``tip_deflection_err_m_mean``: the same
    at the tip vertex (m); ``tip_deflection_m_mean``: the mean true tip deflection (m), for scale. Every frame
    with an estimate is compared, flagged ones included (their estimate is the filter's prediction), and
    ``frames_compared_flagged`` counts those.
    """
    from scipy.spatial import cKDTree

    from virdo_est.meshing import SurfaceMesh, sample_surface
    from virdo_est.metrics import chamfer_distance

    with np.load(truth_path, allow_pickle=False) as z:
        need = ("frame_log_time_ns", "vertices_m", "deflection_m", "nominal_vertices_m", "tip_vertex")
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ReplayError(f"{truth_path}: not a session truth file (missing {', '.join(missing)})")
        log_times = np.asarray(z["frame_log_time_ns"], dtype=np.int64)
        stamps = np.asarray(z["frame_stamp_ns"], dtype=np.int64) if "frame_stamp_ns" in z.files else None
        written = np.asarray(z["frame_written"], dtype=bool) if "frame_written" in z.files else None
        # dense, area-uniform samples of the true surface when the sidecar has them (no mesh-resolution floor)
        true_v = z["surface_points_m"] if "surface_points_m" in z.files else z["vertices_m"]
        true_d = z["deflection_m"]
        nominal = np.asarray(z["nominal_vertices_m"], dtype=np.float64)
        tip = int(z["tip_vertex"])
        loaded = np.asarray(z["frame_loaded"], dtype=bool) if "frame_loaded" in z.files else None
        true_faces = np.asarray(z["faces"], dtype=np.int64) if "faces" in z.files else None
        true_mesh_v = z["vertices_m"]
    keep = np.ones(len(log_times), dtype=bool) if written is None else written
    matches = match_truth_frames(results, log_times, stamps, keep)
    cds: list[float] = []
    derr: list[float] = []
    terr: list[float] = []
    tip_true: list[float] = []
    nn: NDArray[np.int64] | None = None
    surf_sq: list[float] = []
    nominal_sq: list[float] = []
    is_loaded: list[bool] = []
    tip_est: list[float] = []
    n_flagged = 0
    for k, r in enumerate(results):
        est = r.estimate
        i = matches.get(k, (None, ""))[0]
        if i is None or est is None:
            continue
        n_flagged += int(bool(getattr(est, "flagged", False)))
        verts = np.asarray(est.vertices_m, dtype=np.float64)
        if nn is None:
            est_nominal = verts - np.asarray(est.deflection_m, dtype=np.float64)
            nn = cKDTree(est_nominal).query(nominal)[1].astype(np.int64)
        tv = np.asarray(true_v[i], dtype=np.float64)
        faces = np.asarray(est.faces)
        est_mesh = SurfaceMesh((verts / scale_m).astype(np.float32), faces.astype(np.int32))
        est_pts = (
            sample_surface(est_mesh, len(tv), rng=np.random.default_rng(i), mode="area").astype(np.float64)
            if len(faces) else verts / scale_m
        )
        cds.append(float(chamfer_distance(est_pts, tv / scale_m)))
        ed = np.asarray(est.deflection_m, dtype=np.float64)[nn]
        td = np.asarray(true_d[i], dtype=np.float64)
        derr.append(float(np.linalg.norm(ed - td, axis=1).mean()))
        terr.append(float(np.linalg.norm(ed[tip] - td[tip])))
        tip_true.append(float(np.linalg.norm(td[tip])))
        # the estimated surface's distance to the true surface (its triangles), and the undeformed shape's
        if true_faces is not None:
            d_est, d_nom = _distances_to_mesh(np.asarray(true_mesh_v[i], np.float64), true_faces,
                                              verts, verts - np.asarray(est.deflection_m, dtype=np.float64))
            surf_sq.append(float(np.mean(d_est**2)))
            nominal_sq.append(float(np.mean(d_nom**2)))
        is_loaded.append(True if loaded is None else bool(loaded[i]))
        tip_est.append(float(np.linalg.norm(np.asarray(est.tip_deflection_m, dtype=np.float64))))
    if not cds:
        raise ReplayError(
            f"{truth_path}: no estimated frame matches a frame of the truth file (by header stamp, or log time for "
            "stamp-less frames, within half a frame period)"
        )
    by = [matches[k][1] for k, r in enumerate(results) if k in matches and r.estimate is not None]
    return {
        "frames_compared": float(len(cds)),
        "frames_matched_by_stamp": float(by.count("stamp")),
        "frames_matched_by_log_time": float(by.count("log_time")),
        "frames_compared_flagged": float(n_flagged),
        "cd_mean": float(np.mean(cds)),
        "cd_median": float(np.median(cds)),
        "deflection_err_m_mean": float(np.mean(derr)),
        "tip_deflection_err_m_mean": float(np.mean(terr)),
        "tip_deflection_m_mean": float(np.mean(tip_true)),
        **_deflection_accuracy(terr=np.array(terr), tip_true=np.array(tip_true), tip_est=np.array(tip_est),
                               loaded=np.array(is_loaded), surf_sq=np.array(surf_sq),
                               nominal_sq=np.array(nominal_sq)),
    }


def _deflection_accuracy(
    *, terr: F64, tip_true: F64, tip_est: F64, loaded: NDArray[np.bool_], surf_sq: F64, nominal_sq: F64
) -> dict[str, float]:
    """The figures a user reads, per frame arrays in metres: over loaded frames the tip error and its
    fraction of the true tip deflection (a ratio of means); over unloaded frames the mean estimated tip
    deflection (the bend at rest, 0 for an elastic tool); the RMS distance of the estimated mesh's vertices to
    the true deformed mesh's triangles, and of the undeformed mesh's vertices (what assuming no deformation
    would give). NaN where no frame."""
    nan = float("nan")
    on = loaded
    off = ~loaded
    return {
        "frames_loaded": float(on.sum()),
        "tip_deflection_err_m_loaded": float(terr[on].mean()) if on.any() else nan,
        "tip_deflection_m_loaded": float(tip_true[on].mean()) if on.any() else nan,
        "tip_deflection_err_frac": float(terr[on].mean() / tip_true[on].mean())
        if on.any() and tip_true[on].mean() > 0 else nan,
        "bend_at_rest_m_mean": float(tip_est[off].mean()) if off.any() else nan,
        "surface_err_m_rms": float(np.sqrt(surf_sq.mean())) if len(surf_sq) else nan,
        "nominal_surface_err_m_rms": float(np.sqrt(nominal_sq.mean())) if len(nominal_sq) else nan,
    }


def _distances_to_mesh(V: F64, F: NDArray[np.int64], *points: F64) -> list[F64]:
    """Exact point-to-triangle distances (m) of each point set (N, 3) to the mesh (V, F) (open3d's
    RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(np.ascontiguousarray(V, np.float32)),
                        o3d.core.Tensor.from_numpy(np.ascontiguousarray(F, np.uint32)))
    return [scene.compute_distance(o3d.core.Tensor.from_numpy(np.ascontiguousarray(p, np.float32))).numpy()
            .astype(np.float64) for p in points]


# ---------------------------------------------------------------------------------------------------------
# PNG report
# ---------------------------------------------------------------------------------------------------------
def write_png_report(results: list[FrameResult], path: Path, *, truth_path: Path | None, title: str) -> None:
    """Deflection over time (estimate, and truth when known; flagged frames marked by reason), solver residual,
    latent code; atomic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not results:
        raise ReplayError("no frame to plot")
    t0 = results[0].log_time_ns
    t = np.array([(r.log_time_ns - t0) / 1e9 for r in results])
    tip_est = np.array([float(np.linalg.norm(r.estimate.tip_deflection_m)) * 1e3 for r in results])
    reasons = np.array([str(getattr(r.estimate.status, "value", r.estimate.status)) if r.estimate.flagged else ""
                        for r in results])
    resid = np.array([float(r.estimate.residual) for r in results])
    latent = np.stack([np.asarray(r.estimate.latent, dtype=np.float64) for r in results])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax = axes[0]
    ax.plot(t, tip_est, label="estimate", color="tab:blue")
    # flagged frames, one marker and colour per reason (the JSON report's ``flags``), on the deflection and the
    # residual
    markers = "xo^sv+D*<>"
    colours = ["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:grey"]
    for i, (reason, n) in enumerate(flag_counts(results).items()):
        sel = reasons == reason
        style = {"marker": markers[i % len(markers)], "color": colours[i % len(colours)], "linestyle": "none",
                 "markersize": 5, "fillstyle": "none"}
        ax.plot(t[sel], tip_est[sel], label=f"flagged: {reason} ({n})", **style)
        axes[1].plot(t[sel], np.maximum(resid[sel], 1e-12), **style)
    if truth_path is not None and truth_path.exists():
        with np.load(truth_path, allow_pickle=False) as z:
            keep = np.asarray(z["frame_written"], dtype=bool) if "frame_written" in z.files else None
            tt = np.asarray(z["frame_log_time_ns"], dtype=np.int64)
            tip_true = np.linalg.norm(np.asarray(z["tip_deflection_m"]), axis=1) * 1e3
        if keep is not None:
            tt, tip_true = tt[keep], tip_true[keep]
        ax.plot((tt - t0) / 1e9, tip_true, "--", color="k", label="ground truth")
    ax.set_ylabel("tip deflection (mm)")
    ax.legend(loc="upper right")
    ax.set_title(title)
    axes[1].semilogy(t, np.maximum(resid, 1e-12), color="tab:green")
    axes[1].set_ylabel("solver residual")
    for j in range(latent.shape[1]):
        axes[2].plot(t, latent[:, j], label=f"c[{j}]")
    axes[2].set_ylabel("latent contact feature")
    axes[2].set_xlabel("time since first frame (s)")
    axes[2].legend(loc="upper right", ncol=min(4, latent.shape[1]))
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=100)


# ---------------------------------------------------------------------------------------------------------
# the pipeline
# ---------------------------------------------------------------------------------------------------------
def _progress(total: int | None, enabled: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="frame", leave=False, dynamic_ncols=True)


def _depth_count(source: Any, topic: str) -> int | None:
    try:
        return int(source.topic(topic).count)
    except Exception:  # a count is only for the progress bar
        return None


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
        return _replay_log(Path(log_path), opts)


def _replay_log(log_path: Path, options: ReplayOptions) -> ReplayReport:
    from replay.sources import open_log
    from replay.topics import select_topics
    from virdo_est.estimator import Estimator, EstimatorConfig
    from virdo_est.model.io import load_model
    from virdo_est.model.virdo import model_notes

    opts = options
    log = log_path
    if not log.exists():
        raise ReplayError(f"{log}: no such log file or folder")
    _check_outputs(log, opts)
    wall0 = time.perf_counter()
    times = StageTimes()

    from replay.simulate import find_truth

    truth = opts.truth
    if truth is None and opts.use_truth:
        truth = find_truth(log)
    if truth is not None and not Path(truth).exists():
        raise ReplayError(f"--truth {truth}: no such file")

    # the log first: a file that is not a usable log is named before any question about the model
    with open_log(log) as source:
        select_topics(source, opts.topics, require_wrench=False, warn=False)
    calib = CalibrationFile.load(opts.calib) if opts.calib is not None else None
    model = load_model(opts.model)
    obj_name = _resolve_object(model, opts, calib, truth)
    obj_index = model.object_index(obj_name)

    info = model.objects[obj_index]
    nominal_m = np.asarray(info.mesh_vertices, dtype=np.float64) * float(info.scale_m) + np.asarray(
        info.center_m, dtype=np.float64
    )
    object_frame = opts.object_frame or (OBJECT_FRAME if calib is not None and calib.object is not None else "tool")
    calib_file = calib or CalibrationFile()
    if calib_file.crop is None:
        calib_file = calib_file.with_section(
            crop=CropSection(box=default_crop_box(nominal_m, frame=object_frame, margin_m=opts.crop_margin_m))
        )
    fixture_boxes: tuple[CropBox, ...] = ()
    if not opts.exclude_fixture:
        exclusion_note = "off (--no-fixture-exclusion)"
    elif calib_file.crop is not None and not calib_file.crop.exclude_fixture:
        exclusion_note = "off ([crop] exclude_fixture = false)"
    else:
        fixture_boxes, exclusion_note = default_exclusions(info, frame=object_frame)
    pre_config = PreprocessConfig(object_frame=object_frame, exclude_object=fixture_boxes)

    results: list[FrameResult] = []
    with open_log(log) as source:
        selection = select_topics(source, opts.topics, require_wrench=False)
        ft = calib.ft if calib is not None else None
        tare_note = "calibration file [ft]" if ft is not None else "none (raw wrench)"
        tare_rest: dict[str, Any] | None = None
        if ft is None and opts.tare == "auto" and selection.wrench is not None:
            try:
                ft, rest, rest_origin = auto_tare_rest(source, selection.wrench)
            except CalibrationError as exc:
                raise ReplayError(
                    f"{log}: --tare auto found no unloaded rest stretch in {selection.wrench} ({exc}); "
                    "give an F/T calibration with --calib or use --tare off"
                ) from exc
            tare_rest = {**rest.to_dict(rest_origin), "bias_force_N": ft.bias_force_N.tolist(),
                         "bias_torque_Nm": ft.bias_torque_Nm.tolist()}
            tare_note = (
                f"auto: mean of {selection.wrench} at rest over {rest.describe(rest_origin)} of the stream; "
                f"bias {np.round(ft.bias_force_N, 3).tolist()} N"
            )
        elif ft is None:
            ft = FTCalibration(bias_force_N=np.zeros(3), bias_torque_Nm=np.zeros(3))
        pre = SessionPreprocessor(calibration=calib_file, ft=ft, config=pre_config)
        # bounded memory on long logs: the estimator's history keeps no shape arrays (smoothing recomputes them)
        estimator = Estimator(model, object=obj_name, config=EstimatorConfig(keep_shapes=False))
        deflection_scale = deflection_scale_for(opts, nominal_m)
        writing = opts.rrd is not None or opts.mcap is not None
        writer = None
        if writing and opts.concurrent_write:
            from replay.writeout import ConcurrentWriter

            # streamed outputs carry their depth image (the writer need not read the depth stream again); the
            # smoothed ones come after the loop, when the images are gone: the writer re-reads them
            writer = ConcurrentWriter(log, selection=selection, options=opts, object_frame=object_frame,
                                      deflection_scale_m=deflection_scale, depth_attached=opts.smooth == "none")
        from replay.writeout import camera_matrix, frame_output, with_depth
        flags: dict[str, int] = {}
        bar = _progress(_depth_count(source, selection.depth), opts.progress, "estimating")
        prefetch: Prefetch[Frame] | None = None
        # what each frame's result must keep once the writer has it: shapes for the comparison with the truth and
        # for writing in process at the end (the forward shapes only without smoothing); clouds for the latter and
        # for the smoothed outputs (peak RSS grew by 64 kB a frame with all of it kept, 16 kB without)
        later = writing and writer is None
        keep_shapes, keep_clouds = truth is not None or later, later or opts.smooth == "rts"
        keep_forward_shapes = keep_shapes and opts.smooth == "none"
        try:
            t_read = time.perf_counter()
            times.start = t_read - wall0
            frames_iter, stats = first_frames(source, selection, time_source=opts.time_source,
                                              max_frames=opts.max_frames)
            if writer is None:  # a core is free: a thread reads and decodes the next frames meanwhile (beside the
                # writer process it only competed for the cores, no faster); closed below, before the log
                frames_iter = prefetch = Prefetch(frames_iter, depth=4)
            while True:
                try:
                    frame = next(frames_iter)
                except StopIteration:
                    break
                t_got = time.perf_counter()
                times.read += t_got - t_read
                if not _in_window(frame.log_time_ns, opts, margins=True):  # before the warm-up, or past the end
                    # (frames come in stamp order: one whose log time is late may still follow for a second)
                    if opts.end_ns is not None and frame.log_time_ns >= opts.end_ns + opts.overlap_ns + 10**9:
                        break
                    pre.add_transforms(frame.transforms)
                    t_read = time.perf_counter()
                    continue
                results.append(_process_frame(frame, pre, estimator, flags, times, poses=opts.rrd is not None))
                kept = _in_window(frame.log_time_ns, opts)
                if kept and opts.on_frame is not None and opts.smooth == "none":
                    opts.on_frame(frame_output(results[-1], object_frame=object_frame))
                if writer is not None and opts.smooth == "none" and kept:
                    t_put = time.perf_counter()
                    writer.put(with_depth(frame_output(results[-1], object_frame=object_frame), frame.depth,
                                          camera_matrix(frame)))
                    times.write += time.perf_counter() - t_put  # only the time the estimator waits for it
                results[-1] = _slimmed(results[-1], shape=keep_forward_shapes, cloud=keep_clouds)
                bar.update(1)
                t_read = time.perf_counter()
            if not results:
                where = "" if opts.start_ns is None and opts.end_ns is None else " in the time window"
                raise ReplayError(f"{log}: no depth frame could be aligned{where} (topic {selection.depth})")
            bar.close()  # before the smoother; the finally below closes it on errors (closing twice is harmless)
            align_stats = dict(stats.as_dict())
            if opts.smooth == "rts":  # shapes recomputed from the smoothed codes, each handed to the writer at once
                smoothed = []
                t0 = time.perf_counter()
                for r, est in zip(results, estimator.iter_smoothed(), strict=True):
                    if not _in_window(r.log_time_ns, opts):  # a warm-up or overlap frame
                        continue
                    smoothed.append(replace(r, estimate=est))
                    if opts.on_frame is not None:
                        opts.on_frame(frame_output(smoothed[-1], object_frame=object_frame))
                    if writer is not None:
                        t_put = time.perf_counter()
                        writer.put(frame_output(smoothed[-1], object_frame=object_frame))
                        times.write += time.perf_counter() - t_put
                        t0 += time.perf_counter() - t_put
                    smoothed[-1] = _slimmed(smoothed[-1], shape=keep_shapes, cloud=later)
                times.smooth += time.perf_counter() - t0
                results = smoothed
            else:
                results = [r for r in results if _in_window(r.log_time_ns, opts)]
            if not results:
                raise ReplayError(f"{log}: no depth frame in the time window [{opts.start_ns}, {opts.end_ns})")
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            if prefetch is not None:
                prefetch.close()
            bar.close()

    outputs: dict[str, str] = {}
    writer_stages: dict[str, float] = {}
    t0 = time.perf_counter()
    if writer is not None:
        outputs.update(writer.finish())
        writer_stages = {"writer_process": writer.busy_s, "writer_process_cpu": writer.cpu_s}
    elif writing:
        from replay.writeout import write_outputs

        outputs.update(
            write_outputs(log, [frame_output(r, object_frame=object_frame) for r in results], selection=selection,
                          options=opts, object_frame=object_frame, deflection_scale_m=deflection_scale)
        )
    times.write += time.perf_counter() - t0

    # the comparison with the truth is evaluation, not replay: timed apart (``evaluation_s``), outside wall_s
    accuracy = None
    scale_m = float(model.objects[obj_index].scale_m)
    t_eval = time.perf_counter()
    if truth is not None:
        accuracy = accuracy_against_truth(results, Path(truth), scale_m=scale_m)
        outputs["truth"] = str(truth)
    evaluation_s = time.perf_counter() - t_eval
    if opts.png_report is not None:
        t0 = time.perf_counter()
        write_png_report(
            results, opts.png_report, truth_path=Path(truth) if truth else None, title=f"{log.name}: {obj_name}"
        )
        outputs["png"] = str(opts.png_report)
        times.write += time.perf_counter() - t0

    wall = time.perf_counter() - wall0 - evaluation_s
    duration = (results[-1].log_time_ns - results[0].log_time_ns) / 1e9 if len(results) > 1 else 0.0
    # the recording's duration counts one frame period past the last frame
    if len(results) > 1:
        duration += duration / (len(results) - 1)
    flagged = sum(1 for r in results if bool(getattr(r.estimate, "flagged", False)))
    report = ReplayReport(
        log=str(log),
        frames=len(results),
        frames_estimated=len(results) - flagged,
        frames_flagged=flagged,
        wall_s=wall,
        fps=len(results) / wall if wall > 0 else math.inf,
        realtime_factor=duration / wall if wall > 0 else math.inf,
        duration_s=duration,
        stage_s={**asdict(times), **writer_stages},
        align=align_stats,
        object=obj_name,
        object_frame=object_frame,
        model=str(opts.model),
        smooth=opts.smooth,
        tare=tare_note,
        crop_exclusion=exclusion_note,
        model_notes=model_notes(model),
        topics=selection.as_dict(),
        flags=flag_counts(results),
        accuracy=accuracy,
        outputs=outputs,
        options=_options_dict(opts),
        evaluation_s=evaluation_s,
        tare_rest=tare_rest,
        input_notes={**flags, **({'notes': len(pre.notes)} if pre.notes else {})},
    )
    if opts.json_report is not None:
        atomic_write(opts.json_report, json.dumps(report.to_dict(), indent=2, default=str) + "\n")
        outputs["json"] = str(opts.json_report)
    return report


def _in_window(log_time_ns: int, opts: ReplayOptions, *, margins: bool = False) -> bool:
    """Whether a frame is in ``opts``' time window (``margins``: its warm-up and overlap included)."""
    lo, hi = opts.start_ns, opts.end_ns
    if margins:
        lo = None if lo is None else lo - opts.warmup_ns
        hi = None if hi is None else hi + opts.overlap_ns
    return (lo is None or log_time_ns >= lo) and (hi is None or log_time_ns < hi)


def _options_dict(opts: ReplayOptions) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in asdict(replace(opts, on_frame=None)).items():
        out[k] = str(v) if isinstance(v, Path) else v
    return out
