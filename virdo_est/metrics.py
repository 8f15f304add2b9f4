"""Reconstruction metrics of the VIRDO paper's Table I, computed with KD-trees (never an N×N distance matrix).

All point arguments are ``(N, 3)`` arrays in the **normalised frame** (model space, see docs/interfaces.md)
unless a name ends in ``_m``; SDF values are in normalised units (negative inside). Metric forms at physical
scale follow the normalisation ``x_m = x_norm * scale_m + center_m``: a squared distance scales by
``scale_m²`` (``cd_m2``), a distance by ``scale_m`` (``l1_*_m``, ``correspondence_err_m``).

Chamfer distances (both return the *mean* of squared nearest-neighbour distances):

- :func:`chamfer_distance` — the paper's formula (Eq. of the deformation loss), bidirectional::

      CD(S1, S2) = 1/|S1| Σ_{x∈S1} min_{y∈S2} ‖x − y‖² + 1/|S2| Σ_{y∈S2} min_{x∈S1} ‖x − y‖²

  (the paper's typeset second sum runs over S1 by a typo; the intended, symmetric form is used).
- :func:`chamfer_one_sided` — the public notebook's variant (``chamferdist`` with its default
  ``bidirectional=False``, ground truth → reconstruction only). The notebook divides the sum by a fixed
  5,600 whatever the number of ground-truth points; here the sum is divided by the actual count (a true
  mean), so the value does not under-report on a split with fewer ground-truth points.

L1 (:func:`l1_sdf`): mean ``|s − s*|`` over on-surface query points (Ω₀, where ``s* == 0``) and over the
off-surface ones (Ω∖Ω₀) separately.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy.spatial import cKDTree

from virdo_est.errors import VirdoError

__all__ = [
    "MetricsError",
    "ShapeMetrics",
    "chamfer_distance",
    "chamfer_one_sided",
    "correspondence_error",
    "l1_sdf",
    "mean_metrics",
    "nearest_sq_dists",
    "shape_metrics",
]


class MetricsError(VirdoError):
    """A metric was given arrays of the wrong shape, non-finite values or an empty point set."""


def _points(name: str, a: np.ndarray, *, allow_empty: bool = False) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MetricsError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise MetricsError(f"{name}: the point set is empty")
    if not np.isfinite(arr).all():
        raise MetricsError(f"{name}: contains NaN or infinite coordinates")
    return arr


def nearest_sq_dists(src: np.ndarray, dst: np.ndarray, *, workers: int = 1) -> np.ndarray:
    """Squared distance from each point of ``src`` to its nearest neighbour in ``dst`` (KD-tree on ``dst``).

    Args:
        src: (N, 3) points, any float dtype, any (common) frame.
        dst: (M, 3) points in the same frame, M ≥ 1.
        workers: threads for the KD-tree query (scipy's ``workers``; -1 = all cores).

    Returns:
        (N,) float64 squared distances, in the squared unit of the inputs.
    """
    s = _points("src", src)
    d = _points("dst", dst)
    dist, _ = cKDTree(d).query(s, k=1, workers=workers)
    return np.asarray(dist, dtype=np.float64) ** 2


def chamfer_one_sided(gt: np.ndarray, recon: np.ndarray, *, workers: int = 1) -> float:
    """The notebook's one-sided Chamfer distance: mean over ``gt`` of the squared distance to ``recon``.

    Args:
        gt: (N, 3) ground-truth surface points, normalised frame.
        recon: (M, 3) points on the reconstructed surface, same frame.

    Returns:
        The mean squared distance (normalised units²), a Python float.
    """
    return float(nearest_sq_dists(gt, recon, workers=workers).mean())


def chamfer_distance(a: np.ndarray, b: np.ndarray, *, workers: int = 1) -> float:
    """The paper's bidirectional Chamfer distance (sum of the two mean squared nearest-neighbour distances).

    Args:
        a: (N, 3) points (e.g. the reconstruction), normalised frame.
        b: (M, 3) points (e.g. the ground truth), same frame.

    Returns:
        ``mean_a min_b ‖a − b‖² + mean_b min_a ‖a − b‖²`` (normalised units²), symmetric in ``a`` and ``b``.
    """
    return float(nearest_sq_dists(a, b, workers=workers).mean() + nearest_sq_dists(b, a, workers=workers).mean())


@dataclass(frozen=True)
class L1Result:
    """Mean absolute SDF errors, normalised units (multiply by ``scale_m`` for metres)."""

    surface: float
    """Mean ``|s − s*|`` over on-surface points (Ω₀); NaN when there are none."""
    off: float
    """Mean ``|s − s*|`` over off-surface points (Ω∖Ω₀); NaN when there are none."""


def l1_sdf(pred: np.ndarray, true: np.ndarray, on_surface: np.ndarray) -> L1Result:
    """Mean absolute SDF error on and off the surface.

    Args:
        pred: (P,) predicted SDF at the query points, normalised units.
        true: (P,) ground-truth SDF there (0 on the surface), normalised units.
        on_surface: (P,) bool, True where the point is on the surface (Ω₀).

    Returns:
        An :class:`L1Result`; a part with no points is NaN.
    """
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    t = np.asarray(true, dtype=np.float64).reshape(-1)
    m = np.asarray(on_surface).reshape(-1)
    if not (p.shape == t.shape == m.shape):
        raise MetricsError(
            f"l1_sdf: pred, true and on_surface must have the same length, got {p.shape}, {t.shape}, {m.shape}"
        )
    if m.dtype != np.bool_:
        raise MetricsError(f"l1_sdf: on_surface must be a bool array, got dtype {m.dtype}")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise MetricsError("l1_sdf: pred or true contains NaN or infinite values")
    err = np.abs(p - t)
    surface = float(err[m].mean()) if m.any() else math.nan
    off = float(err[~m].mean()) if (~m).any() else math.nan
    return L1Result(surface=surface, off=off)


def correspondence_error(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean Euclidean distance between corresponding points (row i of ``pred`` ↔ row i of ``true``).

    Args:
        pred: (S, 3) predicted positions, normalised frame (e.g. ``deformed_positions`` of the nominal nodes).
        true: (S, 3) true positions of the same nodes in the same order, same frame.

    Returns:
        The mean distance in normalised units (multiply by ``scale_m`` for metres).
    """
    p = _points("pred", pred)
    t = _points("true", true)
    if p.shape != t.shape:
        raise MetricsError(f"correspondence_error: pred {p.shape} and true {t.shape} differ in shape")
    return float(np.linalg.norm(p - t, axis=1).mean())


@dataclass(frozen=True)
class ShapeMetrics:
    """Table I metrics of one shape (or their mean over shapes). Unscaled (no ×10³).

    ``None`` means "not computed" (e.g. ``correspondence_err_m`` of a nominal shape) or, for the Chamfer
    values, that the reconstruction had no surface.
    """

    cd: float | None
    """Bidirectional mean squared Chamfer distance (the paper's), normalised units²."""
    cd_one_sided: float | None
    """One-sided GT → reconstruction mean squared Chamfer distance (the notebook's variant), normalised²."""
    cd_m2: float | None
    """``cd`` at physical scale, m² (``cd × scale_m²``)."""
    l1_surface: float
    """Mean |s − s*| over on-surface query points, normalised units."""
    l1_off: float
    """Mean |s − s*| over off-surface query points, normalised units."""
    l1_surface_m: float
    """``l1_surface × scale_m``, metres."""
    l1_off_m: float
    """``l1_off × scale_m``, metres."""
    correspondence_err_m: float | None = None
    """Mean ‖deformed_positions(nominal node) − true deformed node‖, metres (deformed shapes only)."""

    def to_dict(self, *, with_correspondence: bool | None = None) -> dict[str, float | None]:
        """The metrics as a plain dict (JSON-ready; NaN becomes ``None``).

        ``with_correspondence``: include ``correspondence_err_m`` (default: only when it is not ``None``).
        """
        out: dict[str, float | None] = {}
        for key, value in asdict(self).items():
            if key == "correspondence_err_m":
                keep = value is not None if with_correspondence is None else with_correspondence
                if not keep:
                    continue
            out[key] = None if value is None or (isinstance(value, float) and math.isnan(value)) else value
        return out


def shape_metrics(
    recon_points: np.ndarray | None,
    gt_points: np.ndarray,
    sdf_pred: np.ndarray,
    sdf_true: np.ndarray,
    on_surface: np.ndarray,
    *,
    scale_m: float,
    correspondence_norm: float | None = None,
    workers: int = 1,
) -> ShapeMetrics:
    """All Table I metrics of one shape.

    Args:
        recon_points: (M, 3) points on the reconstructed surface, normalised frame; ``None`` or empty when the
            reconstruction has no surface (then the Chamfer values are ``None``).
        gt_points: (N, 3) ground-truth surface points, normalised frame.
        sdf_pred: (P,) model SDF at the query points; ``sdf_true`` (P,) the ground truth there.
        on_surface: (P,) bool, True on the surface (Ω₀).
        scale_m: the object's normalisation scale, metres per normalised unit (> 0).
        correspondence_norm: the mean correspondence error in normalised units (see
            :func:`correspondence_error`), converted to metres here; ``None`` for a nominal shape.
    """
    if not (isinstance(scale_m, int | float) and math.isfinite(scale_m) and scale_m > 0):
        raise MetricsError(f"shape_metrics: scale_m must be a positive finite number, got {scale_m!r}")
    gt = _points("gt_points", gt_points)
    cd: float | None = None
    cd1: float | None = None
    if recon_points is not None and len(recon_points) > 0:
        rec = _points("recon_points", recon_points)
        d_rec = nearest_sq_dists(rec, gt, workers=workers).mean()
        d_gt = nearest_sq_dists(gt, rec, workers=workers).mean()
        cd = float(d_rec + d_gt)
        cd1 = float(d_gt)
    l1 = l1_sdf(sdf_pred, sdf_true, on_surface)
    s = float(scale_m)
    return ShapeMetrics(
        cd=cd,
        cd_one_sided=cd1,
        cd_m2=None if cd is None else cd * s * s,
        l1_surface=l1.surface,
        l1_off=l1.off,
        l1_surface_m=l1.surface * s,
        l1_off_m=l1.off * s,
        correspondence_err_m=None if correspondence_norm is None else float(correspondence_norm) * s,
    )


def mean_metrics(items: Sequence[ShapeMetrics]) -> ShapeMetrics:
    """The per-field mean over shapes (the paper averages per shape).

    ``None`` entries are left out of a field's mean; a field that is ``None`` everywhere stays ``None``; NaN
    propagates.
    """
    if not items:
        raise MetricsError("mean_metrics: no shapes to average")
    values: dict[str, float | None] = {}
    for f in fields(ShapeMetrics):
        col = [getattr(m, f.name) for m in items if getattr(m, f.name) is not None]
        values[f.name] = float(np.mean(col)) if col else None
    return ShapeMetrics(**values)  # type: ignore[arg-type]


def metrics_from_dict(d: Mapping[str, float | None]) -> ShapeMetrics:
    """Inverse of :meth:`ShapeMetrics.to_dict` (``None`` L1 values become NaN)."""
    names = {f.name for f in fields(ShapeMetrics)}
    unknown = set(d) - names
    if unknown:
        raise MetricsError(f"metrics_from_dict: unknown metric name(s) {sorted(unknown)}")
    vals = {k: d.get(k) for k in names}
    for k in ("l1_surface", "l1_off", "l1_surface_m", "l1_off_m"):
        if vals[k] is None:
            vals[k] = math.nan
    return ShapeMetrics(**vals)  # type: ignore[arg-type]
