"""The calibration file: TOML with tables ``[camera]``, ``[extrinsics]``, ``[ft]``, ``[crop]``, ``[object]``.

Every table is optional. Loading validates each key (unknown keys, missing keys and wrong types are errors
that name the key and the expected form); saving writes atomically. Units: metres, newtons, N m, kg;
quaternions are (x, y, z, w). Example::

    format = "virdo-est-calibration"
    version = 1

    [ft]
    frame = "ft_sensor"
    bias_force_N = [0.1, -0.2, 0.3]
    bias_torque_Nm = [0.01, 0.0, -0.02]
    mass_kg = 0.85
    com_m = [0.002, -0.004, 0.062]
    n_segments = 8
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera import IntrinsicsOverride
from calibration.crop import CropBox, CropConfig
from calibration.errors import CalibrationError
from calibration.transforms import RigidTransform
from calibration.wrench import STANDARD_GRAVITY, FTCalibration

FORMAT = "virdo-est-calibration"
VERSION = 1


class CalibrationFileError(CalibrationError):
    """A calibration file is unreadable or holds a bad key."""


# ---------------------------------------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraSection:
    """``[camera]``: intrinsics that override the log's CameraInfo, and the depth unit."""

    intrinsics: IntrinsicsOverride = field(default_factory=IntrinsicsOverride)
    depth_scale_m: float | None = None
    """Metres per depth unit (None: 1e-3 for uint16 images, 1 for float images)."""


@dataclass(frozen=True)
class ExtrinsicsSection:
    """``[extrinsics]``: a hand-eye result, ``T_parent_child`` (added to the TF tree as a static
    transform)."""

    parent: str
    child: str
    transform: RigidTransform
    setup: str = ""
    method: str = ""
    n_pairs: int = 0
    rms_rotation_deg: float = math.nan
    rms_translation_m: float = math.nan


@dataclass(frozen=True)
class CropSection:
    """``[crop]``: the crop box (in ``box.frame``) and the per-frame cloud settings."""

    box: CropBox
    config: CropConfig = field(default_factory=CropConfig)
    exclude: tuple[CropBox, ...] = ()
    """Boxes in ``box.frame`` whose points are dropped (``[[crop.exclude]]``: ``center_m``, ``half_extent_m``)."""
    exclude_fixture: bool = True
    """``exclude_fixture = false`` turns off replay's default exclusion of the gripper's fixture box (the model
    file's, in the object frame); the ``exclude`` boxes apply either way."""


@dataclass(frozen=True)
class ObjectSection:
    """``[object]``: the pose of the model's object frame in ``parent`` (e.g. the gripper):
    ``T_parent_object``."""

    parent: str
    transform: RigidTransform
    name: str = ""
    fitness: float = math.nan
    inlier_rmse_m: float = math.nan


# ---------------------------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------------------------
_FORMS = {
    "str": "a string",
    "int": "an integer",
    "float": "a number",
    "vec3": "a list of 3 numbers",
    "vec4": "a list of 4 numbers",
    "floats": "a list of numbers",
    "tables": "an array of tables",
    "bool": "true or false",
}


def _check(where: str, table: Any, schema: dict[str, tuple[str, bool]]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise CalibrationFileError(f"{where}: expected a table, got {type(table).__name__}")
    for key in table:
        if key not in schema:
            raise CalibrationFileError(f"{where}.{key}: unknown key (expected one of: {', '.join(sorted(schema))})")
    out: dict[str, Any] = {}
    for key, (kind, required) in schema.items():
        name = f"{where}.{key}" if where else key
        if key not in table:
            if required:
                raise CalibrationFileError(f"{name}: missing (expected {_FORMS[kind]})")
            continue
        v = table[key]
        ok: bool
        if kind == "tables":
            ok = isinstance(v, list) and all(isinstance(x, dict) for x in v)
        elif kind == "bool":
            ok = isinstance(v, bool)
        elif kind == "str":
            ok = isinstance(v, str)
        elif kind == "int":
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif kind == "float":
            ok = isinstance(v, int | float) and not isinstance(v, bool)
            v = float(v) if ok else v
        else:
            ok = isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            if ok and kind in ("vec3", "vec4"):
                ok = len(v) == (3 if kind == "vec3" else 4)
            if ok and not all(math.isfinite(x) for x in v):
                ok = False
            v = [float(x) for x in v] if ok else v
        if not ok:
            raise CalibrationFileError(f"{name}: expected {_FORMS[kind]}, got {v!r}")
        out[key] = v
    return out


def _transform(where: str, t: list[float], q: list[float]) -> RigidTransform:
    try:
        return RigidTransform.from_quat_xyzw(t, q)
    except CalibrationError as exc:
        raise CalibrationFileError(f"{where}: {exc}") from exc


def _rebuild(where: str, build: Any, **kwargs: Any) -> Any:
    try:
        return build(**kwargs)
    except CalibrationError as exc:
        msg = str(exc)
        raise CalibrationFileError(msg if msg.startswith(where) else f"{where}: {msg}") from exc


_CAMERA = {
    "fx": ("float", False), "fy": ("float", False), "cx": ("float", False), "cy": ("float", False),
    "D": ("floats", False), "distortion_model": ("str", False), "frame_id": ("str", False),
    "width": ("int", False), "height": ("int", False), "depth_scale_m": ("float", False),
}  # fmt: skip
_EXTRINSICS = {
    "parent": ("str", True), "child": ("str", True), "translation_m": ("vec3", True),
    "quaternion_xyzw": ("vec4", True), "setup": ("str", False), "method": ("str", False),
    "n_pairs": ("int", False), "rms_rotation_deg": ("float", False), "rms_translation_m": ("float", False),
}  # fmt: skip
_FT = {
    "bias_force_N": ("vec3", True), "bias_torque_Nm": ("vec3", True), "mass_kg": ("float", True),
    "com_m": ("vec3", True), "frame": ("str", True), "n_segments": ("int", True),
    "gravity_frame": ("str", False), "gravity_m_s2": ("float", False), "n_orientations": ("int", False),
    "condition_number": ("float", False), "residual_force_N": ("float", False),
    "residual_torque_Nm": ("float", False),
}  # fmt: skip
_CROP = {
    "frame": ("str", True),
    "center_m": ("vec3", True),
    "half_extent_m": ("vec3", True),
    "voxel_m": ("float", False),
    "outlier_neighbors": ("int", False),
    "outlier_std_ratio": ("float", False),
    "table_margin_m": ("float", False),
    "min_depth_m": ("float", False),
    "max_depth_m": ("float", False),
    "exclude": ("tables", False),
    "exclude_fixture": ("bool", False),
}
_EXCLUDE = {"center_m": ("vec3", True), "half_extent_m": ("vec3", True)}  # fmt: skip
_OBJECT = {
    "parent": ("str", True), "translation_m": ("vec3", True), "quaternion_xyzw": ("vec4", True),
    "name": ("str", False), "fitness": ("float", False), "inlier_rmse_m": ("float", False),
}  # fmt: skip
_TOP = {"format": ("str", False), "version": ("int", False)}
_TABLES = ("camera", "extrinsics", "ft", "crop", "object")


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    """Drop None and non-finite floats (TOML readers disagree on nan)."""
    return {k: v for k, v in d.items() if v is not None and not (isinstance(v, float) and not math.isfinite(v))}


def _vec(a: Any) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


# ---------------------------------------------------------------------------------------------------------
# the file
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibrationFile:
    """A whole calibration file; every section is optional."""

    camera: CameraSection | None = None
    extrinsics: ExtrinsicsSection | None = None
    ft: FTCalibration | None = None
    crop: CropSection | None = None
    object: ObjectSection | None = None

    def with_section(self, **sections: Any) -> CalibrationFile:
        """A copy with the given sections (``camera=``, ``ft=`` ...) replaced."""
        names = {f.name for f in fields(self)}
        for k in sections:
            if k not in names:
                raise CalibrationError(f"calibration file has no section {k!r} (expected one of {sorted(names)})")
        return replace(self, **sections)

    # reading ----------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> CalibrationFile:
        """Read and validate a TOML calibration file; :class:`CalibrationFileError` names the bad key."""
        p = Path(path)
        try:
            raw = p.read_bytes()
        except FileNotFoundError as exc:
            raise CalibrationFileError(f"{p}: no such calibration file") from exc
        except OSError as exc:
            raise CalibrationFileError(f"{p}: cannot read ({exc.strerror})") from exc
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise CalibrationFileError(f"{p}: not valid TOML ({exc})") from exc
        try:
            return cls.from_dict(data)
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{p}: {exc}") from exc

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CalibrationFile:
        """Validate a parsed TOML document (keys as in the module docstring)."""
        for key in data:
            if key not in _TABLES and key not in _TOP:
                raise CalibrationFileError(
                    f"{key}: unknown key (expected tables {', '.join(_TABLES)} and keys format, version)"
                )
        top = _check("", {k: v for k, v in data.items() if k in _TOP}, _TOP)
        if top.get("format", FORMAT) != FORMAT:
            raise CalibrationFileError(f"format: expected {FORMAT!r}, got {top['format']!r}")
        if top.get("version", VERSION) != VERSION:
            raise CalibrationFileError(f"version: expected {VERSION}, got {top['version']}")
        camera = extrinsics = ft = crop = obj = None
        if "camera" in data:
            c = _check("camera", data["camera"], _CAMERA)
            depth_scale = c.pop("depth_scale_m", None)
            if depth_scale is not None and depth_scale <= 0:
                raise CalibrationFileError(f"camera.depth_scale_m: expected a positive number, got {depth_scale}")
            if "D" in c:
                c["D"] = tuple(c["D"])
            camera = CameraSection(IntrinsicsOverride(**c), depth_scale)
        if "extrinsics" in data:
            e = _check("extrinsics", data["extrinsics"], _EXTRINSICS)
            T = _transform("extrinsics", e.pop("translation_m"), e.pop("quaternion_xyzw"))
            extrinsics = ExtrinsicsSection(transform=T, **e)
        if "ft" in data:
            f = _check("ft", data["ft"], _FT)
            f.setdefault("gravity_m_s2", STANDARD_GRAVITY)
            ft = _rebuild("ft", FTCalibration, **f)
        if "crop" in data:
            r = _check("crop", data["crop"], _CROP)
            box = _rebuild("crop", CropBox, center_m=r.pop("center_m"), half_extent_m=r.pop("half_extent_m"),
                           frame=r.pop("frame"))  # fmt: skip
            excl = []
            for i, t in enumerate(r.pop("exclude", [])):
                e = _check(f"crop.exclude[{i}]", t, _EXCLUDE)
                excl.append(_rebuild(f"crop.exclude[{i}]", CropBox, frame=box.frame, **e))
            fixture = bool(r.pop("exclude_fixture", True))
            crop = CropSection(box, _rebuild("crop", CropConfig, **r), tuple(excl), fixture)
        if "object" in data:
            o = _check("object", data["object"], _OBJECT)
            T = _transform("object", o.pop("translation_m"), o.pop("quaternion_xyzw"))
            obj = ObjectSection(transform=T, **o)
        return cls(camera, extrinsics, ft, crop, obj)

    # writing ----------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The TOML document as plain dicts, lists, floats and strings."""
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION}
        if self.camera is not None:
            ov = {f.name: getattr(self.camera.intrinsics, f.name) for f in fields(IntrinsicsOverride)}
            if ov.get("D") is not None:
                ov["D"] = [float(x) for x in ov["D"]]
            out["camera"] = _finite({**ov, "depth_scale_m": self.camera.depth_scale_m})
        if self.extrinsics is not None:
            e = self.extrinsics
            out["extrinsics"] = _finite({
                "parent": e.parent, "child": e.child, "translation_m": _vec(e.transform.translation),
                "quaternion_xyzw": _vec(e.transform.quaternion_xyzw), "setup": e.setup or None,
                "method": e.method or None, "n_pairs": e.n_pairs, "rms_rotation_deg": e.rms_rotation_deg,
                "rms_translation_m": e.rms_translation_m,
            })  # fmt: skip
        if self.ft is not None:
            f = self.ft
            out["ft"] = _finite({
                "frame": f.frame, "bias_force_N": _vec(f.bias_force_N),
                "bias_torque_Nm": _vec(f.bias_torque_Nm),
                "mass_kg": float(f.mass_kg), "com_m": _vec(f.com_m), "n_segments": int(f.n_segments),
                "gravity_frame": f.gravity_frame, "gravity_m_s2": float(f.gravity_m_s2),
                "n_orientations": int(f.n_orientations), "condition_number": float(f.condition_number),
                "residual_force_N": float(f.residual_force_N),
                "residual_torque_Nm": float(f.residual_torque_Nm),
            })  # fmt: skip
        if self.crop is not None:
            c = self.crop
            cfg = {fl.name: getattr(c.config, fl.name) for fl in fields(CropConfig) if fl.name != "depth_scale_m"}
            out["crop"] = _finite({
                "frame": c.box.frame, "center_m": _vec(c.box.center_m),
                "half_extent_m": _vec(c.box.half_extent_m),
                **cfg,
            })  # fmt: skip
            if not c.exclude_fixture:
                out["crop"]["exclude_fixture"] = False
            if c.exclude:
                out["crop"]["exclude"] = [
                    {"center_m": _vec(e.center_m), "half_extent_m": _vec(e.half_extent_m)} for e in c.exclude
                ]
        if self.object is not None:
            o = self.object
            out["object"] = _finite({
                "parent": o.parent, "name": o.name or None, "translation_m": _vec(o.transform.translation),
                "quaternion_xyzw": _vec(o.transform.quaternion_xyzw), "fitness": o.fitness,
                "inlier_rmse_m": o.inlier_rmse_m,
            })  # fmt: skip
        return out

    def save(self, path: str | Path) -> Path:
        """Write the file atomically (:func:`virdo_est.files.atomic_write`: temp file in the same directory,
        fsync, ``os.replace``); returns the path."""
        import tomli_w

        from virdo_est.files import atomic_write

        return atomic_write(path, tomli_w.dumps(self.to_dict()))
