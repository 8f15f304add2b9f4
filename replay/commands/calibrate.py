"""``virdo-est calibrate {ft,hand-eye,object}``: calibrations from recorded logs, written to a TOML file.

Each sub-command is a thin skin over a typed function here (``calibrate_ft_log``, ``calibrate_hand_eye_source``,
``calibrate_object_log``) that reads the log through :mod:`replay.sources` and calls :mod:`calibration`. The
output file keeps the tables it already holds and replaces only the one the command computes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from calibration import (
    CalibrationError,
    CalibrationFile,
    CropBox,
    CropSection,
    ExtrinsicsSection,
    FTLogCalibration,
    HandEyeResult,
    ObjectSection,
    PoseRefinement,
    PreprocessConfig,
    RigidTransform,
    SessionPreprocessor,
    StaticSegmentConfig,
    TFBuffer,
    calibrate_ft_from_records,
    calibrate_hand_eye,
    load_pose_pairs_csv,
    pose_pairs_from_tf,
    refine_object_pose,
)
from replay.errors import TopicError


# ---------------------------------------------------------------------------------------------------------
# library functions
# ---------------------------------------------------------------------------------------------------------
def _base_file(out: Path, calib: Path | None) -> CalibrationFile:
    if calib is not None:
        return CalibrationFile.load(calib)
    return CalibrationFile.load(out) if out.is_file() else CalibrationFile()


def _topics_of(src: Any, types: tuple[str, ...]) -> list[str]:
    return [t.name for t in src.topics if t.type in types]


def _wrench_topic(src: Any, wanted: str | None) -> str:
    from replay.sources.decode import WRENCH_TYPES

    if wanted is not None:
        src.topic(wanted)  # TopicError naming the known topics when absent
        return wanted
    names = _topics_of(src, WRENCH_TYPES)
    if len(names) != 1:
        found = ", ".join(names) or "none"
        raise TopicError(f"{src.path}: expected one wrench topic, found {found}; choose one with --wrench-topic")
    return names[0]


def _tf_topics(src: Any) -> list[str]:
    from replay.sources.decode import TF_TYPES

    names = _topics_of(src, TF_TYPES)
    if not names:
        raise TopicError(f"{src.path}: no TF topic (tf2_msgs/TFMessage); the sensor orientation is unknown")
    return sorted(names, key=lambda n: (n != "/tf_static", n))


def calibrate_ft_log(
    log: Path,
    out: Path,
    *,
    wrench_topic: str | None = None,
    gravity_frame: str | None = None,
    sensor_frame: str | None = None,
    min_orientations: int = 6,
    segment_config: StaticSegmentConfig | None = None,
) -> FTLogCalibration:
    """Identify F/T bias and payload from the static segments of ``log``; write ``[ft]`` into ``out``."""
    from replay.sources import open_log

    base = _base_file(out, None)
    with open_log(log) as src:
        topic = _wrench_topic(src, wrench_topic)
        tf_topics = _tf_topics(src)
        res = calibrate_ft_from_records(
            src.messages([topic]), src.messages(tf_topics), gravity_frame=gravity_frame,
            sensor_frame=sensor_frame, min_orientations=min_orientations, segment_config=segment_config,
        )  # fmt: skip
    base.with_section(ft=res.calibration).save(out)
    return res


@dataclass(frozen=True)
class HandEyeLogOptions:
    """Frames of a hand-eye log: the target pose comes on TF as ``camera_frame -> target_frame``."""

    base_frame: str = "base"
    gripper_frame: str = "gripper"
    camera_frame: str = "camera"
    target_frame: str = "target"


def calibrate_hand_eye_source(
    source: Path,
    out: Path,
    *,
    setup: str = "eye_to_hand",
    method: str = "park",
    frames: HandEyeLogOptions | None = None,
) -> HandEyeResult:
    """Hand-eye from a CSV of pose pairs (``*.csv``) or a log whose TF holds the target detections; write
    ``[extrinsics]`` into ``out``."""
    f = frames or HandEyeLogOptions()
    if source.suffix.lower() == ".csv":
        A, B = load_pose_pairs_csv(source)
    else:
        from replay.records import TransformStamped
        from replay.sources import open_log

        buf = TFBuffer()
        stamps: list[int] = []
        with open_log(source) as src:
            for rec in src.messages(_tf_topics(src)):
                if not isinstance(rec, TransformStamped):
                    continue
                buf.add(rec)
                if rec.child.strip("/") == f.target_frame and rec.parent.strip("/") == f.camera_frame:
                    stamps.append(rec.header_stamp_ns)
        if not stamps:
            raise CalibrationError(
                f"{source}: no TF transform {f.camera_frame} -> {f.target_frame} (the target detections); "
                "name the frames with --camera-frame / --target-frame"
            )
        A, B = pose_pairs_from_tf(
            buf, stamps, base_frame=f.base_frame, gripper_frame=f.gripper_frame, camera_frame=f.camera_frame,
            target_frame=f.target_frame,
        )  # fmt: skip
    res = calibrate_hand_eye(
        A, B, setup=setup, method=method, base_frame=f.base_frame, gripper_frame=f.gripper_frame,
        camera_frame=f.camera_frame,
    )  # fmt: skip
    section = ExtrinsicsSection(
        res.parent, res.child, res.transform, res.setup, res.method, res.n_pairs, res.rms_rotation_deg,
        res.rms_translation_m,
    )  # fmt: skip
    _base_file(out, None).with_section(extrinsics=section).save(out)
    return res


@dataclass(frozen=True)
class ObjectCalibration(PoseRefinement):
    """:class:`PoseRefinement` plus ``n_frames``: the unloaded frames whose clouds were registered."""

    n_frames: int = 0


def calibrate_object_log(
    log: Path,
    out: Path,
    *,
    model: str = "default",
    object_name: str | None = None,
    calib: Path | None = None,
    gripper_frame: str | None = None,
    n_frames: int = 10,
    max_force_N: float = 0.5,
    max_correspondence_m: float = 0.01,
    box_margin_m: float = 0.01,
) -> ObjectCalibration:
    """Refine the object's pose in the gripper frame by ICP of the first unloaded frames against the model's
    nominal mesh; write ``[object]`` (and a default ``[crop]`` when there is none) into ``out``."""
    import virdo_est
    from replay.align import frames as aligned_frames
    from replay.sources import open_log
    from replay.topics import select_topics

    m = virdo_est.load_model(model)
    names = [o.name for o in m.objects]
    if object_name is None:
        if len(names) != 1:
            raise CalibrationError(f"the model holds objects {', '.join(names)}; choose one with --object")
        object_name = names[0]
    if object_name not in names:
        raise CalibrationError(f"the model has no object {object_name!r} (objects: {', '.join(names)})")
    ob = m.objects[names.index(object_name)]
    V_m = np.asarray(ob.mesh_vertices, dtype=np.float64) * float(ob.scale_m) + np.asarray(ob.center_m)
    faces = np.asarray(ob.mesh_faces)
    base = _base_file(out, calib)
    if base.object is not None:
        guess, parent = base.object.transform, base.object.parent
    elif gripper_frame is not None:
        guess, parent = RigidTransform.identity(), gripper_frame
    else:
        raise CalibrationError("no [object] pose to start from: give --gripper-frame (the frame the tool is held in)")
    start = base.with_section(object=ObjectSection(parent, guess, name=object_name))
    # a tight box: the unloaded tool has its nominal shape, and the gripper's fingers stay out
    pre = SessionPreprocessor(start, nominal_vertices_m=V_m, config=PreprocessConfig(box_margin_m=box_margin_m))
    gathered: list[np.ndarray] = []
    used = 0
    tare_force: np.ndarray | None = None
    with open_log(log) as src:
        sel = select_topics(src, warn=False)
        for fr in aligned_frames(src, sel):
            pre.add_transforms(fr.transforms)
            if fr.camera_info is None and (start.camera is None or start.camera.intrinsics.fx is None):
                continue
            if fr.wrench is not None:
                if pre.ft is not None:
                    f = pre.contact_wrench(fr.wrench, stamp_ns=fr.stamp_ns).force_N
                else:  # no [ft]: the first frame is taken as unloaded (a tare)
                    tare_force = np.asarray(fr.wrench.force) if tare_force is None else tare_force
                    f = np.asarray(fr.wrench.force) - tare_force
                if float(np.linalg.norm(f)) > max_force_N:
                    break  # loading has started: the nominal shape no longer holds
            cloud = pre.object_cloud(fr.depth, fr.camera_info, stamp_ns=fr.stamp_ns)
            if not cloud.empty:
                gathered.append(guess.apply(cloud.points_m))  # object (guess) -> parent frame
            used += 1
            if used >= n_frames:
                break
    if not gathered:
        raise CalibrationError(f"{log}: no object points in the crop box of the first {used} frames")
    res = refine_object_pose(np.concatenate(gathered), guess, V_m, faces, max_correspondence_m=max_correspondence_m)
    res = ObjectCalibration(**res.__dict__, n_frames=len(gathered))
    section = ObjectSection(parent, res.T_frame_object, name=object_name, fitness=res.fitness,
                            inlier_rmse_m=res.inlier_rmse_m)  # fmt: skip
    result = base.with_section(object=section)
    if result.crop is None:
        # a box around the nominal mesh (with room to deform), expressed in the parent frame
        corners = res.T_frame_object.apply(CropBox.around(V_m, margin_m=0.03).corners())
        result = result.with_section(crop=CropSection(CropBox.around(corners, margin_m=0.0, frame=parent)))
    result.save(out)
    return res


# ---------------------------------------------------------------------------------------------------------
# click skin
# ---------------------------------------------------------------------------------------------------------
_OUT = click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
                    help="Calibration TOML to write (other tables already in it are kept).")  # fmt: skip


@click.group("calibrate")
def command() -> None:
    """F/T bias and payload, hand-eye, object pose calibration (written to a TOML calibration file)."""


@command.command("ft")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--wrench-topic", help="The F/T topic (default: the log's only WrenchStamped topic).")
@click.option("--gravity-frame", help="Frame whose -z is gravity (default: the root of the TF tree).")
@click.option("--sensor-frame", help="The sensor's TF frame (default: the wrench messages' frame_id).")
@click.option("--min-orientations", type=click.IntRange(min=3), default=6, show_default=True,
              help="Distinct static orientations required.")  # fmt: skip
@_OUT
def ft_command(log: Path, *, wrench_topic: str | None, gravity_frame: str | None, sensor_frame: str | None,
               min_orientations: int, out: Path) -> None:  # fmt: skip
    """Sensor bias, payload mass and centre of mass from the static segments of LOG."""
    res = calibrate_ft_log(log, out, wrench_topic=wrench_topic, gravity_frame=gravity_frame,
                           sensor_frame=sensor_frame, min_orientations=min_orientations)  # fmt: skip
    c = res.calibration
    click.echo(
        f"wrote [ft] to {out}: mass {c.mass_kg:.4f} kg, centre of mass {np.round(c.com_m * 1e3, 2).tolist()} mm, "
        f"bias {np.round(c.bias_force_N, 3).tolist()} N / {np.round(c.bias_torque_Nm, 4).tolist()} N m "
        f"(sensor frame {c.frame}, gravity -z of {c.gravity_frame}); {c.n_segments} static segments at "
        f"{c.n_orientations} orientations, condition {c.condition_number:.1f}, residual "
        f"{c.residual_force_N:.3f} N / {c.residual_torque_Nm:.4f} N m"
    )


@command.command("hand-eye")
@click.argument("source", type=click.Path(exists=True, path_type=Path))
@click.option(
    "--setup",
    type=click.Choice(["eye-to-hand", "eye-in-hand"]),
    default="eye-to-hand",
    show_default=True,
    help="Static camera (target on the gripper) or camera on the gripper.",
)
@click.option(
    "--method",
    type=click.Choice(["park", "tsai", "horaud", "andreff", "daniilidis"]),
    default="park",
    show_default=True,
    help="Closed-form start (OpenCV), refined by least squares.",
)
@click.option("--base-frame", default="base", show_default=True)
@click.option("--gripper-frame", default="gripper", show_default=True)
@click.option("--camera-frame", default="camera", show_default=True)
@click.option("--target-frame", default="target", show_default=True, help="TF child of the target detections.")
@_OUT
def hand_eye_command(source: Path, *, setup: str, method: str, base_frame: str, gripper_frame: str,
                     camera_frame: str, target_frame: str, out: Path) -> None:  # fmt: skip
    """Camera <-> robot transform from SOURCE: a CSV of pose pairs or a log with target detections on TF."""
    frames = HandEyeLogOptions(base_frame, gripper_frame, camera_frame, target_frame)
    res = calibrate_hand_eye_source(source, out, setup=setup.replace("-", "_"), method=method, frames=frames)
    T = res.transform
    click.echo(
        f"wrote [extrinsics] to {out}: T_{res.parent}_{res.child} translation {np.round(T.translation, 4).tolist()} m, "
        f"quaternion_xyzw {np.round(T.quaternion_xyzw, 5).tolist()} from {res.n_pairs} pose pairs "
        f"(consistency {res.rms_rotation_deg:.3f} deg / {res.rms_translation_m * 1e3:.2f} mm rms)"
    )


@command.command("object")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--model", default="default", show_default=True, help="Model file, or 'default'.")
@click.option("--object", "object_name", help="Which of the model's objects is held.")
@click.option(
    "--calib",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Start from this calibration file (default: --out when it exists).",
)
@click.option("--gripper-frame", help="Frame the tool is held in (when the file has no [object] yet).")
@click.option(
    "--frames",
    "n_frames",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="Unloaded frames used from the start of the log.",
)
@click.option(
    "--max-force",
    "max_force_N",
    type=float,
    default=0.5,
    show_default=True,
    help="Contact force (N) above which a frame counts as loaded (with [ft]).",
)
@_OUT
def object_command(log: Path, *, model: str, object_name: str | None, calib: Path | None,
                   gripper_frame: str | None, n_frames: int, max_force_N: float, out: Path) -> None:  # fmt: skip
    """Refine the object's pose in the gripper by ICP of LOG's first unloaded frames against the nominal mesh."""
    res = calibrate_object_log(log, out, model=model, object_name=object_name, calib=calib,
                               gripper_frame=gripper_frame, n_frames=n_frames, max_force_N=max_force_N)  # fmt: skip
    click.echo(
        f"wrote [object] to {out}: correction {res.correction_deg:.2f} deg / {res.correction_m * 1e3:.1f} mm, "
        f"fitness {res.fitness:.2f}, inlier rms {res.inlier_rmse_m * 1e3:.2f} mm over {res.n_points} points "
        f"from {res.n_frames} unloaded frames"
    )
