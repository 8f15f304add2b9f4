"""The Estimator: per-frame shape estimates of a deformable tool from partial clouds and the measured force.

Each frame: the observed points (metres, object frame) are normalised, filtered to finite points inside the
model's box and subsampled to a fixed size; the latent filter predicts c at the frame's time; the latent
solver (robust Levenberg–Marquardt by default, the paper's Adam as an option) starts from that prediction;
its estimate and Laplace covariance are fused by the filter (gated if the innovation is implausible); the
shape is the model's nominal mesh mapped through ``deformed_positions`` at the filtered c (fixed topology),
with per-vertex deflections in metres. Offline, :meth:`Estimator.smooth` runs the RTS smoother and
recomputes every frame's shape from the smoothed codes.

No F/T for a frame (``force_N`` None, non-finite, or above ``ForceConfig.saturation_N``): either hold the
last measured force (``missing="hold"``, the default) or estimate u jointly with c (``missing="estimate"``,
beyond the paper) under a Gaussian prior centred on the last measured force.

A failure never stops a run: an empty or NaN cloud, a failed solve, a gated measurement or a shape that did
not converge gives a *flagged* :class:`ShapeEstimate` (status and reason say why), carrying the filter's
prediction where there is one.

Guards (:class:`GuardConfig`) keep a frame inside the model's range: the solve is robust (Cauchy loss) and
bounded to a trust region around the prior; a frame whose code still lands outside the training codes'
envelope (``out_of_envelope``), whose points the model does not explain (``poor_fit``) or whose force is
outside the training reactions (``force_out_of_range``, not solved) is flagged, not fused, and its shape is
the filter's prediction; the mesh step's Newton iterations are capped (:class:`ShapeConfig`). Each frame
reports its work (``iterations``, ``shape_iterations``).

The notebook example (the README's; it runs as a test)::

    import numpy as np
    import virdo_est

    model = virdo_est.load_model()                                   # the default model in the package
    tool = model.objects[0]                                          # name, nominal mesh, normalisation
    est = virdo_est.Estimator(model, object=tool.name)
    cloud = tool.to_metres(tool.mesh_vertices)                       # stand-in: (N, 3) metres, object frame
    for i in range(5):
        shape = est.step(cloud, np.array([0.0, 0.0, -2.0]), t_ns=i * 33_333_333)  # force: newtons
    print(shape.status.value, f"tip deflection {1e3 * np.linalg.norm(shape.tip_deflection_m):.1f} mm")
    smoothed = est.smooth()                                          # offline: RTS-smoothed estimates
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from virdo_est.errors import ConfigError, VirdoError
from virdo_est.filter import FilterConfig, LatentFilter
from virdo_est.infer import (
    AdamConfig,
    AdamSolver,
    GaussNewtonSolver,
    HyperAffine,
    LatentPrior,
    LatentSolver,
    LevenbergMarquardtSolver,
    LMConfig,
    SolveResult,
    VirdoLatentProblem,
    best_start,
)
from virdo_est.meshing import SHAPE_MAX_EDGE_M, SHAPE_MAX_VERTICES, shape_mesh
from virdo_est.model import HypoParams, ObjectInfo, VirdoModel
from virdo_est.model.hyper import hypo_forward, hypo_forward_tangent
from virdo_est.records import EstimateStatus, FilterStatus, ForceSource, ShapeEstimate, without_shape

__all__ = [
    "EstimateStatus",
    "Estimator",
    "EstimatorConfig",
    "EstimatorFrame",
    "ForceConfig",
    "GuardConfig",
    "PointsConfig",
    "ShapeConfig",
    "ShapeEstimate",
    "SolverConfig",
    "latent_prior_from_dataset",
]


class EstimatorError(VirdoError):
    """Bad input to the Estimator (wrong array shape, unknown object, bad frame)."""


# ----------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PointsConfig:
    """How a frame's observed cloud becomes the solver's point set."""

    max_points: int = 300
    """Subsample the observed points to at most this many (fixed size: the solve cost is ~linear in it; 400
    gave the same CD on ``benchmarks/estimator.py`` at 1.3× the time)."""
    min_points: int = 20
    """Fewer usable points than this → no solve (status ``no_points``)."""
    box_margin: float = 1.3
    """Drop points outside ``[-margin, margin]³`` in the normalised frame (stray crop points)."""
    seed: int = 0
    """Seed of the per-frame subsampling (frame i uses ``seed + i``: runs are reproducible)."""

    def __post_init__(self) -> None:
        if self.max_points < 1 or self.min_points < 1:
            raise ConfigError(f"points config: max_points and min_points must be >= 1, got {self}")
        if not self.box_margin > 0:
            raise ConfigError(f"points config: box_margin must be > 0, got {self.box_margin}")


@dataclass(frozen=True)
class FreeSpaceConfig:
    """Optional free-space samples on the camera rays (needs ``camera_origin_m`` in :meth:`Estimator.step`)."""

    enabled: bool = False
    """Add one-sided residuals ``weight · min(s, 0)`` at points in front of the observed surface."""
    samples_per_point: int = 1
    """Free-space samples per (subsampled) observed point."""
    min_offset: float = 0.03
    """Nearest sample in front of the surface, normalised units (along the ray towards the camera)."""
    max_offset: float = 0.3
    """Farthest sample in front of the surface, normalised units."""
    weight: float = 1.0
    """Weight of a free-space residual relative to a surface residual."""

    def __post_init__(self) -> None:
        if self.samples_per_point < 1 or not 0 < self.min_offset < self.max_offset or not self.weight > 0:
            raise ConfigError(f"free-space config: need samples >= 1, 0 < min < max offset, weight > 0: {self}")


@dataclass(frozen=True)
class SolverConfig:
    """The latent solve of each frame."""

    method: Literal["lm", "gauss_newton", "adam"] = "lm"
    """``lm`` (robust Levenberg–Marquardt), ``gauss_newton``, or ``adam`` (the paper's baseline)."""
    lm: LMConfig = field(default_factory=lambda: LMConfig(robust="cauchy", step_tolerance=1.0, cost_tolerance=0.5))
    """Settings of the LM / Gauss–Newton solvers: ``LMConfig``'s defaults with tighter tolerances (step 1, cost 0.5
    instead of 4 / 2: a warm-started solve that stops ~2 std short of each frame's optimum lags a moving load). On the
    user tools' sessions (``benchmarks/solve_variants.py``, models trained with the node term) the fork's tip error
    over five training seeds went 15.6 / 23.5 / 20.9 / 14.4 / 17.2 → 13.7 / 21.6 / 20.9 / 12.9 / 16.7 % (0.1 / 0.05:
    13.0 / 19.9 / 20.5 / 11.6 / 16.0 %), the blade's 4.3 → 4.2 % (either); on the built-in tools
    (``benchmarks/estimator.py``) the filtered tip error 1.48 → 1.42 mm (0.1 / 0.05: 1.40), the solve 3.3 → 4.9 ms
    (9.9); a replay of the built-in spatula session (``benchmarks/session.py --frames 300``) 3.10 → 2.83× real time
    with outputs (2.48×), the same accuracy. And the Cauchy loss, as its influence falls
    off for far points (fingers, table, clutter) where Huber's stays constant. Measured with the shipped (linear-head)
    model on held-out sequences (``benchmarks/estimator_guards.py --frames 60``): with 30 % such points (``--objects
    spatula,slotted_turner,pole --outliers 0.3 --variants guarded,huber``) Cauchy took a median of 2–3 linearisations
    and mesh iterations a frame against Huber's 4–7, with tip errors 1.35 / 1.81 / 1.58 mm against 1.52 / 1.79 / 1.97
    (CD ×10³ 0.29 / 0.38 / 0.08 with both); on clean clouds of the six tools Huber is a little better (mean CD ×10³
    0.228 against 0.232, tip error 1.32 against 1.41 mm). A model frame of ``tests/virdo_est/test_estimator_guards.py``
    moves 0.006 mm with 30 % outliers under Cauchy, 0.23 mm under Huber. (With the former paper-head model the outlier
    sequences gave CD 0.31 / 0.41 / 0.14 against Huber's 0.36 / 0.45 / 0.17.) The configured noise scale is
    ``noise_sigma`` in normalised units (0.6–1.05 mm on these tools; the first frame's σ and the upper bound of the
    adapted one, ``noise_adapt``): with the former model ``noise_m`` 0.5 or 1.0 mm for every tool gave mean CDs 0.286 /
    0.287 against 0.279 on four of them (``--objects spatula,slotted_turner,pole,spoon --variants
    guarded,noise0.5,noise1.0``)."""
    adam: AdamConfig = field(default_factory=AdamConfig)
    """Settings of the Adam baseline."""
    warm_start: Literal["filter", "previous", "cold"] = "filter"
    """Start each solve from the filter's prediction, the previous frame's estimate, or cold (the prior mean
    for LM; N(0, init_std²) for Adam)."""
    prior_mean: float | tuple[float, ...] | None = None
    """Mean of the Gaussian prior on c: one value for every component, or k values; None: the object's
    training codes' mean recorded in the model file (``ObjectInfo.code_mean``), or 0 for a model file without
    it (see also :func:`latent_prior_from_dataset`)."""
    prior_std: float | tuple[float, ...] | None = None
    """Std of that prior (latent units), one or k values; it keeps unobservable directions of c bounded.
    None: ``prior_inflate`` × the training codes' std (at least ``prior_floor``) from the model file, or 2.0
    for a model file without it."""
    prior_inflate: float = 1.0
    """See ``prior_std``. Chosen on training BCs (``benchmarks/estimator.py --split train``, six tools: warm CD
    ×10³ 0.380 at 0.5, 0.373 at 0.7, 0.357 at 1); on held-out BCs of three tools 1.5, 3 and 6 were worse (0.201,
    0.215, 0.246 against 0.192 at 1): the training codes' own spread is the right width."""
    prior_floor: float = 0.02
    """See ``prior_std``."""
    free_space: FreeSpaceConfig = field(default_factory=FreeSpaceConfig)
    """Free-space residuals along the camera rays."""
    warm_max_iterations: int | None = None
    """LM / Gauss–Newton iterations of a solve started from the filter's prediction or the previous frame (None:
    ``lm.max_iterations``). 4 gave the same deflection error as 10 on replays of simulated sessions, 25 % faster,
    but on the benchmark's partial-view sequences it let the filtered estimate drift on two tools (CD ×10³
    0.29 → 2.6 on the spatula), so the default keeps the full count."""

    noise_m: float | None = None
    """The residual noise scale σ of the LM solve (its robust loss's unit) in metres, converted with the object's
    ``scale_m``; None: ``lm.noise_sigma`` (normalised units) as it is."""

    cold_starts: Literal["training_codes", "prior_mean"] = "training_codes"
    """Where a cold solve (the first frame, a re-anchor) starts. ``training_codes``: at whichever of the prior
    mean and the object's training codes (``ObjectInfo.code_samples``, recorded by ``train``) explains the
    frame's points best (lowest robust cost, one residual evaluation each), so that a tool with several ends
    starts in the right end's basin; a model file without them starts at the prior mean. ``prior_mean``: always
    there. Measured on a three-tined fork's session (``benchmarks/session_oracle.py``, cold solves to the whole
    true surface): from the prior mean the solve ended in another tine's basin on some frames (69 % peak error
    at a training load whose own code gives 15 %)."""

    reanchor_every: int | None = 10
    """Every this many warm-started frames, solve the frame cold as well (from ``cold_starts``) and keep the
    result of lower cost: a warm start can hold the estimate in a worse local minimum after the load changes
    (measured on the pole: CD ×10³ 0.27 warm against 0.17 cold). None: never on a schedule."""
    reanchor_residual_ratio: float | None = 1.5
    """… and whenever a warm solve's residual exceeds this × the running mean of the recent residuals.
    None: never on the residual."""

    noise_adapt: float | None = None
    """Weigh the points by the stream's own residual scale (off by default: measured, not adopted): each LM /
    Gauss–Newton solve weighs them as noise σ = ``noise_adapt`` × the median of the residual scales fitted by the
    last ``noise_window`` accepted solves (``SolveResult.noise_sigma``, the robust σ̂ of
    ``LMConfig.covariance_scale="estimate"``), at most the configured σ (``lm.noise_sigma`` or ``noise_m``: the
    first frame's) and at least ``noise_floor_rel`` × it (``LMConfig.data_weight`` = (configured / σ)²); the
    robust loss's threshold stays at the configured σ. None: the configured σ throughout.

    σ sets how much the points weigh against the prior on c. On the user-tool sessions of ``benchmarks/user_tools.py``
    the fitted σ̂ is 0.02–0.2 mm against the configured 0.6–0.8 mm, yet weighing the points by it is no better overall
    (``python benchmarks/solve_variants.py --model M --log SESSION``, rows ``noise_adapt 2``; tip errors with the
    configured σ, then floors 0.02 / 0.1 / 0.25): fork seeds 300, 1, 2 23 → 19 / 19 / 19 %, 27 → 28 / 27 / 24 %, 20 → 24
    / 24 / 24 %, a ``--blends 4`` model 25 → – / 22 / 24 %; blade seeds 300, 1 18.0 → 18.9 % and 10.5 → 11.0 % at every
    floor; spatula seeds 300, 1, 2 4.3 → 4.4 %, 4.5 → 8.6 / 8.2 / 5.7 %, 2.4 → 6.5 / 5.1 / 3.8 %; for 2–6× the LM
    iterations (at a weight of 200 the solve ran into its iteration cap). The residuals at the solution are not
    independent noise: the model's own misfit is spatially correlated, so 1/σ̂² per point overstates what the points
    know. On the built-in tools (``benchmarks/estimator.py --model default --dataset D --frames 45 --noise-adapt 2``)
    the pipeline (d) read CD ×10³ 0.189 → 0.197, tip 1.48 → 1.42 mm, the oracle 0.172 → 0.172, 1.16 → 1.23 mm. The
    first form of this (commit 2a7f641) shrank the robust threshold with σ as well: alike on the sessions, but on
    noise-free points it ignored every point the model does not fit to the floor (the oracle's CD 0.294, tip 3.00
    mm)."""
    noise_window: int = 15
    """See ``noise_adapt``."""
    noise_floor_rel: float = 0.02
    """See ``noise_adapt``."""

    def prior_std_of(self, code_std: np.ndarray) -> np.ndarray:
        """The prior's std on c from the training codes' std: ``prior_inflate`` × it, at least ``prior_floor``."""
        return np.maximum(self.prior_inflate * np.asarray(code_std, np.float64), self.prior_floor)

    def __post_init__(self) -> None:
        if self.noise_adapt is not None and not (math.isfinite(self.noise_adapt) and self.noise_adapt > 0):
            raise ConfigError(f"solver config: noise_adapt must be > 0 or None, got {self.noise_adapt}")
        if self.noise_window < 1:
            raise ConfigError(f"solver config: noise_window must be >= 1, got {self.noise_window}")
        if not 0 < self.noise_floor_rel <= 1:
            raise ConfigError(f"solver config: noise_floor_rel must be in (0, 1], got {self.noise_floor_rel}")
        if self.reanchor_every is not None and self.reanchor_every < 1:
            raise ConfigError(f"solver config: reanchor_every must be >= 1 or None, got {self.reanchor_every}")
        if self.reanchor_residual_ratio is not None and not self.reanchor_residual_ratio > 1:
            raise ConfigError(
                f"solver config: reanchor_residual_ratio must be > 1 or None, got {self.reanchor_residual_ratio}"
            )
        if self.noise_m is not None and not (math.isfinite(self.noise_m) and self.noise_m > 0):
            raise ConfigError(f"solver config: noise_m must be > 0 metres or None, got {self.noise_m}")
        if self.warm_max_iterations is not None and self.warm_max_iterations < 1:
            raise ConfigError(f"solver config: warm_max_iterations must be >= 1, got {self.warm_max_iterations}")
        if self.cold_starts not in ("training_codes", "prior_mean"):
            raise ConfigError(f"solver config: cold_starts must be training_codes|prior_mean, got {self.cold_starts!r}")
        if self.method not in ("lm", "gauss_newton", "adam"):
            raise ConfigError(f"solver config: method must be lm|gauss_newton|adam, got {self.method!r}")
        if self.warm_start not in ("filter", "previous", "cold"):
            raise ConfigError(f"solver config: warm_start must be filter|previous|cold, got {self.warm_start!r}")
        if self.prior_std is not None:
            std = np.atleast_1d(np.asarray(self.prior_std, dtype=np.float64))
            if not (np.all(np.isfinite(std)) and np.all(std > 0)):
                raise ConfigError(f"solver config: prior_std must be > 0, got {self.prior_std}")
        if self.prior_mean is not None and not np.all(
            np.isfinite(np.atleast_1d(np.asarray(self.prior_mean, dtype=np.float64)))
        ):
            raise ConfigError(f"solver config: prior_mean must be finite, got {self.prior_mean}")
        if not (self.prior_inflate > 0 and self.prior_floor > 0):
            raise ConfigError(f"solver config: prior_inflate and prior_floor must be > 0, got {self}")


@dataclass(frozen=True)
class ForceConfig:
    """The no-F/T policy and the force prior of a joint estimate."""

    missing: Literal["hold", "estimate"] = "hold"
    """A frame without a usable force: ``hold`` the last measured one, or ``estimate`` u jointly with c."""
    saturation_N: float = math.inf  # noqa: N815 (unit suffix)
    """A force with a larger norm (N) counts as missing (a saturated sensor)."""
    estimate_prior_std_N: float = 5.0  # noqa: N815 (unit suffix)
    """Joint estimate: std (N) of the Gaussian prior on u around the last measured force (or the model's
    mean training force before any measurement)."""
    untrained_direction_rel: float | None = 0.05
    """Drop the part of a measured force along directions the model was never trained on: those where the
    training reactions' RMS (the model file's ``reaction_moment_N2``; without it, an axis whose training range is
    nil) is below this fraction of the largest. The deformation there is whatever the network's initialisation
    and training left (the linear head's J column along it is never fitted): on a blade whose loads all lie in
    the x–z plane, F/T noise along y (0.02–0.05 N) gave a 70 % tip error, 17 % with it dropped. None: use the
    force as measured."""

    def __post_init__(self) -> None:
        if self.untrained_direction_rel is not None and not 0 < self.untrained_direction_rel < 1:
            raise ConfigError(f"force config: untrained_direction_rel must be in (0, 1) or None, got "
                              f"{self.untrained_direction_rel!r}")
        if self.missing not in ("hold", "estimate"):
            raise ConfigError(f"force config: missing must be hold|estimate, got {self.missing!r}")
        if not self.saturation_N > 0 or not self.estimate_prior_std_N > 0:
            raise ConfigError(f"force config: saturation_N and estimate_prior_std_N must be > 0: {self}")


@dataclass(frozen=True)
class ShapeConfig:
    """How the per-frame mesh and deflections are computed."""

    max_vertices: int | None = SHAPE_MAX_VERTICES
    """Decimate the model's nominal mesh (open3d quadric decimation) to about this many vertices, then split
    every edge longer than ``max_edge_m`` (trimesh), for the per-frame shape; None keeps the model's mesh. The
    cost of a frame's shape and of writing it is linear in the vertex count. Quadric decimation alone spends few
    vertices on flat regions, and a flat blade then bends across long triangles (at 1200 vertices the ruler's CD
    ×10³ on ``benchmarks/estimator.py`` doubled, 0.16 → 0.33); with the long edges split again the deformed
    meshes of the built-in tools are within the sampling noise of the full ones (Chamfer ×10³ 0.011–0.045 against
    0.011–0.044 between two samplings of one mesh) at 650–2400 vertices instead of 2000–4800."""
    max_edge_m: float = SHAPE_MAX_EDGE_M
    """See ``max_vertices`` (metres, object frame)."""
    tip_vertex: int | None = None
    """Index of the model's nominal-mesh vertex reported as the tip (mapped to the nearest vertex of the
    decimated mesh); None: the vertex farthest from the object-frame origin (the grasp point of the built-in
    tools, whose handle starts at x = 0)."""
    tol: float = 2e-4
    """Tolerance of the inverse deformation (normalised units: 20–40 µm on the built-in tools, far below the
    depth noise and the estimates' own error; 5e-5 took 1.25× the Newton steps, 1e-5 2.2×)."""
    max_iter: int = 15
    """Chord-Newton iterations of a frame's inverse deformation (float32, the Jacobian reused while it
    contracts). Started from the previous frame's vertices it needs 1–2 on the built-in tools' held-out sequences
    with the shipped model (at most 2 in 360 frames; 7 with the former paper-head model)."""
    fallback_max_iter: int = 2
    """Newton iterations of the model's damped float64 ``deformed_positions`` where the chord iterations did not
    converge: on the vertices still above ``tol`` only, started where the chord iterations left them (each
    iteration costs about ten chord iterations of those vertices: up to nine step-halving evaluations). Until
    2026-12-23 it restarted every vertex from p − D(p): on a replayed blade 7 of 150 frames were then flagged for
    one or two vertices of ~1000 at 1.5–2.4× the tolerance (30–50 µm; a root next to a ReLU kink of D, where the
    chord steps cycle); now none. Where that does not converge either, the frame's shape is the previous frame's
    (or the nominal one) with status ``shape_not_converged``: no code makes a frame's mesh cost more than these
    caps. Measured (with the former restart) with the shipped (linear-head) model from a cold start
    (``benchmarks/estimator_guards.py --objects spatula,pole --frames 10 --variants guarded --mesh-codes``,
    6 codes each at 10 / 30 / 100 / 500 training-code stds): these caps
    converged on 6 / 5 / 2 / 0 (spatula) and 6 / 6 / 1 / 0 (pole) codes in at most 0.15 s; the former 30 + 30
    on 6 / 6 / 3 / 0 and 6 / 6 / 2 / 0, but at 100–500 σ it ran 32–33 iterations, 0.85–4.7 s a frame (the
    former paper-head model: up to 7.6 s). Codes farther than ``GuardConfig.envelope_sigma`` (25) are flagged
    before they reach the mesh."""
    max_filled: float = 0.01
    """Where the inverse deformation leaves at most this fraction of the mesh's vertices (at least one) above
    ``tol`` after both solvers, those vertices are filled — each gets the mean deflection of its converged
    neighbours on the mesh (rings outwards until one has some) — and the frame's shape stands, with the count in
    ``ShapeEstimate.shape_filled``; more, and the frame is ``shape_not_converged``. On a replayed three-tined fork
    (a model whose D kinks at the tines' square ends) 36 of 150 frames were flagged for 1–20 of the mesh's 760
    vertices, nearly all on the tine ends' edges, at 1–50× the tolerance, each frame's whole shape then the previous
    frame's; with the fill, 3 (those with more than 7). 0 = flag every such frame."""
    marching_cubes_resolution: int = 96
    """Grid resolution of :meth:`Estimator.marching_cubes_mesh` (on request only)."""

    def __post_init__(self) -> None:
        if self.fallback_max_iter < 0:
            raise ConfigError(f"shape config: fallback_max_iter must be >= 0, got {self.fallback_max_iter}")
        if not 0 <= self.max_filled < 0.5:
            raise ConfigError(f"shape config: max_filled must be in [0, 0.5), got {self.max_filled}")
        if not self.tol > 0 or self.max_iter < 1 or self.marching_cubes_resolution < 8:
            raise ConfigError(f"shape config: tol > 0, max_iter >= 1, marching_cubes_resolution >= 8: {self}")
        if not self.max_edge_m > 0:
            raise ConfigError(f"shape config: max_edge_m must be > 0, got {self.max_edge_m}")
        if self.max_vertices is not None and self.max_vertices < 4:
            raise ConfigError(f"shape config: max_vertices must be >= 4 or None, got {self.max_vertices}")


@dataclass(frozen=True)
class GuardConfig:
    """What keeps a frame's estimate inside the model's range: the robust solve's trust region, and the checks
    that flag a frame (not fused into the filter; the shape falls back to the filter's prediction) whose code
    left the training envelope, whose cloud the model does not explain, or whose force the model never saw.

    The envelope is the object's training codes (``ObjectInfo.code_mean`` / ``code_std``); the force range is
    its training reactions (``reaction_lo_N`` / ``reaction_hi_N`` / ``reaction_max_N``). A model file without
    them gets no such check.
    """

    trust_radius: float | None = 30.0
    """Bound every solver iterate to this many prior standard deviations (Mahalanobis) around the prior mean
    (``LMConfig.trust_radius``): no cloud can drag the code hundreds of σ away (issue 14's user tool reached
    ±50 with training stds of 0.1, 500 σ). Above ``envelope_sigma``, so that a code held at the bound is
    flagged. None: unbounded."""
    envelope_sigma: float | None = 25.0
    """Flag a frame (``out_of_envelope``) whose solved code is farther than this from the training codes'
    mean, in their standard deviations (Mahalanobis, each std floored as below). None: no check. Set above
    what good frames reach: on held-out sequences of the six built-in tools (60 frames each, the clouds of
    ``benchmarks/estimator.py``) the shipped linear-head model's codes reached 2.9–6.8 σ; with the former
    paper-head model 3.1–5.9 σ on four tools, 13.4 on the pole and 19.3 on the slotted turner, whose held-out
    loads that model fitted best with codes off the training distribution (CD ×10³ 0.68 against 1.80 with the
    true contact's code on one such frame): a tighter envelope would flag frames a model explains well."""
    envelope_std_floor: float = 0.02
    """Floor on each training-code std of that distance (latent units; as ``SolverConfig.prior_floor``)…"""
    envelope_std_rel_floor: float = 0.25
    """… and on this fraction of their mean std (a feature that barely varied in training is not a 1e-6
    wide envelope)."""
    min_inlier_fraction: float | None = 0.3
    """Flag a frame (``poor_fit``) where fewer of the solve's points than this fit the surface within the
    robust loss's threshold (``LMConfig.robust_scale`` σ): a cloud the model does not explain (another
    object, a wrong crop). None: no check. Measured on held-out sequences with the shipped (linear-head) model:
    clean clouds 0.52 at the least (5th percentile 0.59 on the slotted turner, ≥ 0.76 on the others); with
    30 % gross outliers 0.37 at the least; clouds of another built-in tool 0.19 (the pole given the spatula's)
    and 0.27 (the spoon given the paddle's), flagged, to 0.41–0.94 for tools of similar shape (the spatula
    given the pole's, the slotted turner given the spatula's), whose codes stayed within 14 σ. (The former
    paper-head model: clean ≥ 0.70, 30 % outliers ≥ 0.53, other tools 0.31–0.99.)"""
    force_check: bool = True
    """Flag a frame (``force_out_of_range``) whose force is outside the training range; it is not solved and
    its shape is the filter's prediction under the last in-range force (the nominal shape before any)."""
    force_range_factor: float | None = None
    """How far beyond the training reactions a force may go, as a multiple of that range: the per-axis range
    [lo, hi] is widened on each side by ``(factor − 1 + force_margin) × reaction_max_N + force_margin_N`` and
    |u| may reach ``reaction_max_N`` plus the same. None: 1 for the paper's deformation head (D is a ReLU
    network of u: it does not extrapolate) and 3 for a head linear in u (``model.config.deform_head ==
    "linear"``)."""
    force_margin: float = 0.1
    """See ``force_range_factor`` (fraction of ``reaction_max_N``)."""
    force_margin_N: float = 0.15  # noqa: N815 (unit suffix)
    """See ``force_range_factor`` (newtons: 3× the F/T noise of a typical sensor, 0.05 N)."""

    def __post_init__(self) -> None:
        for name in ("trust_radius", "envelope_sigma", "force_range_factor"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and v > 0):
                raise ConfigError(f"guard config: {name} must be > 0 or None, got {v!r}")
        if self.force_range_factor is not None and self.force_range_factor < 1:
            raise ConfigError(f"guard config: force_range_factor must be >= 1, got {self.force_range_factor}")
        if self.min_inlier_fraction is not None and not 0 < self.min_inlier_fraction <= 1:
            raise ConfigError(f"guard config: min_inlier_fraction must be in (0, 1], got {self.min_inlier_fraction}")
        if not (self.envelope_std_floor > 0 and self.envelope_std_rel_floor >= 0):
            raise ConfigError(f"guard config: envelope_std_floor > 0 and envelope_std_rel_floor >= 0: {self}")
        if not (self.force_margin >= 0 and self.force_margin_N >= 0):
            raise ConfigError(f"guard config: force_margin and force_margin_N must be >= 0: {self}")


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything the Estimator does per frame, one nested dataclass per stage."""

    points: PointsConfig = field(default_factory=PointsConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    force: ForceConfig = field(default_factory=ForceConfig)
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    guard: GuardConfig = field(default_factory=GuardConfig)
    keep_shapes: bool = True
    """Whether the history (``estimates``, the smoother's input) keeps each frame's vertex and deflection arrays
    (2 × V × 3 float64: 66 kB a frame for the spatula's 1373 vertices). False keeps every other field of each
    estimate, with empty ``vertices_m`` / ``deflection_m``; ``step`` still returns the full estimate, and
    smoothing recomputes every shape. The replay session runs this way (with its consumers keeping only what
    each needs, its peak RSS grew by 16 kB a frame instead of 64 kB)."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready nested dict of the resolved config (saved next to outputs)."""
        import dataclasses

        def conv(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return str(v)
            return v

        def walk(d: Any) -> Any:
            if isinstance(d, dict):
                return {k: walk(v) for k, v in d.items()}
            return conv(d)

        return walk(dataclasses.asdict(self))


# ----------------------------------------------------------------------------------------------- records
# ShapeEstimate, EstimateStatus and the solve / filter statuses live in virdo_est.records (no torch); imported
# above and re-exported here.


@dataclass(frozen=True)
class EstimatorFrame:
    """One input frame for :meth:`Estimator.run`: ``points_m`` (N, 3) metres, object frame; ``force_N`` (3,)
    newtons, object frame, or None; ``t_ns`` int nanoseconds; optional camera origin (3,) metres, object
    frame (for free-space samples)."""

    points_m: np.ndarray
    force_N: np.ndarray | None  # noqa: N815 (the interface's name)
    t_ns: int
    camera_origin_m: np.ndarray | None = None


@dataclass
class _FrameWork:
    """One frame on its way through :meth:`Estimator.step`: what each step found, for the next ones."""

    t_ns: int
    x: np.ndarray  # (n, 3) normalised, the solver's subsample
    free: np.ndarray | None  # free-space samples
    force: np.ndarray | None  # the force the shape uses (N); None: to be estimated, or none in range yet
    source: ForceSource
    res: SolveResult | None = None  # the solve's result (None: no solve, or it raised)
    prob: VirdoLatentProblem | None = None
    solve_time: float = 0.0
    why: str = ""  # why there is no usable solve
    guard: tuple[EstimateStatus, str] | None = None  # a frame not to be fused: why
    nominal: bool = False  # a force out of range and none in range before: the nominal shape
    ok: bool = False  # the solve is fused
    envelope_distance: float = float("nan")
    inlier_fraction: float = float("nan")
    fstatus: FilterStatus | None = None
    nis: float = float("nan")
    c: np.ndarray | None = None  # the code the shape uses, and its covariance
    cov: np.ndarray | None = None


@dataclass
class _FrameRecord:
    t_ns: int
    points: np.ndarray  # (n, 3) normalised, the solver's subsample
    force: np.ndarray | None  # the force the frame's shape uses (N)
    force_source: ForceSource
    estimate: ShapeEstimate


# ----------------------------------------------------------------------------------------------- estimator


class Estimator:
    """Warm-started latent inference + latent filter for one object of a :class:`VirdoModel`.

    ``Estimator(model, object=NAME, config=EstimatorConfig())``; ``step(points_m, force_N, t_ns)`` →
    :class:`ShapeEstimate`; ``run(frames)`` → list; ``smooth()`` → the RTS-smoothed list (offline).
    """

    def __init__(self, model: VirdoModel, *, object: str, config: EstimatorConfig | None = None) -> None:
        if not isinstance(model, VirdoModel):
            raise EstimatorError(f"Estimator needs a VirdoModel, got {type(model).__name__}")
        self.model = model.eval()
        self.config = config or EstimatorConfig()
        try:
            self.obj_idx = model.object_index(object)
        except ConfigError as exc:
            raise EstimatorError(str(exc)) from None
        self.info: ObjectInfo = model.objects[self.obj_idx]
        self.k = model.config.contact_dim
        if model.linear_head and self.config.force.missing == "estimate":
            raise EstimatorError("force.missing = 'estimate' (the force estimated jointly with c) needs the paper "
                                 "deformation head; this model has the linear head: use missing = 'hold'")
        with torch.no_grad():
            self.theta_o: HypoParams = model.object_params([self.obj_idx]).detach()
            self._affine = HyperAffine.of(model, self.obj_idx)  # Ψ_d's first layers, affine in (c, u)
        full = np.asarray(self.info.mesh_vertices, dtype=np.float32)
        sc = self.config.shape
        self.shape_mesh_source: Literal["model file", "computed"] = "computed"
        """Where the per-frame mesh came from: the model file (``ObjectInfo.shape_vertices``, made by ``train``
        with these ``ShapeConfig`` settings) or decimated here."""
        stored_v, stored_f = self.info.shape_vertices, self.info.shape_faces  # (ObjectInfo keeps them together)
        if self.info.shape_params == (sc.max_vertices, float(sc.max_edge_m)) and stored_v is not None \
                and stored_f is not None:
            self.nominal, self.faces = stored_v, stored_f
            self.shape_mesh_source = "model file"
        else:
            self.nominal, self.faces = shape_mesh(full, np.asarray(self.info.mesh_faces, dtype=np.int32),
                                                  sc.max_vertices, max_edge=sc.max_edge_m / self.info.scale_m)
        self.nominal_m = self.info.to_metres(self.nominal)
        tip = self.config.shape.tip_vertex
        if tip is None:
            tip = int(np.argmax(np.linalg.norm(self.nominal_m, axis=1))) if len(self.nominal_m) else 0
        elif not 0 <= tip < len(full):
            raise EstimatorError(f"shape.tip_vertex {tip} is outside the model's {len(full)} mesh vertices")
        else:
            tip = int(np.argmin(np.linalg.norm(self.nominal - full[tip], axis=1)))
        self.tip_vertex = int(tip)
        self._nominal_t = torch.as_tensor(self.nominal)[None]
        V = len(self.nominal)
        self._eye3 = torch.eye(3)
        self._tangents = torch.eye(3).reshape(3, 1, 1, 3).expand(3, 1, V, 3).contiguous()
        s = self.config.solver
        code_mean, code_std = self.info.code_mean, self.info.code_std
        prior_mean: Any = s.prior_mean
        prior_std: Any = s.prior_std
        if prior_mean is None:
            prior_mean = code_mean if code_mean is not None else 0.0
        if prior_std is None:
            prior_std = s.prior_std_of(code_std) if code_std is not None else 2.0
        self.prior_source: Literal["model", "config", "broad"] = (
            "config" if s.prior_mean is not None or s.prior_std is not None
            else "model" if code_mean is not None else "broad"
        )
        """Where the prior on c came from: the model file's training-code statistics, the config, or the
        broad N(0, 2²) of a model file without them."""
        try:
            mean = np.broadcast_to(np.asarray(prior_mean, dtype=np.float64), (self.k,))
            std = np.broadcast_to(np.asarray(prior_std, dtype=np.float64), (self.k,))
        except ValueError:
            raise EstimatorError(
                f"solver.prior_mean/prior_std must have 1 or {self.k} values, got {s.prior_mean}, {s.prior_std}"
            ) from None
        self._prior_c = LatentPrior.isotropic(mean.copy(), std.copy())
        self._force_projector = _trained_force_projector(self.info, self.config.force.untrained_direction_rel)
        """(3, 3) projector onto the force directions the model was trained on, or None (all of them)."""
        samples = self.info.code_samples
        self._cold_codes = (np.asarray(samples, np.float64).reshape(-1, self.k)
                            if samples is not None and s.cold_starts == "training_codes"
                            and np.asarray(samples).shape[-1] == self.k else np.zeros((0, self.k)))
        g = self.config.guard
        lm = s.lm
        if s.noise_m is not None:  # the depth noise in metres → normalised SDF units of this object
            lm = replace(lm, noise_sigma=s.noise_m / self.info.scale_m)
        if g.trust_radius is not None and lm.trust_radius is None:
            lm = replace(lm, trust_radius=g.trust_radius)
        self.lm_config = lm
        """The LM settings the solves use (``SolverConfig.lm`` with ``noise_m`` and the guard's trust radius);
        with ``SolverConfig.noise_adapt`` its ``data_weight`` follows the stream (:attr:`noise_sigma`)."""
        self._lm_base = lm
        self._envelope: tuple[np.ndarray, np.ndarray] | None = None
        if code_mean is not None and code_std is not None:
            floor = max(g.envelope_std_floor, g.envelope_std_rel_floor * float(np.mean(code_std)))
            self._envelope = (np.asarray(code_mean, np.float64), np.maximum(np.asarray(code_std, np.float64), floor))
        factor = g.force_range_factor
        if factor is None:
            factor = 3.0 if getattr(model.config, "deform_head", "paper") == "linear" else 1.0
        self.force_range_factor = float(factor)
        """The force-range factor in use (``GuardConfig.force_range_factor``, or the model's default)."""
        self._build_solvers(lm)
        self.reset()

    def _set_noise(self, sigma: float) -> None:
        """Weigh the points as noise σ (normalised units) in the solves from now on: ``LMConfig.data_weight``
        (configured σ / σ)², the robust loss's threshold unchanged."""
        weight = (self._lm_base.noise_sigma / sigma) ** 2
        self.lm_config = replace(self.lm_config, data_weight=weight)
        for solver in {id(x): x for x in (self._solver, self._warm_solver)}.values():
            if isinstance(solver, LevenbergMarquardtSolver):  # Gauss–Newton too (a subclass)
                solver.config = replace(solver.config, data_weight=weight)

    def _build_solvers(self, lm: LMConfig) -> None:
        s = self.config.solver
        if s.method == "adam":
            self._solver: LatentSolver = AdamSolver(s.adam)
        elif s.method == "gauss_newton":
            self._solver = GaussNewtonSolver(lm)
        else:
            self._solver = LevenbergMarquardtSolver(lm)
        self._warm_solver: LatentSolver = self._solver
        if s.method != "adam" and s.warm_max_iterations is not None:
            warm_lm = replace(lm, max_iterations=min(s.warm_max_iterations, lm.max_iterations))
            self._warm_solver = (GaussNewtonSolver if s.method == "gauss_newton" else LevenbergMarquardtSolver)(warm_lm)

    @property
    def noise_sigma(self) -> float:
        """The noise scale σ the next solve weighs the points with (normalised SDF units;
        ``SolverConfig.noise_adapt``)."""
        return self._lm_base.noise_sigma / math.sqrt(self.lm_config.data_weight)

    def _adapt_noise(self, res: SolveResult) -> None:
        """After an accepted solve: σ from the recent solves' fitted residual scales (``noise_adapt``)."""
        s = self.config.solver
        if s.noise_adapt is None or s.method == "adam" or not (math.isfinite(res.noise_sigma) and res.noise_sigma > 0):
            return
        self._noise_fits.append(float(res.noise_sigma))
        del self._noise_fits[: -s.noise_window]
        top = self._lm_base.noise_sigma
        sigma = min(top, max(s.noise_floor_rel * top, s.noise_adapt * float(np.median(self._noise_fits))))
        if not math.isclose(sigma, self.noise_sigma, rel_tol=1e-12):
            self._set_noise(sigma)

    def reset(self) -> None:
        """Forget every frame (a new sequence)."""
        self._warm = False
        self._since_cold = 0
        self._residual_ema: float | None = None
        self._noise_fits: list[float] = []  # the fitted residual scales of the recent accepted solves
        self._set_noise(self._lm_base.noise_sigma)
        self.filter = LatentFilter(self.k, self.config.filter) if self.config.filter.enabled else None
        self._records: list[_FrameRecord] = []
        self._last_c: np.ndarray | None = None
        self._last_cov: np.ndarray | None = None
        self._last_force: np.ndarray | None = None
        self._last_vertices: np.ndarray | None = None
        self._last_jinv: Tensor | None = None
        self._last_good_vertices: np.ndarray | None = None  # the last converged shape (the fall-back)
        self._last_good_force: np.ndarray | None = None  # the force of the last fused frame (in range)
        self.last_shape_iterations = 0
        """Newton iterations of the last :meth:`shape_from_latent` call."""
        self.last_shape_filled = 0
        """Vertices the last :meth:`shape_from_latent` call filled from their neighbours (``max_filled``)."""
        self._neighbours: list[np.ndarray] | None = None

    # --------------------------------------------------------------------------------------- helpers
    def _prepare_points(self, points_m: Any, index: int) -> np.ndarray:
        try:
            pts = np.asarray(points_m, dtype=np.float64)
        except (TypeError, ValueError):
            raise EstimatorError(f"frame {index}: points must be an (N, 3) array of metres") from None
        if pts.size == 0:
            return np.zeros((0, 3), np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise EstimatorError(f"frame {index}: points must be (N, 3), got shape {pts.shape}")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        x = self.info.to_normalised(pts)
        x = x[np.all(np.abs(x) <= self.config.points.box_margin, axis=1)]
        n = self.config.points.max_points
        if len(x) > n:
            rng = np.random.default_rng(self.config.points.seed + index)
            x = x[rng.choice(len(x), size=n, replace=False)]
        return np.ascontiguousarray(x, dtype=np.float32)

    def _free_points(self, x: np.ndarray, camera_origin_m: Any, index: int) -> np.ndarray | None:
        fs = self.config.solver.free_space
        if not fs.enabled or camera_origin_m is None or len(x) == 0:
            return None
        o = np.asarray(camera_origin_m, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise EstimatorError(f"frame {index}: camera_origin_m must be 3 finite metres, got {camera_origin_m!r}")
        on = self.info.to_normalised(o).astype(np.float64)
        ray = on[None, :] - x  # towards the camera
        dist = np.linalg.norm(ray, axis=1, keepdims=True)
        ray = ray / np.maximum(dist, 1e-12)
        rng = np.random.default_rng(self.config.points.seed + 7919 * (index + 1))
        m = fs.samples_per_point
        off = rng.uniform(fs.min_offset, fs.max_offset, (len(x), m, 1))
        off = np.minimum(off, dist[:, None, :] * 0.9)
        free = (x[:, None, :] + off * ray[:, None, :]).reshape(-1, 3)
        free = free[np.all(np.abs(free) <= self.config.points.box_margin, axis=1)]
        return free.astype(np.float32)

    def _force(
        self, force_N: Any, index: int
    ) -> tuple[np.ndarray | None, ForceSource]:
        u = None
        if force_N is not None:
            try:
                u = np.asarray(force_N, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise EstimatorError(f"frame {index}: force_N must be 3 newtons or None") from None
            if u.shape == (6,):
                u = u[:3]  # a wrench (force, torque): the model takes the force
            if u.shape != (3,):
                raise EstimatorError(f"frame {index}: force_N must have 3 components, got shape {u.shape}")
            if not np.all(np.isfinite(u)) or np.linalg.norm(u) > self.config.force.saturation_N:
                u = None
        if u is not None:
            if self._force_projector is not None:
                u = self._force_projector @ u
            self._last_force = u
            return u, "measured"
        if self.config.force.missing == "estimate":
            return None, "estimated"
        if self._last_force is not None:
            return self._last_force.copy(), "held"
        return np.asarray(self.model.u_mean.detach().double().numpy()), "none"

    def _init(self, t_ns: int) -> np.ndarray | None:
        self._warm = False
        ws = self.config.solver.warm_start
        if ws == "filter" and self.filter is not None:
            pred = self.filter.predict(t_ns)
            if pred is not None:
                self._warm = True
                return pred[0]
        if ws in ("filter", "previous") and self._last_c is not None:
            self._warm = True
            return self._last_c.copy()
        if not self._solver.cold_from_prior:  # Adam: its own seeded draw
            return None
        return self._prior_c.mean.copy()

    def _maybe_reanchor(
        self, prob: VirdoLatentProblem, res: SolveResult, prior: LatentPrior
    ) -> SolveResult:
        """A warm solve's result, or that of a cold solve of the same problem when one is due (on the schedule,
        after a residual jump, or after a failed warm solve) and reaches a lower cost."""
        s = self.config.solver
        self._since_cold += 1
        due = not res.ok
        if s.reanchor_every is not None and self._since_cold >= s.reanchor_every:
            due = True
        ema = self._residual_ema
        if s.reanchor_residual_ratio is not None and ema is not None and res.ok:
            due = due or res.residual > s.reanchor_residual_ratio * ema
        if not due or not self._solver.cold_from_prior:
            return res
        self._since_cold = 0
        cold = self._solver.solve(prob, init=self._cold_start(prob, prior))
        if cold.ok and (not res.ok or cold.cost < res.cost):
            return replace(cold, iterations=cold.iterations + res.iterations,
                           elapsed_s=cold.elapsed_s + res.elapsed_s, message="re-anchored by a cold solve")
        return replace(res, iterations=res.iterations + cold.iterations, elapsed_s=res.elapsed_s + cold.elapsed_s)

    def _cold_start(self, prob: VirdoLatentProblem, prior: LatentPrior) -> np.ndarray:
        """A cold solve's start (``SolverConfig.cold_starts``): the prior mean, or the training code (its force
        part the prior's, when the force is estimated too) with the lowest robust cost on this frame."""
        return best_start(prob, prior, self._cold_codes, self.lm_config)

    def envelope_distance(self, c: np.ndarray) -> float:
        """Distance of a code c (k,) from the training codes' mean in their stds (each floored as
        ``GuardConfig.envelope_std_floor`` / ``envelope_std_rel_floor``); NaN for a model file without them."""
        if self._envelope is None:
            return float("nan")
        mean, std = self._envelope
        return float(np.linalg.norm((np.asarray(c, np.float64).reshape(-1)[: self.k] - mean) / std))

    def force_range_issue(self, force_N: np.ndarray | None) -> str:
        """Why a force (3,) N is outside the object's training reactions (widened as ``GuardConfig`` says), or
        "" when it is inside, unknown, or the check is off."""
        g, info = self.config.guard, self.info
        lo, hi = info.reaction_lo_N, info.reaction_hi_N
        umax = info.reaction_max_N
        if not g.force_check or force_N is None or (lo is None and umax is None):
            return ""
        if umax is None and lo is not None and hi is not None:
            umax = float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))))
        assert umax is not None
        u = np.asarray(force_N, dtype=np.float64).reshape(3)
        w = (self.force_range_factor - 1.0 + g.force_margin) * umax + g.force_margin_N
        n = float(np.linalg.norm(u))
        what = "" if self.force_range_factor == 1 else f" ({self.force_range_factor:g}× range)"
        if n > umax + w:
            return f"|u| {n:.3g} N above the training reactions' largest {umax:.3g} N{what}"
        umin = getattr(info, "reaction_min_N", None)  # a model file that records the smallest |u| too
        if umin is not None and n < float(umin) - w:
            return f"|u| {n:.3g} N below the training reactions' smallest {float(umin):.3g} N{what}"
        if lo is not None and hi is not None:
            for j, axis in enumerate("xyz"):
                if not lo[j] - w <= u[j] <= hi[j] + w:
                    return (f"u_{axis} {u[j]:+.3g} N outside the training reactions' "
                            f"[{lo[j]:+.3g}, {hi[j]:+.3g}] N{what}")
        return ""

    def _fit_guard(
        self, prob: VirdoLatentProblem, res: SolveResult
    ) -> tuple[tuple[EstimateStatus, str] | None, float, float]:
        """The envelope and fit checks of a successful solve: ((status, reason) when the frame must not be fused,
        else None; the code's envelope distance; the fraction of points within the robust threshold)."""
        g = self.config.guard
        dist = self.envelope_distance(res.c)
        inliers = float("nan")
        lin = prob.last_linearization
        if lin is not None and prob.num_data:
            v0, r, J = lin  # first order from the solve's last linearisation (its final step is small)
            n = prob.num_data
            rr = r[:n] + J[:n] @ (np.asarray(res.c, np.float64) - v0)
            # the robust loss's threshold: the configured σ (the sensor's noise), whatever weight the points have
            inliers = float(np.mean(np.abs(rr) <= self.lm_config.robust_scale * self.lm_config.noise_sigma))
        if g.envelope_sigma is not None and dist > g.envelope_sigma:
            bound = " (on the trust-region bound)" if "bound" in res.message else ""
            return (EstimateStatus.OUT_OF_ENVELOPE,
                    f"code {dist:.1f} std from the training codes (> {g.envelope_sigma:g}){bound}"), dist, inliers
        if g.min_inlier_fraction is not None and inliers < g.min_inlier_fraction:
            return (EstimateStatus.POOR_FIT, f"{100 * inliers:.0f} % of the points fit the surface "
                    f"(< {100 * g.min_inlier_fraction:.0f} %)"), dist, inliers
        return None, dist, inliers

    def shape_from_latent(
        self, c: np.ndarray, force_N: np.ndarray, *, init: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """Deformed mesh vertices (V, 3) metres and deflections (V, 3) metres (object frame) for a latent c (k,)
        and force (3,) N; and whether the inverse deformation converged on every vertex.

        Solves x + D(x) = p for every nominal vertex p (the model's ``deformed_positions`` problem) by Newton's
        method in float32, started from ``init`` (V, 3) metres (the previous frame's vertices: one or two steps
        then suffice) or from p − D(p); falls back to the model's float64 ``deformed_positions`` (step halving)
        where that does not converge (at most ``ShapeConfig.max_iter`` + ``fallback_max_iter`` iterations in all,
        counted in ``last_shape_iterations``). Where at most ``ShapeConfig.max_filled`` of the vertices still fail,
        they get their converged neighbours' mean deflection and the shape counts as converged (their number in
        ``last_shape_filled``).
        """
        if len(self.nominal) == 0:
            empty = np.zeros((0, 3))
            return empty, empty, True
        cfg = self.config.shape
        with torch.no_grad():
            theta_d = self._affine.theta(np.asarray(c).reshape(self.k), np.asarray(force_N).reshape(3))
            p = self._nominal_t
            if init is not None and init.shape == self.nominal.shape and np.all(np.isfinite(init)):
                x = torch.as_tensor(self.info.to_normalised(init))[None]
            else:
                x = p - hypo_forward(p, theta_d)
            converged = False
            r = x + hypo_forward(x, theta_d) - p
            rn = float(r.norm(dim=-1).max())
            # chord Newton: reuse the previous frame's (I + ∂D/∂x)⁻¹ while it contracts well, refresh otherwise
            Jinv = self._last_jinv if init is not None else None
            fresh = False
            work = 0  # Newton iterations, reported as ShapeEstimate.shape_iterations
            for _ in range(cfg.max_iter):
                if rn <= cfg.tol:
                    converged = True
                    break
                work += 1
                if Jinv is None or Jinv.shape[1] != x.shape[1]:
                    Jinv, fresh = self._inverse_jacobian(x, theta_d), True
                step = (Jinv @ r.unsqueeze(-1)).squeeze(-1)
                x_new = x - step
                r_new = x_new + hypo_forward(x_new, theta_d) - p
                rn_new = float(r_new.norm(dim=-1).max())
                if rn_new < (0.5 if not fresh else 1.0) * rn:
                    x, r, rn = x_new, r_new, rn_new
                    continue
                if fresh:  # even a fresh Newton step does not contract: the model's damped float64 solve
                    break
                Jinv = None  # a stale Jacobian: refresh and retry
            self._last_jinv = Jinv
            if rn <= cfg.tol:
                converged = True
            if not converged and cfg.fallback_max_iter > 0:
                # each vertex's x + D(x) = p is its own problem: the damped float64 Newton goes on from the
                # chord iterations' x, on the vertices still above the tolerance only (on a piecewise-linear
                # D, a root next to a ReLU kink makes undamped Newton steps cycle at one or two vertices)
                left = (r.norm(dim=-1) > cfg.tol)[0]
                if not bool(torch.isfinite(x).all()):
                    left = torch.ones_like(left)
                    x = p - hypo_forward(p, theta_d)
                x_left, report = self.model.deformed_positions(p[:, left], theta_d, tol=cfg.tol,
                                                               max_iter=cfg.fallback_max_iter, init=x[:, left])
                x = x.clone()
                x[:, left] = x_left
                converged = bool(report.converged)
                work += report.iterations
            failed = np.zeros(0, dtype=np.int64)
            if not converged and bool(torch.isfinite(x).all()):
                rn_v = (x + hypo_forward(x, theta_d) - p).norm(dim=-1)[0]
                failed = torch.nonzero(rn_v > cfg.tol).flatten().numpy()
        self.last_shape_iterations = work
        self.last_shape_filled = 0
        verts_m = self.info.to_metres(x[0].numpy())
        defl = verts_m - self.nominal_m
        if not converged and 0 < len(failed) <= max(1, int(cfg.max_filled * len(defl))) and cfg.max_filled > 0:
            filled = self._fill_from_neighbours(defl, failed)
            if filled is not None:
                self.last_shape_filled = len(failed)
                return self.nominal_m + filled, filled, True
        return verts_m, defl, converged

    def _fill_from_neighbours(self, defl: np.ndarray, failed: np.ndarray) -> np.ndarray | None:
        """``defl`` (V, 3) with each ``failed`` vertex's deflection the mean of its converged mesh neighbours' (a
        filled vertex counts as converged for the next ring); None where some failed vertex has no converged
        vertex in its connected part of the mesh."""
        if self._neighbours is None:  # trimesh loads here, on the first frame that needs it, not at start-up
            import trimesh

            mesh = trimesh.Trimesh(vertices=self.nominal, faces=self.faces, process=False)
            self._neighbours = [np.asarray(nb, dtype=np.int64) for nb in mesh.vertex_neighbors]
        out = defl.copy()
        good = np.ones(len(defl), dtype=bool)
        good[failed] = False
        todo = list(failed)
        while todo:
            ready = [(v, nb[good[nb]]) for v in todo for nb in (self._neighbours[v],) if good[nb].any()]
            if not ready:
                return None
            for v, nb in ready:
                out[v] = out[nb].mean(axis=0)
            for v, _ in ready:
                good[v] = True
            done = {v for v, _ in ready}
            todo = [v for v in todo if v not in done]
        return out

    def _inverse_jacobian(self, x: Tensor, theta_d: HypoParams) -> Tensor:
        """(1, V, 3, 3) inverses of I + ∂D/∂x at x (1, V, 3); identity where singular."""
        _, dd = hypo_forward_tangent(x, theta_d, dx=self._tangents)  # (3, 1, V, 3): column j = ∂D/∂x_j
        J = self._eye3 + dd.permute(1, 2, 3, 0)
        Jinv = torch.linalg.inv(J)
        bad = ~torch.isfinite(Jinv).all(dim=-1).all(dim=-1)
        return torch.where(bad[..., None, None], self._eye3.expand_as(Jinv), Jinv)

    def _residual(self, x: np.ndarray, c: np.ndarray, force: np.ndarray | None) -> float:
        if len(x) == 0 or force is None or not np.all(np.isfinite(c)):
            return float("nan")
        prob = VirdoLatentProblem(self.model, obj_idx=self.obj_idx, theta_o=self.theta_o, points=x, force_N=force,
                                  affine=self._affine)
        return float(np.abs(prob.evaluate(c)).mean())

    def _make(
        self, *, t_ns: int, status: EstimateStatus, reason: str, c: np.ndarray | None, cov: np.ndarray | None,
        force: np.ndarray | None, force_source: ForceSource,
        residual: float, iterations: int, res: SolveResult | None, fstatus: FilterStatus | None,
        num_points: int, solve_time_s: float, smoothed: bool = False,
    ) -> ShapeEstimate:
        k = self.k
        u = force if force is not None else np.asarray(self.model.u_mean.detach().double().numpy())
        shape_iterations = shape_filled = 0
        if c is None or not np.all(np.isfinite(c)):
            verts, defl, conv = self.nominal_m.copy(), np.zeros_like(self.nominal_m), True
            latent = np.full(k, np.nan)
            latent_cov = np.full((k, k), np.nan)
        else:
            verts, defl, conv = self.shape_from_latent(c, u, init=self._last_vertices)
            shape_iterations = self.last_shape_iterations
            shape_filled = self.last_shape_filled
            if conv:
                self._last_good_vertices = verts
            else:  # within the caps: the previous converged shape, or the nominal one
                prev = self._last_good_vertices
                verts = prev.copy() if prev is not None else self.nominal_m.copy()
                defl = verts - self.nominal_m
                self._last_jinv = None
            self._last_vertices = verts
            latent = np.asarray(c, dtype=np.float64).copy()
            latent_cov = np.asarray(cov, dtype=np.float64).copy() if cov is not None else np.full((k, k), np.nan)
        if not conv and status is EstimateStatus.OK:
            status = EstimateStatus.SHAPE_NOT_CONVERGED
            reason = (f"the inverse deformation did not converge within {shape_iterations} Newton iterations: "
                      f"{'the previous' if self._last_good_vertices is not None else 'the nominal'} shape")
        norms = np.linalg.norm(defl, axis=1) if len(defl) else np.zeros(1)
        tip = defl[self.tip_vertex] if len(defl) else np.zeros(3)
        return ShapeEstimate(
            t_ns=int(t_ns), status=status, flagged=status is not EstimateStatus.OK, reason=reason,
            latent=latent, latent_cov=latent_cov, force_N=np.asarray(u, dtype=np.float64).copy(),
            vertices_m=verts, faces=self.faces, deflection_m=defl, tip_deflection_m=np.asarray(tip).copy(),
            max_deflection_m=float(norms.max()), residual=float(residual), iterations=int(iterations),
            measurement=None if res is None or not res.ok else res.c[:k].copy(),
            measurement_cov=None if res is None or not res.ok else res.covariance[:k, :k].copy(),
            solve_status=None if res is None else res.status, filter_status=fstatus, force_source=force_source,
            num_points=int(num_points), solve_time_s=float(solve_time_s), smoothed=smoothed,
            shape_converged=conv, shape_iterations=int(shape_iterations), shape_filled=int(shape_filled),
        )

    # --------------------------------------------------------------------------------------- step
    def step(
        self, points_m: Any, force_N: Any, t_ns: int, *, camera_origin_m: Any = None
    ) -> ShapeEstimate:
        """Estimate one frame.

        points_m (N, 3) metres, object frame (NaN rows and points outside the model's box are dropped; N may
        be 0); force_N (3,) newtons, object frame — the fixture's reaction u — or None (no F/T; a (6,) wrench
        gives its force); t_ns int nanoseconds (sets the filter's time step); camera_origin_m (3,) metres,
        object frame, for free-space samples (optional). Never raises for bad *data*; raises
        :class:`EstimatorError` for a malformed call (wrong shapes, a non-integer time).

        The frame goes through named steps, each filling its part of a :class:`_FrameWork`: measure (the points,
        free-space samples, the force) → solve (the latent solve, none for too few points or a force out of
        range) → guard (the envelope and fit checks; the force a rejected frame's shape uses) → fuse (the latent
        filter) → classify (the status and its reason, once) → shape (residual, mesh, history).
        """
        w = self._measure(points_m, force_N, t_ns, camera_origin_m)
        self._solve(w)
        self._guard(w)
        self._fuse(w)
        status, reason = self._classify(w)
        return self._shape(w, status, reason)

    def _measure(self, points_m: Any, force_N: Any, t_ns: Any, camera_origin_m: Any) -> _FrameWork:
        """The frame's checked inputs: its solver points, free-space samples and force (measured, held, or to be
        estimated)."""
        index = len(self._records)
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
            raise EstimatorError(f"frame {index}: t_ns must be an int of nanoseconds, got {t_ns!r}")
        x = self._prepare_points(points_m, index)
        free = self._free_points(x, camera_origin_m, index)
        force, source = self._force(force_N, index)
        return _FrameWork(t_ns=int(t_ns), x=x, free=free, force=force, source=source)

    def _solve(self, w: _FrameWork) -> None:
        """The latent solve (jointly with the force where it is to be estimated), warm-started and re-anchored as
        ``SolverConfig`` says; none for too few points or a force outside the training range. Sets ``w.res``,
        ``w.prob``, ``w.why`` (why there is no usable solve) and ``w.guard`` (a force out of range)."""
        k = self.k
        force_issue = self.force_range_issue(w.force)
        if len(w.x) < self.config.points.min_points:
            w.why = f"{len(w.x)} usable points (< {self.config.points.min_points})"
            return
        if force_issue:  # D at a force it never saw is meaningless: no solve
            w.guard = (EstimateStatus.FORCE_OUT_OF_RANGE, force_issue)
            return
        init = self._init(w.t_ns)
        estimate_force = w.force is None
        if estimate_force:
            u0 = self._last_force if self._last_force is not None else self.model.u_mean.double().numpy()
            std = self.config.force.estimate_prior_std_N
            mean = np.r_[self._prior_c.mean, u0]
            prec = np.zeros((k + 3, k + 3))
            prec[:k, :k] = self._prior_c.precision
            prec[k:, k:] = np.eye(3) / std**2
            prior = LatentPrior(mean, prec)
            init = None if init is None else np.r_[init, u0]
        else:
            prior = self._prior_c
        try:
            w.prob = VirdoLatentProblem(
                self.model, obj_idx=self.obj_idx, theta_o=self.theta_o, points=w.x, force_N=w.force,
                estimate_force=estimate_force, free_points=w.free,
                free_weight=self.config.solver.free_space.weight, prior=prior, affine=self._affine,
            )
            t0 = time.perf_counter()
            if not self._warm and self._solver.cold_from_prior:
                init = self._cold_start(w.prob, prior)
            solver = self._warm_solver if self._warm else self._solver
            res = solver.solve(w.prob, init=init)
            if self._warm:
                res = self._maybe_reanchor(w.prob, res, prior)
            else:
                self._since_cold = 0
            w.solve_time = time.perf_counter() - t0
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:  # numerical trouble: flag, go on
            w.why = f"solver error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            return
        w.res = res
        if res.ok and estimate_force:
            w.force = res.c[k:].copy()
            force_issue = self.force_range_issue(w.force)
            if force_issue:
                w.guard = (EstimateStatus.FORCE_OUT_OF_RANGE, f"estimated {force_issue}")
        if not res.ok:
            w.why = f"solve {res.status.value}: {res.message}".rstrip(": ")

    def _guard(self, w: _FrameWork) -> None:
        """Whether the solve may be fused (``w.ok``: a usable solve with a finite covariance that passed the
        envelope and fit checks), and the force the frame's shape uses: held where the joint estimate failed,
        the last in-range one where the force is out of range (none before any: the nominal shape)."""
        res = w.res
        if w.force is None and self._last_force is not None:  # the joint estimate failed: hold the last force
            w.force, w.source = self._last_force.copy(), "held"
        elif w.force is None:
            w.source = "none"
        ok = res is not None and res.ok and bool(np.all(np.isfinite(res.covariance)))
        if res is not None and res.ok and not ok:
            w.why = "solve gave no finite covariance"
        if ok and res is not None and w.prob is not None and w.guard is None:
            w.guard, w.envelope_distance, w.inlier_fraction = self._fit_guard(w.prob, res)
        if ok and w.guard is None and res is not None and math.isfinite(res.residual):
            # the running residual of accepted solves (a rejected cloud must not raise the re-anchoring bar)
            ema = self._residual_ema
            self._residual_ema = res.residual if ema is None else 0.8 * ema + 0.2 * res.residual
            self._adapt_noise(res)
        if w.guard is not None:  # not fused; the shape: the prediction, under the last in-range force
            ok = False
            if w.guard[0] is EstimateStatus.FORCE_OUT_OF_RANGE:
                if self._last_good_force is not None:
                    w.force, w.source = self._last_good_force.copy(), "held"
                else:
                    w.force = None
                    w.nominal = True  # no in-range force yet: the nominal shape
        w.ok = ok

    def _fuse(self, w: _FrameWork) -> None:
        """The latent filter's step with the frame's measurement (none for a frame not to be fused): the code and
        covariance the shape uses (``w.c``, ``w.cov``; without the filter, the solve's or the last ones)."""
        k = self.k
        res = w.res if w.ok else None
        z = res.c[:k] if res is not None else None
        R = res.covariance[:k, :k] if res is not None else None
        if self.filter is not None:
            fstep = self.filter.step(z, R, w.t_ns)
            w.fstatus = fstep.status if fstep is not None else FilterStatus.UNINITIALISED
            w.nis = fstep.nis if fstep is not None else float("nan")
            if fstep is not None:
                w.c, w.cov = fstep.x[:k].copy(), fstep.P[:k, :k].copy()
        elif z is not None and R is not None:
            w.c, w.cov = z.copy(), R.copy()
        else:
            w.c, w.cov = self._last_c, self._last_cov
        if w.nominal:
            w.c, w.cov = None, None

    def _classify(self, w: _FrameWork) -> tuple[EstimateStatus, str]:
        """The frame's status and why, from what the steps found (the mesh step may still turn an ``ok`` into
        ``shape_not_converged``): the filter's verdict on a fused solve first (gated, reset), then a fused one
        (``ok``, saying where its force came from when not measured), a guard's, and a frame without a usable
        solve (too few points, a failed solve; ``no_estimate`` where there is no code at all yet)."""
        if w.fstatus is FilterStatus.GATED:
            return EstimateStatus.GATED, f"innovation NIS {w.nis:.1f} above the gate {self.filter.gate:.1f}"  # type: ignore[union-attr]
        if w.fstatus is FilterStatus.RESET:
            return EstimateStatus.RESET, "filter re-initialised on this frame's solve"
        if w.ok:
            if w.source == "held":
                return EstimateStatus.OK, "no usable force: held the last one"
            if w.source == "none":
                return EstimateStatus.OK, "no force yet: mean force"
            return EstimateStatus.OK, "" if w.c is not None else "no estimate yet"
        if w.guard is not None:
            status, why = w.guard
            return status, f"{why}; no in-range force yet: the nominal shape" if w.nominal else why
        if w.c is None:
            return EstimateStatus.NO_ESTIMATE, w.why or "no estimate yet"
        if len(w.x) < self.config.points.min_points:
            return EstimateStatus.NO_POINTS, w.why
        return EstimateStatus.SOLVER_FAILED, w.why

    def _shape(self, w: _FrameWork, status: EstimateStatus, reason: str) -> ShapeEstimate:
        """The frame's estimate: its residual at the code used, the deformed mesh (:meth:`_make`), and the state
        the next frames start from (the last good force, the last code, the history)."""
        c, force, x, prob = w.c, w.force, w.x, w.prob
        if c is None or force is None or len(x) == 0:
            residual = float("nan")
        elif prob is not None:
            v = np.r_[c, force] if prob.estimate_force else np.asarray(c)
            if status is EstimateStatus.OK:  # first order from the solve's last linearisation (c moved < 1 std)
                residual = prob.residual_near(v)
            else:
                residual = float(np.abs(prob.evaluate(v)[: prob.num_data]).mean())
        else:
            residual = self._residual(x, c, force)
        res = w.res
        est = self._make(
            t_ns=w.t_ns, status=status, reason=reason, c=c, cov=w.cov, force=force, force_source=w.source,
            residual=residual, iterations=res.iterations if res is not None else 0, res=res, fstatus=w.fstatus,
            num_points=len(x), solve_time_s=w.solve_time,
        )
        est = replace(est, envelope_distance=w.envelope_distance, inlier_fraction=w.inlier_fraction)
        if w.ok and force is not None:
            self._last_good_force = np.asarray(force, dtype=np.float64).copy()
        if c is not None:
            self._last_c, self._last_cov = np.asarray(c).copy(), None if w.cov is None else w.cov.copy()
        kept = est if self.config.keep_shapes else without_shape(est)
        self._records.append(_FrameRecord(w.t_ns, x, None if force is None else force.copy(), w.source, kept))
        return est

    def run(self, frames: Iterable[EstimatorFrame | Sequence[Any]]) -> list[ShapeEstimate]:
        """Step through ``frames`` (:class:`EstimatorFrame` or ``(points_m, force_N, t_ns)`` tuples)."""
        out = []
        for i, fr in enumerate(frames):
            if isinstance(fr, EstimatorFrame):
                out.append(self.step(fr.points_m, fr.force_N, fr.t_ns, camera_origin_m=fr.camera_origin_m))
            else:
                try:
                    pts, u, t = fr
                except (TypeError, ValueError):
                    msg = f"frame {i}: expected an EstimatorFrame or (points_m, force_N, t_ns)"
                    raise EstimatorError(msg) from None
                out.append(self.step(pts, u, t))
        return out

    @property
    def estimates(self) -> list[ShapeEstimate]:
        """The forward estimates so far, one per ``step`` (without their shape arrays when
        ``config.keep_shapes`` is False)."""
        return [r.estimate for r in self._records]

    def smooth(self) -> list[ShapeEstimate]:
        """RTS-smooth the latent track (offline) and recompute every frame's shape from the smoothed codes.

        Frames with no filter state (before the first usable measurement) keep their forward estimate. Without
        the filter (``filter.enabled=False``) the forward estimates are returned unchanged.
        """
        return list(self.iter_smoothed())

    def iter_smoothed(self) -> Iterator[ShapeEstimate]:
        """:meth:`smooth`, one frame at a time (the RTS pass runs first; each shape is recomputed as it is
        taken, so a consumer can write frame i while frame i + 1 is computed)."""
        if self.filter is None:
            yield from self.estimates
            return
        xs, Ps = self.filter.smooth()
        for i, rec in enumerate(self._records):
            est = rec.estimate
            if not np.all(np.isfinite(xs[i])):  # no filter state: the forward estimate, its shape made again if dropped
                yield est if self.config.keep_shapes else self._reshaped(rec)
                continue
            c, cov = xs[i], Ps[i]
            force = rec.force if rec.force is not None else est.force_N
            residual = self._residual(rec.points, c, force)
            status, reason = est.status, est.reason
            if status in (EstimateStatus.NO_POINTS, EstimateStatus.SOLVER_FAILED, EstimateStatus.GATED,
                          EstimateStatus.OUT_OF_ENVELOPE, EstimateStatus.POOR_FIT, EstimateStatus.FORCE_OUT_OF_RANGE):
                reason = f"{reason} (smoothed from the neighbouring frames)"
            new = self._make(
                t_ns=rec.t_ns, status=status if status is not EstimateStatus.SHAPE_NOT_CONVERGED else
                EstimateStatus.OK, reason=reason, c=c, cov=cov, force=force, force_source=rec.force_source,
                residual=residual, iterations=est.iterations, res=None, fstatus=est.filter_status,
                num_points=est.num_points, solve_time_s=est.solve_time_s, smoothed=True,
            )
            yield replace(new, measurement=est.measurement, measurement_cov=est.measurement_cov,
                          solve_status=est.solve_status, envelope_distance=est.envelope_distance,
                          inlier_fraction=est.inlier_fraction)

    def _reshaped(self, rec: _FrameRecord) -> ShapeEstimate:
        """A history record's forward estimate with its shape recomputed (``keep_shapes=False``)."""
        est = rec.estimate
        if not np.all(np.isfinite(est.latent)):
            verts, defl = self.nominal_m.copy(), np.zeros_like(self.nominal_m)
        else:
            verts, defl, _ = self.shape_from_latent(est.latent, est.force_N)
        return replace(est, vertices_m=verts, deflection_m=defl)  # its tip and largest deflection were kept

    def marching_cubes_mesh(
        self, estimate: ShapeEstimate, *, resolution: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The zero level set of the deformed SDF at ``estimate.latent`` by marching cubes (on request; slow):
        vertices (V', 3) float64 metres, object frame, and faces (F', 3) int32 (its own topology)."""
        from virdo_est.meshing import GridConfig, evaluate_sdf_grid, marching_cubes

        if not np.all(np.isfinite(estimate.latent)):
            raise EstimatorError("marching_cubes_mesh: the estimate has no latent")
        res = resolution or self.config.shape.marching_cubes_resolution
        with torch.no_grad():
            ct = torch.as_tensor(estimate.latent, dtype=torch.float32).reshape(1, self.k)
            ut = torch.as_tensor(estimate.force_N, dtype=torch.float32).reshape(1, 3)
            theta_d = self.model.deform_params_from_contact(ct, ut, [self.obj_idx])

        def sdf(p: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                xt = torch.as_tensor(np.asarray(p, dtype=np.float32))[None]
                return self.model.sdf_deformed(xt, self.theta_o, theta_d)[0].numpy()

        grid = evaluate_sdf_grid(sdf, GridConfig(resolution=res))
        mesh = marching_cubes(grid)
        return self.info.to_metres(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32)


def _trained_force_projector(info: ObjectInfo, rel: float | None) -> np.ndarray | None:
    """The projector onto the trained force directions of ``ForceConfig.untrained_direction_rel``, or None when
    every direction was trained (or nothing is known, or the check is off)."""
    if rel is None:
        return None
    if info.reaction_moment_N2 is not None:
        w, v = np.linalg.eigh(np.asarray(info.reaction_moment_N2, np.float64))
        keep = np.sqrt(np.maximum(w, 0.0)) >= rel * math.sqrt(max(float(w.max()), 0.0))
    elif info.reaction_lo_N is not None and info.reaction_hi_N is not None:
        extent = np.maximum(np.abs(info.reaction_lo_N), np.abs(info.reaction_hi_N))
        v, keep = np.eye(3), extent >= rel * float(extent.max())
    else:
        return None
    if keep.all() or not keep.any():
        return None
    basis = v[:, keep]
    return np.asarray(basis @ basis.T)


def latent_prior_from_dataset(
    model: VirdoModel,
    dataset: Any,
    object_name: str | None = None,
    *,
    split: str = "train",
    inflate: float = 1.0,
    floor: float = 0.02,
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Mean (k,) and std (k,) of the contact features c = ReLU(fc1(PointNet(Q))) over a dataset's BCs.

    The trained model only ever saw these codes; a prior N(mean, (inflate · std, at least ``floor``)²) keeps the
    inferred c in that distribution (the paper's inference leaves c unconstrained). ``dataset``: a
    ``virdo_est.dataset.Dataset``; ``object_name`` None pools every object of the model. Returns tuples, ready
    for ``SolverConfig(prior_mean=..., prior_std=...)``.
    """
    codes = []
    for b in dataset.split(split, object=object_name):
        if b.object not in model.object_names:
            continue
        Q = torch.as_tensor(np.asarray(b.arrays()["contact_points"], dtype=np.float32))[None]
        with torch.no_grad():
            codes.append(model.contact_feature(Q)[0].double().numpy())
    if not codes:
        raise EstimatorError(f"latent_prior_from_dataset: no {split!r} BCs for {object_name or 'the model'}")
    arr = np.stack(codes)
    std = np.maximum(inflate * arr.std(0), floor)
    return tuple(float(v) for v in arr.mean(0)), tuple(float(v) for v in std)
