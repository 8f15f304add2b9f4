# ruff: noqa: N815  (unit suffixes such as _N, _Nm are part of the documented field names)
"""F/T sensor bias and payload (mass, centre of mass) identification, and gravity compensation.

Static model, sensor frame S, ``R`` = orientation of S in the gravity frame G (``v_G = R @ v_S``), gravity
``g_G = [0, 0, -g]``, ``g_S = R.T @ g_G``:

    F = F0 + m g_S            tau = tau0 + c x (m g_S) = tau0 - [g_S]x (m c)

linear in x = [m, m c (3), F0 (3), tau0 (3)] (10 unknowns), solved by least squares over static segments at
several orientations. The contact wrench is ``measured - bias - payload gravity`` (sensor frame): the external
load transmitted through the tool.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError
from calibration.segments import StaticSegment, StaticSegmentConfig, find_static_segments

FloatArray = NDArray[np.float64]

STANDARD_GRAVITY = 9.80665


class FTCalibrationError(CalibrationError):
    """The F/T data do not identify the bias and payload (too few orientations, ill-conditioned)."""


@dataclass(frozen=True)
class FTCalibration:
    """Bias and payload of a force/torque sensor.

    ``bias_force_N`` (3,) and ``bias_torque_Nm`` (3,) in the sensor frame; ``mass_kg`` payload mass; ``com_m``
    (3,) payload centre of mass in the sensor frame, metres; ``frame`` the sensor frame id; ``gravity_frame``
    the frame in which gravity is ``[0, 0, -gravity_m_s2]``; ``n_segments`` static segments used;
    ``n_orientations`` distinct orientations among them; ``condition_number`` of the least-squares matrix;
    ``residual_force_N`` / ``residual_torque_Nm`` RMS fit residuals.
    """

    bias_force_N: FloatArray
    bias_torque_Nm: FloatArray
    mass_kg: float = 0.0
    com_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    frame: str = ""
    gravity_frame: str = ""
    gravity_m_s2: float = STANDARD_GRAVITY
    n_segments: int = 0
    n_orientations: int = 0
    condition_number: float = float("nan")
    residual_force_N: float = float("nan")
    residual_torque_Nm: float = float("nan")

    def __post_init__(self) -> None:
        for name in ("bias_force_N", "bias_torque_Nm", "com_m"):
            v = np.array(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise CalibrationError(f"ft.{name}: expected 3 finite numbers, got {v.ravel().tolist()}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if not np.isfinite(self.mass_kg) or self.mass_kg < 0:
            raise CalibrationError(f"ft.mass_kg: expected a finite number >= 0, got {self.mass_kg}")


def distinct_orientations(gravity_dirs: ArrayLike, *, min_angle_rad: float = np.deg2rad(15.0)) -> int:
    """Number of clusters of unit gravity directions (N, 3) more than ``min_angle_rad`` apart (greedy)."""
    G = np.asarray(gravity_dirs, dtype=np.float64).reshape(-1, 3)
    reps: list[FloatArray] = []
    cos_min = np.cos(min_angle_rad)
    for g in G / np.linalg.norm(G, axis=1, keepdims=True):
        if all(float(g @ r) < cos_min for r in reps):
            reps.append(g)
    return len(reps)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def identify_ft(
    rotations: Rotation,
    force: ArrayLike,
    torque: ArrayLike,
    *,
    frame: str = "",
    gravity_frame: str = "",
    gravity_m_s2: float = STANDARD_GRAVITY,
    min_orientations: int = 6,
    min_angle_rad: float = np.deg2rad(15.0),
    max_condition: float = 1e3,
    n_segments: int | None = None,
) -> FTCalibration:
    """Identify bias and payload from static wrenches at several orientations.

    ``rotations``: N orientations of the sensor in the gravity frame (scipy ``Rotation``);
    ``force`` (N, 3) N and ``torque`` (N, 3) N m: the mean static wrench at each, sensor frame.
    Needs ``min_orientations`` distinct gravity directions in the sensor frame (``min_angle_rad`` apart);
    otherwise :class:`FTCalibrationError`
    says how many more are needed.
    """
    F = np.asarray(force, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(torque, dtype=np.float64).reshape(-1, 3)
    n = len(F)
    if len(T) != n or len(rotations) != n:
        raise CalibrationError(f"identify_ft: {len(rotations)} rotations, {n} forces, {len(T)} torques (must match)")
    g_G = np.array([0.0, 0.0, -gravity_m_s2])
    g_S = rotations.inv().apply(np.tile(g_G, (n, 1))) if n else np.zeros((0, 3))
    k = distinct_orientations(g_S, min_angle_rad=min_angle_rad) if n else 0
    if k < min_orientations:
        raise FTCalibrationError(
            f"F/T calibration needs static segments at >= {min_orientations} distinct orientations, "
            f"found {k}: "
            f"record {min_orientations - k} more, with gravity along +-x, +-y and +-z of the sensor frame"
        )
    H = np.zeros((6 * n, 10))
    z = np.empty(6 * n)
    for i in range(n):
        h = H[6 * i : 6 * i + 6]
        h[:3, 0] = g_S[i]
        h[:3, 4:7] = np.eye(3)
        h[3:, 1:4] = -_skew(g_S[i])
        h[3:, 7:10] = np.eye(3)
        z[6 * i : 6 * i + 3] = F[i]
        z[6 * i + 3 : 6 * i + 6] = T[i]
    # scale columns so the condition number measures geometry, not units
    col = np.linalg.norm(H, axis=0)
    col[col == 0] = 1.0  # an unexcited unknown: its zero singular value makes the problem ill-conditioned
    Hs = H / col
    s = np.linalg.svd(Hs, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    if cond > max_condition:
        raise FTCalibrationError(
            f"F/T calibration is ill-conditioned (condition number {cond:.3g} > {max_condition:g}): the "
            f"{k} orientations do not span gravity; add segments with gravity along +-x, +-y and +-z "
            "of the sensor"
        )
    xs, *_ = np.linalg.lstsq(Hs, z, rcond=None)
    x = xs / col
    m = float(x[0])
    if m <= 1e-6:
        com = np.zeros(3)
        m = max(m, 0.0)
    else:
        com = x[1:4] / m
    r = (H @ x - z).reshape(n, 6)
    return FTCalibration(
        bias_force_N=x[4:7],
        bias_torque_Nm=x[7:10],
        mass_kg=m,
        com_m=com,
        frame=frame,
        gravity_frame=gravity_frame,
        gravity_m_s2=gravity_m_s2,
        n_segments=n if n_segments is None else n_segments,
        n_orientations=k,
        condition_number=cond,
        residual_force_N=float(np.sqrt(np.mean(r[:, :3] ** 2))),
        residual_torque_Nm=float(np.sqrt(np.mean(r[:, 3:] ** 2))),
    )


def identify_ft_from_segments(
    segments: Sequence[StaticSegment],
    *,
    frame: str = "",
    gravity_frame: str = "",
    gravity_m_s2: float = STANDARD_GRAVITY,
    min_orientations: int = 6,
    min_angle_rad: float = np.deg2rad(15.0),
    max_condition: float = 1e3,
) -> FTCalibration:
    """:func:`identify_ft` on static segments that carry their mean orientation (``segment.rotation``)."""
    rots = [s.rotation for s in segments if s.rotation is not None]
    if len(rots) != len(segments):
        raise CalibrationError("identify_ft_from_segments: every segment needs its orientation (rotation)")
    if not segments:
        raise FTCalibrationError(
            f"F/T calibration needs static segments at >= {min_orientations} distinct orientations, found 0: "
            f"record {min_orientations} more, with gravity along +-x, +-y and +-z of the sensor frame"
        )
    return identify_ft(
        Rotation.concatenate(rots),
        np.stack([s.mean_force_N for s in segments]),
        np.stack([s.mean_torque_Nm for s in segments]),
        frame=frame,
        gravity_frame=gravity_frame,
        gravity_m_s2=gravity_m_s2,
        min_orientations=min_orientations,
        min_angle_rad=min_angle_rad,
        max_condition=max_condition,
        n_segments=len(segments),
    )


@dataclass(frozen=True)
class ContactWrench:
    """The compensated contact wrench, sensor frame: ``force_N`` (3,) or (N, 3), ``torque_Nm`` likewise."""

    force_N: FloatArray
    torque_Nm: FloatArray
    frame: str = ""


class WrenchCompensator:
    """Applies an :class:`FTCalibration`: contact = measured - bias - payload gravity (sensor frame)."""

    def __init__(self, calibration: FTCalibration) -> None:
        self.calibration = calibration

    def gravity_in_sensor(self, R_gravity_sensor: ArrayLike | Rotation) -> FloatArray:
        """Gravity acceleration (3,) or (N, 3), sensor frame, m/s², at orientation(s) ``R_gravity_sensor``
        ((3, 3) / (N, 3, 3) matrix, or a Rotation)."""
        rot = (
            R_gravity_sensor
            if isinstance(R_gravity_sensor, Rotation)
            else Rotation.from_matrix(np.asarray(R_gravity_sensor, dtype=np.float64))
        )
        g = np.array([0.0, 0.0, -self.calibration.gravity_m_s2])
        return np.asarray(rot.inv().apply(g), dtype=np.float64)

    def contact_wrench(
        self, force: ArrayLike, torque: ArrayLike, R_gravity_sensor: ArrayLike | Rotation | None = None
    ) -> ContactWrench:
        """Contact wrench from a measured one: ``force`` (3,) / (N, 3) N, ``torque`` (3,) / (N, 3) N m,
        sensor frame; ``R_gravity_sensor`` the sensor orientation in the gravity frame (None only for a zero
        payload)."""
        c = self.calibration
        F = np.asarray(force, dtype=np.float64) - c.bias_force_N
        T = np.asarray(torque, dtype=np.float64) - c.bias_torque_Nm
        if F.shape[-1:] != (3,) or T.shape != F.shape:
            raise CalibrationError(f"wrench: force and torque must both be (3,) or (N, 3), got {F.shape}, {T.shape}")
        if c.mass_kg > 0:
            if R_gravity_sensor is None:
                raise CalibrationError(
                    f"payload compensation ({c.mass_kg:.3g} kg) needs the sensor orientation in frame "
                    f"{c.gravity_frame or 'of gravity'}"
                )
            w = c.mass_kg * self.gravity_in_sensor(R_gravity_sensor)
            F = F - w
            T = T - np.cross(c.com_m, w)
        return ContactWrench(F, T, c.frame)


def tare(
    stamps_ns: ArrayLike,
    force: ArrayLike,
    torque: ArrayLike,
    *,
    frame: str = "",
    config: StaticSegmentConfig | None = None,
) -> FTCalibration:
    """A bias-only calibration from the mean wrench over the first static stretch (the tool assumed unloaded).

    For rigs with no F/T calibration: the payload's weight is folded into the bias, which is right only while
    the sensor keeps the orientation it had during that stretch. Raises if no static stretch is found.
    """
    segs = find_static_segments(stamps_ns, force, torque, config=config)
    if not segs:
        raise CalibrationError(
            "tare: no static stretch in the wrench stream (the tool must rest unloaded for "
            f"{(config or StaticSegmentConfig()).min_duration_ns / 1e9:.2g} s somewhere)"
        )
    s = segs[0]
    return FTCalibration(bias_force_N=s.mean_force_N, bias_torque_Nm=s.mean_torque_Nm, frame=frame, n_segments=1)


def rebias(
    calibration: FTCalibration, R_gravity_sensor: ArrayLike | Rotation, force: ArrayLike, torque: ArrayLike
) -> FTCalibration:
    """Re-estimate the bias with mass and centre of mass held fixed, from one unloaded static wrench
    (``force`` (3,) N, ``torque`` (3,) N m, mean over a static stretch) at a known orientation
    (bias drift)."""
    comp = WrenchCompensator(
        FTCalibration(
            bias_force_N=np.zeros(3),
            bias_torque_Nm=np.zeros(3),
            mass_kg=calibration.mass_kg,
            com_m=calibration.com_m,
            gravity_m_s2=calibration.gravity_m_s2,
        )
    )
    w = comp.contact_wrench(force, torque, R_gravity_sensor)
    return replace(calibration, bias_force_N=w.force_N, bias_torque_Nm=w.torque_Nm)


@dataclass(frozen=True)
class FTLogCalibration:
    """Result of :func:`calibrate_ft_from_records`: the calibration, the static segments it used, and what was
    read (``n_samples`` wrench samples, ``n_without_tf`` of them outside the TF range and skipped)."""

    calibration: FTCalibration
    segments: tuple[StaticSegment, ...]
    n_samples: int
    n_without_tf: int


def calibrate_ft_from_records(
    wrenches: Iterable[Any],
    transforms: Iterable[Any],
    *,
    gravity_frame: str | None = None,
    sensor_frame: str | None = None,
    segment_config: StaticSegmentConfig | None = None,
    min_orientations: int = 6,
    gravity_m_s2: float = STANDARD_GRAVITY,
) -> FTLogCalibration:
    """F/T bias and payload from a recorded session: find the static segments, identify, report.

    ``wrenches``: records with ``header_stamp_ns``, ``force`` (3,) N, ``torque`` (3,) N m, ``frame_id`` (the
    sensor frame, unless ``sensor_frame`` is given); ``transforms``: TF records (see :class:`TFBuffer`).
    Gravity is ``-gravity_m_s2`` along -z of ``gravity_frame`` (default: the root of the sensor's TF tree).
    """
    from calibration.tf import TFBuffer

    buf = TFBuffer()
    for tr in transforms:
        buf.add(tr)
    stamps: list[int] = []
    forces: list[FloatArray] = []
    torques: list[FloatArray] = []
    frames: set[str] = set()
    for w in wrenches:
        stamps.append(int(w.header_stamp_ns))
        forces.append(np.asarray(w.force, dtype=np.float64))
        torques.append(np.asarray(w.torque, dtype=np.float64))
        frames.add(str(w.frame_id).strip("/"))
    if not stamps:
        raise CalibrationError("F/T calibration: the log has no wrench sample")
    if sensor_frame is None:
        named = sorted(f for f in frames if f)
        if len(named) != 1:
            raise CalibrationError(
                f"F/T calibration: the wrench samples name {len(named)} sensor frames "
                f"({', '.join(named) or 'none'}); give the sensor frame explicitly"
            )
        sensor_frame = named[0]
    sensor_frame = sensor_frame.strip("/")
    if sensor_frame not in buf.frames:
        raise CalibrationError(
            f"F/T calibration: sensor frame {sensor_frame!r} is not in the TF tree "
            f"(frames: {', '.join(sorted(buf.frames)) or 'none'})"
        )
    g_frame = (gravity_frame or buf.root_of(sensor_frame)).strip("/")
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    t = np.asarray(stamps, dtype=np.int64)[order]
    F = np.stack(forces)[order]
    T = np.stack(torques)[order]
    bounds = buf.time_bounds(g_frame, sensor_frame)
    keep = np.ones(len(t), dtype=bool) if bounds is None else (t >= bounds[0]) & (t <= bounds[1])
    n_skip = int((~keep).sum())
    if not keep.any():
        raise CalibrationError(
            f"F/T calibration: no wrench sample lies within the TF range of {g_frame} <- {sensor_frame}"
        )
    t, F, T = t[keep], F[keep], T[keep]
    rots, pos = buf.lookup_many(g_frame, sensor_frame, t)
    segs = find_static_segments(t, F, T, rotations=rots, positions=pos, config=segment_config)
    cal = identify_ft_from_segments(
        segs,
        frame=sensor_frame,
        gravity_frame=g_frame,
        gravity_m_s2=gravity_m_s2,
        min_orientations=min_orientations,
    )
    return FTLogCalibration(cal, tuple(segs), len(stamps), n_skip)
