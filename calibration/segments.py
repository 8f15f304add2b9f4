# ruff: noqa: N815  (unit suffixes such as _N, _Nm are part of the documented field names)
"""Automatic static-segment detection in a wrench stream (low wrench variation and low sensor motion)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StaticSegmentConfig:
    """Thresholds of the static-segment detector."""

    window_ns: int = 200_000_000
    """Length of the sliding window over which the wrench spread is measured (ns)."""
    min_duration_ns: int = 500_000_000
    """Shortest static stretch kept (ns), after trimming half a window at each end."""
    force_std_N: float = 0.15
    """Largest per-axis standard deviation of the force inside a window (N)."""
    torque_std_Nm: float = 0.015
    """Largest per-axis standard deviation of the torque inside a window (N m)."""
    max_rotation_rad: float = 0.01
    """Largest rotation of the sensor across a window (rad); used only when orientations are given."""
    max_translation_m: float = 0.002
    """Largest translation of the sensor across a window (m); used only when positions are given."""


@dataclass(frozen=True)
class StaticSegment:
    """A static stretch of a wrench stream: samples ``[start_index, stop_index)``, stamps in ns (same clock
    as the input), mean force (3,) N and torque (3,) N m in the sensor frame, and the mean sensor orientation
    (a scipy     ``Rotation`` of the sensor in the gravity frame) when orientations were given."""

    start_index: int
    stop_index: int
    start_ns: int
    stop_ns: int
    mean_force_N: FloatArray
    mean_torque_Nm: FloatArray
    rotation: Rotation | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples in the segment."""
        return self.stop_index - self.start_index


def _rolling_std(stamps: NDArray[np.int64], values: FloatArray, half_ns: int) -> FloatArray:
    """Per-sample, per-column std over the samples within ``half_ns`` of each stamp (cumulative sums)."""
    lo = np.searchsorted(stamps, stamps - half_ns, side="left")
    hi = np.searchsorted(stamps, stamps + half_ns, side="right")
    c1 = np.vstack([np.zeros((1, values.shape[1])), np.cumsum(values, axis=0)])
    c2 = np.vstack([np.zeros((1, values.shape[1])), np.cumsum(values * values, axis=0)])
    n = (hi - lo)[:, None].astype(np.float64)
    mean = (c1[hi] - c1[lo]) / n
    var = (c2[hi] - c2[lo]) / n - mean * mean
    return np.sqrt(np.maximum(var, 0.0))


def find_static_segments(
    stamps_ns: ArrayLike,
    force: ArrayLike,
    torque: ArrayLike,
    *,
    rotations: Rotation | None = None,
    positions: ArrayLike | None = None,
    config: StaticSegmentConfig | None = None,
) -> list[StaticSegment]:
    """Find the static stretches of a wrench stream.

    ``stamps_ns`` (N,) int ns, increasing; ``force`` (N, 3) N and ``torque`` (N, 3) N m in the sensor frame;
    ``rotations``: N orientations of the sensor in the gravity frame at the same stamps (optional; motion is
    then also checked and each segment gets its mean orientation); ``positions`` (N, 3) m (optional).
    """
    cfg = config or StaticSegmentConfig()
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    F = np.asarray(force, dtype=np.float64)
    T = np.asarray(torque, dtype=np.float64)
    n = len(t)
    if F.shape != (n, 3) or T.shape != (n, 3):
        raise CalibrationError(f"wrench: expected force and torque of shape ({n}, 3), got {F.shape} and {T.shape}")
    if n == 0:
        return []
    if np.any(np.diff(t) < 0):
        raise CalibrationError("wrench stamps must be non-decreasing")
    if rotations is not None and len(rotations) != n:
        raise CalibrationError(f"rotations: expected {n}, got {len(rotations)}")
    half = cfg.window_ns // 2
    static = np.all(_rolling_std(t, F, half) <= cfg.force_std_N, axis=1)
    static &= np.all(_rolling_std(t, T, half) <= cfg.torque_std_Nm, axis=1)
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right") - 1
    if rotations is not None:
        ang = (rotations[lo].inv() * rotations[hi]).magnitude()
        static &= np.asarray(ang) <= cfg.max_rotation_rad
    if positions is not None:
        P = np.asarray(positions, dtype=np.float64)
        if P.shape != (n, 3):
            raise CalibrationError(f"positions: expected shape ({n}, 3), got {P.shape}")
        static &= np.linalg.norm(P[hi] - P[lo], axis=1) <= cfg.max_translation_m
    # runs of True
    edges = np.diff(np.concatenate([[0], static.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    out: list[StaticSegment] = []
    for a, b in zip(starts, stops, strict=True):
        # trim half a window at each end: the window test smears the moving edges into the run
        a2 = int(np.searchsorted(t, t[a] + half, side="left"))
        b2 = int(np.searchsorted(t, t[b - 1] - half, side="right"))
        if b2 <= a2 or t[b2 - 1] - t[a2] < cfg.min_duration_ns:
            continue
        rot = rotations[a2:b2].mean() if rotations is not None else None
        out.append(
            StaticSegment(
                start_index=a2,
                stop_index=b2,
                start_ns=int(t[a2]),
                stop_ns=int(t[b2 - 1]),
                mean_force_N=F[a2:b2].mean(axis=0),
                mean_torque_Nm=T[a2:b2].mean(axis=0),
                rotation=rot,
            )
        )
    return out
