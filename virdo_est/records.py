"""The estimator's per-frame records, without torch: what a consumer of estimates (the replay's writer process,
the sinks, a notebook) needs to name and read them.

:class:`ShapeEstimate` (one frame's estimate, ``docs/interfaces.md``), :class:`EstimateStatus` (its outcome:
``flagged`` is every status but ``ok``), and the two status enums it carries from the stages that made it,
:class:`~virdo_est.infer.SolveStatus` (the latent solve) and :class:`~virdo_est.filter.FilterStatus` (the latent
filter); those modules import them from here. This module imports numpy only, so a process that unpickles
estimates needs no torch (checked by ``tests/virdo_est/test_records.py``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

__all__ = ["EstimateStatus", "FilterStatus", "ForceSource", "ShapeEstimate", "SolveStatus", "without_shape"]

ForceSource = Literal["measured", "held", "estimated", "none"]
"""Where a frame's force came from: measured, held from an earlier frame, estimated with c, or none yet (the
model's mean training force)."""


class SolveStatus(enum.Enum):
    """How a solve ended. ``ok`` ones carry a usable estimate."""

    CONVERGED = "converged"
    """The step (in the metric of the posterior information) or the cost change fell below tolerance."""
    MAX_ITERATIONS = "max_iterations"
    """The iteration budget ran out; the estimate is the best one seen."""
    NO_DATA = "no_data"
    """Too few finite observed points to constrain the latent."""
    NON_FINITE = "non_finite"
    """The residuals or the Jacobian became NaN/inf at the starting point."""
    DIVERGED = "diverged"
    """No step decreased the cost (damping ran away) or the cost became non-finite and could not recover."""

    @property
    def ok(self) -> bool:
        return self in (SolveStatus.CONVERGED, SolveStatus.MAX_ITERATIONS)


class FilterStatus(enum.Enum):
    """What the filter did with a frame's measurement."""

    INITIALISED = "initialised"
    """First usable measurement: the state was set to it."""
    FUSED = "fused"
    """Predicted and updated."""
    GATED = "gated"
    """The innovation failed the gate: predicted only, frame flagged."""
    SKIPPED = "skipped"
    """No usable measurement (NaN, not SPD, solver failure): predicted only."""
    RESET = "reset"
    """The state diverged or too many frames were gated: re-initialised to the measurement (new segment)."""
    UNINITIALISED = "uninitialised"
    """No usable measurement has arrived yet: no estimate."""


class EstimateStatus(enum.Enum):
    """The outcome of one frame."""

    OK = "ok"
    """Solved and fused (or solved, with the filter off)."""
    NO_POINTS = "no_points"
    """Too few usable points: the shape is the filter's prediction (or the last estimate)."""
    SOLVER_FAILED = "solver_failed"
    """The solve failed (non-finite, diverged): the shape is the prediction."""
    GATED = "gated"
    """The solve disagreed with the prediction beyond the gate: not fused, the shape is the prediction."""
    RESET = "reset"
    """The filter re-initialised on this frame's solve (track lost, or recovery after a divergence)."""
    NO_ESTIMATE = "no_estimate"
    """No estimate exists yet (the first frames failed): the shape is the nominal one."""
    SHAPE_NOT_CONVERGED = "shape_not_converged"
    """The latent is fine but the inverse deformation did not converge on every vertex within its iteration
    caps: the shape is the previous frame's (or the nominal one)."""
    OUT_OF_ENVELOPE = "out_of_envelope"
    """The solved code is outside the training codes' envelope (``GuardConfig.envelope_sigma``): not fused,
    the shape is the filter's prediction."""
    POOR_FIT = "poor_fit"
    """Too few of the frame's points fit the model's surface (``GuardConfig.min_inlier_fraction``): not
    fused, the shape is the filter's prediction."""
    FORCE_OUT_OF_RANGE = "force_out_of_range"
    """The force is outside the training reactions (``GuardConfig.force_range_factor``): not solved, the shape
    is the filter's prediction under the last in-range force."""


@dataclass(frozen=True)
class ShapeEstimate:
    """One frame's estimate (see ``docs/interfaces.md``).

    Arrays: ``latent`` (k,) and ``latent_cov`` (k, k) float64 — the estimate of c used for the shape (the
    filter's posterior, or the smoother's) and its covariance; ``force_N`` (3,) float64 newtons, object frame
    (the fixture's reaction, as used); ``vertices_m`` (V, 3) float64 metres, object frame — the deformed mesh
    (the model's nominal mesh mapped through ``deformed_positions``); ``faces`` (F, 3) int32;
    ``deflection_m`` (V, 3) float64 metres, object frame (deformed − nominal); ``tip_deflection_m`` (3,);
    ``max_deflection_m`` — the largest vertex deflection norm. ``residual`` — mean |s| over the frame's
    points at ``latent`` (normalised SDF units; × scale_m for metres); ``iterations`` — solver iterations.
    """

    t_ns: int
    status: EstimateStatus
    flagged: bool
    reason: str
    latent: np.ndarray
    latent_cov: np.ndarray
    force_N: np.ndarray  # noqa: N815 (the interface's name)
    vertices_m: np.ndarray
    faces: np.ndarray
    deflection_m: np.ndarray
    tip_deflection_m: np.ndarray
    max_deflection_m: float
    residual: float
    iterations: int
    measurement: np.ndarray | None = None
    """The solver's own estimate of c this frame (k,), before the filter; None when there was no solve."""
    measurement_cov: np.ndarray | None = None
    """Its Laplace covariance (k, k)."""
    solve_status: SolveStatus | None = None
    filter_status: FilterStatus | None = None
    force_source: ForceSource = "measured"
    """Where ``force_N`` came from."""
    num_points: int = 0
    """Points used by the solve (after filtering and subsampling)."""
    solve_time_s: float = 0.0
    """Wall time of the latent solve alone."""
    smoothed: bool = False
    """True for the estimates :meth:`Estimator.smooth` returns."""
    shape_converged: bool = True
    shape_iterations: int = 0
    """Newton iterations of the inverse deformation for this frame's mesh (the chord iterations plus those of
    the float64 fall-back): with ``iterations``, the frame's work, bounded by the config's caps."""
    shape_filled: int = 0
    """Mesh vertices where the inverse deformation did not converge and whose deflection is their converged
    neighbours' mean (``ShapeConfig.max_filled``); 0 for a frame whose every vertex converged."""
    envelope_distance: float = float("nan")
    """Distance of the solve's code from the training codes' mean in their (floored) stds; NaN without a solve
    or without training-code statistics."""
    inlier_fraction: float = float("nan")
    """Fraction of the solve's points within the robust loss's threshold at its code; NaN without a solve."""


def without_shape(est: ShapeEstimate) -> ShapeEstimate:
    """``est`` with empty ``vertices_m`` and ``deflection_m`` (every other field kept): what a long history holds."""
    empty = np.zeros((0, 3))
    return replace(est, vertices_m=empty, deflection_m=empty)
