"""Per-frame preprocessing for a replay session: object cloud and compensated force, cheaply.

:class:`SessionPreprocessor` holds what is computed once per session (the table plane, the crop box, the
object frame in the TF tree) and turns each frame's depth image + wrench into what the estimator takes:
``points_m`` (N, 3) in the object frame and ``u`` (3,), the reaction force at the fixture in the object
frame (``u = -R_object_sensor @ f_contact``, see docs/interfaces.md).

Records are duck-typed (``replay.records``): depth images with ``frame_id``, ``header_stamp_ns`` and either the
recorded ``pixels`` with their ``depth_scale_m`` (metres per unit) or ``depth_m`` (metres);
wrenches with ``force``, ``torque``, ``frame_id``; TF records for :class:`TFBuffer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.camera import Intrinsics, depth_to_points
from calibration.config import CalibrationFile
from calibration.crop import (
    CropBox,
    CropConfig,
    ObjectCloud,
    TablePlane,
    crop_object_cloud,
    estimate_table_plane,
)
from calibration.errors import CalibrationError
from calibration.tf import TFBuffer, TFError
from calibration.transforms import RigidTransform
from calibration.wrench import ContactWrench, FTCalibration, WrenchCompensator

FloatArray = NDArray[np.float64]

OBJECT_FRAME = "virdo_object"


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of :class:`SessionPreprocessor`."""

    object_frame: str = OBJECT_FRAME
    """TF name under which the calibration file's ``[object]`` pose is added (parent -> this frame)."""
    box_margin_m: float = 0.03
    """Margin around the nominal mesh of the default crop box (no ``[crop]`` table), metres."""
    remove_table: bool = True
    """Estimate the table plane once (first frame) and drop points on or below it."""
    table_voxel_m: float = 0.01
    """Voxel size of the table-plane estimate (m)."""
    table_seed: int = 0
    """RANSAC seed of the table estimate (reproducible runs)."""
    exclude_object: tuple[CropBox, ...] = ()
    """Boxes in the object frame whose points are dropped from every cloud (the gripper's fixture: replay fills
    it from the model file), besides the ``[[crop.exclude]]`` boxes of the calibration file."""


@dataclass
class SessionPreprocessor:
    """Object cloud and reaction force per frame, with session-wide state computed once.

    ``calibration``: the calibration file (``[object]`` places the model's object frame in the TF tree;
    ``[crop]`` the crop box; ``[ft]`` the F/T compensation; ``[camera]`` intrinsics overrides).
    ``nominal_vertices_m`` (V, 3): the nominal mesh in the object frame, metres, for the default crop box.
    ``gravity_frame``: frame in which gravity is -z (default: ``[ft].gravity_frame``, else the TF root).
    """

    calibration: CalibrationFile = field(default_factory=CalibrationFile)
    nominal_vertices_m: FloatArray | None = None
    gravity_frame: str | None = None
    config: PreprocessConfig = field(default_factory=PreprocessConfig)
    tf: TFBuffer = field(default_factory=TFBuffer)
    ft: FTCalibration | None = None
    table: TablePlane | None = None
    notes: list[str] = field(default_factory=list)
    _table_tried: bool = False
    _box: CropBox | None = None
    _crop_config: CropConfig | None = None

    def __post_init__(self) -> None:
        cal = self.calibration
        if self.ft is None:
            self.ft = cal.ft
        if cal.object is not None:
            self.tf.add_transform(cal.object.parent, self.config.object_frame, cal.object.transform, static=True)
        if cal.extrinsics is not None:
            e = cal.extrinsics
            self.tf.add_transform(e.parent, e.child, e.transform, static=True)
        if cal.crop is not None:
            self._box = cal.crop.box
        elif self.nominal_vertices_m is not None:
            self._box = CropBox.around(
                self.nominal_vertices_m, margin_m=self.config.box_margin_m, frame=self.config.object_frame
            )

    # ------------------------------------------------------------------------------------------------------
    @property
    def crop_config(self) -> CropConfig:
        """The per-frame cloud settings (``[crop]``, with ``[camera].depth_scale_m``: metres per unit of the
        recorded image)."""
        if self._crop_config is None:
            base = self.calibration.crop.config if self.calibration.crop is not None else CropConfig()
            cam = self.calibration.camera
            if cam is not None and cam.depth_scale_m is not None:
                base = replace(base, depth_scale_m=cam.depth_scale_m)
            self._crop_config = base
        return self._crop_config

    def depth_image(self, depth: Any) -> tuple[Any, float | None]:
        """The image to back-project and its metres per unit: a record's recorded ``pixels`` with
        ``[camera].depth_scale_m`` when the calibration gives one, else the record's own ``depth_scale_m`` (its
        encoding's unit); a record with only ``depth_m`` in metres (scale 1); a bare array in the recorded unit
        (``[camera].depth_scale_m``, else by dtype)."""
        given = self.crop_config.depth_scale_m
        pixels = getattr(depth, "pixels", None)
        if pixels is not None:
            return pixels, given if given is not None else getattr(depth, "depth_scale_m", None)
        if hasattr(depth, "depth_m"):
            return depth.depth_m, 1.0
        return depth, given

    @property
    def box(self) -> CropBox:
        """The crop box (``[crop]`` or around the nominal mesh)."""
        if self._box is None:
            raise CalibrationError(
                "no crop box: the calibration file has no [crop] table and no nominal mesh was given"
            )
        return self._box

    def add_transforms(self, records: Any) -> None:
        """Add TF records (an iterable, e.g. ``Frame.transforms``)."""
        for r in records:
            self.tf.add(r)

    def intrinsics(self, camera_info: Any) -> Intrinsics:
        """Intrinsics from a CameraInfo-like record with the ``[camera]`` overrides applied."""
        cam = self.calibration.camera
        return Intrinsics.from_camera_info(camera_info, override=cam.intrinsics if cam is not None else None)

    def _ensure_table(self, depth: Any, intr: Intrinsics, camera_frame: str, stamp_ns: int) -> None:
        if self._table_tried or not self.config.remove_table:
            return
        self._table_tried = True
        try:
            img, scale = self.depth_image(depth)
            pts = depth_to_points(img, intr, depth_scale_m=scale).points
            plane = estimate_table_plane(
                pts, frame=camera_frame, voxel_m=self.config.table_voxel_m, seed=self.config.table_seed
            )
        except CalibrationError as exc:
            self.notes.append(f"no table removal: {exc}")
            return
        # keep it in the camera's TF root so a moving camera (eye-in-hand) still sees the right plane
        try:
            root = self.tf.root_of(camera_frame)
            T_root_cam = self.tf.lookup(root, camera_frame, stamp_ns)
            self.table = plane.transformed(T_root_cam, frame=root)
        except TFError:
            self.table = plane

    def object_cloud(
        self, depth: Any, camera_info: Any | Intrinsics, *, stamp_ns: int, camera_frame: str | None = None
    ) -> ObjectCloud:
        """The object's points (N, 3), metres, object frame, of one depth image (``depth`` (H, W) array, or a
        record: see :meth:`depth_image`); EMPTY status when nothing is in the box. Only the crop box's image
        region is read (a recorded 16UC1 image is not converted to metres as a whole)."""
        img, scale = self.depth_image(depth)
        cam_frame = (camera_frame or getattr(depth, "frame_id", "") or "").strip("/")
        intr = camera_info if isinstance(camera_info, Intrinsics) else self.intrinsics(camera_info)
        if not cam_frame:
            cam_frame = intr.frame_id
        if not cam_frame:
            raise CalibrationError("object cloud: the depth image names no camera frame (frame_id is empty)")
        box = self.box
        T_cam_box = self.tf.lookup(cam_frame, box.frame, stamp_ns)
        obj = self.config.object_frame
        T_obj_box = self.tf.lookup(obj, box.frame, stamp_ns) if box.frame != obj else None
        self._ensure_table(depth, intr, cam_frame, stamp_ns)
        table = self.table
        if table is not None and table.frame and table.frame != cam_frame:
            table = table.transformed(self.tf.lookup(cam_frame, table.frame, stamp_ns), frame=cam_frame)
        return crop_object_cloud(
            img, intr, T_camera_box=T_cam_box, box=box, table=table, T_out_box=T_obj_box, out_frame=obj,
            exclude=self.calibration.crop.exclude if self.calibration.crop is not None else (),
            exclude_out=self.config.exclude_object, config=self.crop_config, depth_scale_m=scale,
        )  # fmt: skip

    def contact_wrench(self, wrench: Any, *, stamp_ns: int) -> ContactWrench:
        """The compensated contact wrench (sensor frame) of a wrench record (``force``, ``torque``,
        ``frame_id``)."""
        if self.ft is None:
            raise CalibrationError("contact wrench: no F/T calibration ([ft] table) and no tare")
        sensor = (str(getattr(wrench, "frame_id", "")) or self.ft.frame).strip("/")
        if self.ft.frame and sensor != self.ft.frame.strip("/"):
            raise CalibrationError(
                f"contact wrench: the wrench is in frame {sensor!r} but the F/T calibration is for {self.ft.frame!r}"
            )
        R = None
        if self.ft.mass_kg > 0:
            g = (self.gravity_frame or self.ft.gravity_frame or self.tf.root_of(sensor)).strip("/")
            R = self.tf.lookup(g, sensor, stamp_ns).rotation
        w = WrenchCompensator(self.ft).contact_wrench(wrench.force, wrench.torque, R)
        return ContactWrench(w.force_N, w.torque_Nm, sensor)

    def reaction_force(self, wrench: Any, *, stamp_ns: int) -> FloatArray:
        """``u`` (3,) N: the fixture's reaction force in the object frame, ``-R_object_sensor @
        f_contact``."""
        w = self.contact_wrench(wrench, stamp_ns=stamp_ns)
        R = self.tf.lookup(self.config.object_frame, w.frame, stamp_ns)
        return reaction_force_in_object(w.force_N, R)


def reaction_force_in_object(contact_force_sensor: ArrayLike, T_object_sensor: RigidTransform) -> FloatArray:
    """``u = -R_object_sensor @ f_contact``: the model's force input (3,) N, object frame, from the contact
    force (sensor frame) transmitted through the tool (docs/interfaces.md, F/T sensor convention)."""
    return -T_object_sensor.apply_vectors(np.asarray(contact_force_sensor, dtype=np.float64))
