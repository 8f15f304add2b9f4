"""Latent inference: the problem (residuals of a partial cloud under the model), the solvers, their result.

The paper infers the contact feature c (k = 4 numbers) of a frame from a partial object cloud by
minimising the mean |s(x; c)| over the observed points with Adam (60 steps, cold start c ~ N(0, 0.01²),
lr 3e-2), with the measured reaction force u and the object code α fixed. Here the same objective is a
*problem* object, and the optimisers are separate *solver* objects that return a small :class:`SolveResult`:

* :class:`LatentProblem` — an abstract residual problem over a small vector: differentiable residuals
  ``r(c)`` (torch) and their linearisation ``(r, J)`` (numpy, float64), plus an optional Gaussian prior.
* :class:`VirdoLatentProblem` — the VIRDO problem. Residuals are the deformed SDF at the observed points
  (normalised units, the model's normalised object frame) and, optionally, one-sided free-space terms at
  points sampled along the camera rays in front of the observed surface (``min(s, 0)``: a free-space point
  must not be inside). Everything that does not depend on c is done once when the problem is built (θ_o, the
  α and u parts of the hyper-network's hidden pre-activation); the Jacobian is exact and cheap, by forward
  tangents through the piecewise-affine map c → z → θ_d and the hypo-networks. With ``estimate_force=True``
  the variable is ``[c ; u_N]`` (k + 3) and the reaction force is estimated jointly (frames without F/T).
* :class:`AdamSolver` — the paper's baseline.
* :class:`LevenbergMarquardtSolver` (and :class:`GaussNewtonSolver`, no initial damping) — robust
  (Huber/Cauchy IRLS) Levenberg–Marquardt with the prior, warm-startable, returning the Laplace covariance.

Units: residuals are SDF values in normalised units (metres = value × ``scale_m``); c has no unit; the force
part of a joint variable is in newtons (object frame, the fixture's reaction, as ``docs/interfaces.md``).
"""

from __future__ import annotations

import abc
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from virdo_est.errors import ConfigError, VirdoError
from virdo_est.model.hyper import HypoParams, hypo_forward
from virdo_est.records import SolveStatus  # defined there (no torch), re-exported here

if TYPE_CHECKING:
    from virdo_est.model import VirdoModel

RobustLoss = Literal["none", "huber", "cauchy"]


class InferenceError(VirdoError):
    """A latent problem was built from unusable input (wrong shapes, unknown object)."""


@dataclass(frozen=True)
class SolveResult:
    """The outcome of one latent solve.

    ``c`` (d,) float64 — the estimate (d = problem dimension: k, or k + 3 when the force is estimated);
    ``covariance`` (d, d) float64 — its Laplace (Gauss–Newton) covariance, NaN where none could be computed;
    ``residual`` — mean |r| over the data (surface) residuals at ``c``, normalised SDF units (paper's loss);
    ``cost`` — the final robust objective (dimensionless); ``iterations`` — linearisations (LM), steps (Adam);
    ``noise_sigma`` — the residual noise scale the covariance assumes (normalised units);
    ``elapsed_s`` — wall time of the solve.
    """

    c: np.ndarray
    covariance: np.ndarray
    residual: float
    cost: float
    iterations: int
    status: SolveStatus
    noise_sigma: float = float("nan")
    elapsed_s: float = 0.0
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status.ok


@dataclass(frozen=True)
class LatentPrior:
    """A Gaussian prior on the problem variable: mean (d,) and precision (d, d), float64."""

    mean: np.ndarray
    precision: np.ndarray

    @staticmethod
    def isotropic(mean: np.ndarray, sigma: float | np.ndarray) -> LatentPrior:
        """N(mean, diag(sigma²)); ``sigma`` a scalar or (d,)."""
        m = np.asarray(mean, dtype=np.float64).reshape(-1)
        s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), m.shape)
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ConfigError(f"prior sigma must be positive and finite, got {sigma!r}")
        return LatentPrior(m, np.diag(1.0 / s**2))

    def cost(self, c: np.ndarray) -> float:
        d = c - self.mean
        return 0.5 * float(d @ self.precision @ d)


class LatentProblem(abc.ABC):
    """A least-squares problem over a small variable (d numbers).

    Subclasses give differentiable residuals ``residuals(c) -> (N,)`` and may override ``linearize`` with an
    exact fast Jacobian (the default uses ``torch.func.jacfwd``). ``num_data`` leading residuals are the data
    (surface) terms whose mean |r| is the reported residual; any further residuals are auxiliary terms.
    """

    prior: LatentPrior | None = None

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Number of unknowns d."""

    @property
    @abc.abstractmethod
    def num_data(self) -> int:
        """Number of data residuals (the first ones of ``residuals``)."""

    @abc.abstractmethod
    def residuals(self, c: Tensor) -> Tensor:
        """c (d,) float32 tensor → residuals (N,) float32, differentiable w.r.t. c."""

    def linearize(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (N,) and Jacobian (N, d) at c (d,), both float64."""
        ct = torch.as_tensor(np.asarray(c, dtype=np.float32))
        with torch.no_grad():
            r = self.residuals(ct)
        J = torch.func.jacfwd(self.residuals)(ct)
        return r.double().numpy(), J.double().numpy()

    def evaluate(self, c: np.ndarray) -> np.ndarray:
        """Residuals (N,) float64 at c without the Jacobian."""
        with torch.no_grad():
            return self.residuals(torch.as_tensor(np.asarray(c, dtype=np.float32))).double().numpy()

    def evaluate_many(self, cs: np.ndarray) -> np.ndarray:
        """Residuals (B, N) float64 at each of B variables cs (B, d) (one :meth:`evaluate` each; subclasses may
        batch them)."""
        cs = np.asarray(cs, dtype=np.float64).reshape(-1, self.dim)
        return np.stack([self.evaluate(c) for c in cs]) if len(cs) else np.zeros((0, self.num_data))


# --------------------------------------------------------------------------------------------- solvers


@dataclass(frozen=True)
class AdamConfig:
    """The paper's baseline optimiser (``colab/inference.ipynb`` of the public code)."""

    steps: int = 60
    """Number of Adam steps."""
    lr: float = 3e-2
    """Adam learning rate."""
    init_std: float = 0.01
    """Cold start: c ~ N(0, init_std²) (ignored when an initial value is given)."""
    seed: int = 0
    """Seed of the cold-start draw."""
    use_prior: bool = False
    """Add the problem's Gaussian prior to the loss (the paper has none)."""
    covariance: bool = True
    """Compute the Gauss–Newton covariance at the final c (one linearisation, outside the steps)."""
    noise_sigma: float = 0.005
    """Residual noise (normalised SDF units) assumed by that covariance."""

    def __post_init__(self) -> None:
        if self.steps < 1 or not self.lr > 0 or not self.init_std >= 0 or not self.noise_sigma > 0:
            raise ConfigError(f"adam config: steps >= 1, lr > 0, init_std >= 0, noise_sigma > 0; got {self}")


class LatentSolver(Protocol):
    """What the estimator needs of a latent solver: ``solve(problem, init)`` → :class:`SolveResult`, and whether
    its cold start is the prior mean (``cold_from_prior``). Such a solver is started there on a frame without a
    warm start, and a warm solve can be *re-anchored*: solved again from the prior mean, the lower cost kept
    (:class:`LevenbergMarquardtSolver`, :class:`GaussNewtonSolver`); one that draws its own start
    (:class:`AdamSolver`: a seeded N(0, init_std²)) gets ``init=None`` when cold and is never re-anchored."""

    cold_from_prior: ClassVar[bool]

    def solve(self, problem: LatentProblem, init: np.ndarray | None = None) -> SolveResult: ...


class AdamSolver:
    """Adam on ``mean |r_data|`` (+ optional prior), as the paper's inference."""

    cold_from_prior: ClassVar[bool] = False
    """Cold, it starts from its own seeded draw (:class:`LatentSolver`)."""

    def __init__(self, config: AdamConfig | None = None) -> None:
        self.config = config or AdamConfig()

    def solve(self, problem: LatentProblem, init: np.ndarray | None = None) -> SolveResult:
        """Minimise the paper's loss from ``init`` (d,) or from a seeded N(0, init_std²) draw."""
        cfg = self.config
        t0 = time.perf_counter()
        if problem.num_data < 1:
            return _failed(problem.dim, SolveStatus.NO_DATA, "no observed points", t0)
        if init is None:
            gen = torch.Generator().manual_seed(cfg.seed)
            c0 = torch.randn(problem.dim, generator=gen) * cfg.init_std
        else:
            c0 = torch.as_tensor(np.asarray(init, dtype=np.float32)).reshape(problem.dim).clone()
        c = c0.clone().requires_grad_(True)
        opt = torch.optim.Adam([c], lr=cfg.lr)
        prior = problem.prior if cfg.use_prior else None
        pm = pp = None
        if prior is not None:
            pm = torch.as_tensor(prior.mean, dtype=torch.float32)
            pp = torch.as_tensor(prior.precision, dtype=torch.float32)
        n = problem.num_data
        best_loss = math.inf
        best_c = c0.detach().clone()
        for _ in range(cfg.steps):
            opt.zero_grad(set_to_none=True)
            r = problem.residuals(c)
            loss = r[:n].abs().mean()
            if pm is not None and pp is not None:
                d = c - pm
                loss = loss + 0.5 * (d @ pp @ d) / n
            if not torch.isfinite(loss):
                break
            loss_value = float(loss.detach())
            if loss_value < best_loss:
                best_loss = loss_value
                best_c = c.detach().clone()
            loss.backward()
            opt.step()
        c_final = c.detach()
        r_final = problem.evaluate(c_final.double().numpy())
        if np.all(np.isfinite(r_final)) and float(np.abs(r_final[:n]).mean()) <= best_loss:
            best_c = c_final
        cb = best_c.double().numpy()
        if not np.all(np.isfinite(cb)):
            return _failed(problem.dim, SolveStatus.NON_FINITE, "Adam produced a non-finite latent", t0)
        if cfg.covariance:
            r_c, J = problem.linearize(cb)
            cov = _laplace_covariance(J, np.ones(len(r_c)), cfg.noise_sigma, prior=problem.prior)
        else:
            r_c = problem.evaluate(cb)
            cov = np.full((problem.dim, problem.dim), np.nan)
        res = float(np.abs(r_c[:n]).mean())
        status = SolveStatus.MAX_ITERATIONS if math.isfinite(res) else SolveStatus.DIVERGED
        return SolveResult(
            c=cb, covariance=cov, residual=res, cost=res, iterations=cfg.steps, status=status,
            noise_sigma=cfg.noise_sigma, elapsed_s=time.perf_counter() - t0,
        )


@dataclass(frozen=True)
class LMConfig:
    """Robust Levenberg–Marquardt over the latent (Gauss–Newton when ``initial_damping`` is 0)."""

    max_iterations: int = 10
    """Most linearisations (residual + Jacobian evaluations) per solve."""
    noise_sigma: float = 0.005
    """Residual noise scale σ in normalised SDF units: residuals are divided by it before the robust loss."""
    robust: RobustLoss = "huber"
    """Robust loss on r/σ: ``none`` (least squares), ``huber`` or ``cauchy`` (the estimator's default, see
    ``SolverConfig.lm``: its influence falls off for far outliers; non-convex, so a cold start can end in a
    worse minimum more often than with Huber)."""
    robust_scale: float = 2.0
    """The robust loss's threshold in units of σ (outliers beyond it are down-weighted)."""
    initial_damping: float = 1e-3
    """Starting λ of the damped normal equations (H + λ diag(H)) δ = −g."""
    step_tolerance: float = 4.0
    """Converged when the Gauss–Newton step's squared Mahalanobis length δᵀHδ (twice the decrease the
    linearisation predicts, in nats) falls below this: the estimate is within ~2 std of the optimum of this
    frame's objective, closer than the frame-to-frame scatter of that optimum (0.1 took 2.4× the iterations for
    the same CD on ``benchmarks/estimator.py``)."""
    cost_tolerance: float = 2.0
    """… or when an accepted step lowers the cost by less than this (nats of the robust log-likelihood)
    while the linearisation predicts less than ``stall_decrease`` more (ReLU kinks stall the last steps)."""
    stall_decrease: float = 1.0
    """See ``cost_tolerance`` (nats)."""
    max_damping: float = 1e8
    """Give up (DIVERGED) when λ must rise above this to find a decreasing step."""
    covariance_scale: Literal["fixed", "estimate"] = "estimate"
    """``estimate``: scale the covariance by the residuals' estimated variance factor σ̂²/σ² (Laplace
    with a fitted noise level); ``fixed``: trust ``noise_sigma``."""
    min_data: int = 8
    """Fewer finite data residuals than this → NO_DATA."""
    data_weight: float = 1.0
    """Multiplies the points' robust cost against the prior: their information is that of noise
    ``noise_sigma / √data_weight``, while their outlier threshold stays ``robust_scale × noise_sigma``."""
    trust_radius: float | None = None
    """Keep every iterate inside the prior's ellipsoid (v − μ)ᵀ Λ (v − μ) ≤ R² (R in prior standard deviations;
    a trial point outside is pulled back radially onto it); a solve whose step only pushes against that bound
    ends there (CONVERGED, message "on the trust-region bound"). None, or a problem without a prior: unbounded.
    The estimator sets it from ``GuardConfig.trust_radius``."""

    def __post_init__(self) -> None:
        if self.trust_radius is not None and not (math.isfinite(self.trust_radius) and self.trust_radius > 0):
            raise ConfigError(f"lm config: trust_radius must be > 0 or None, got {self.trust_radius}")
        if self.max_iterations < 1:
            raise ConfigError(f"lm config: max_iterations must be >= 1, got {self.max_iterations}")
        if not self.noise_sigma > 0 or not self.robust_scale > 0:
            raise ConfigError(f"lm config: noise_sigma and robust_scale must be > 0, got {self}")
        if self.robust not in ("none", "huber", "cauchy"):
            raise ConfigError(f"lm config: robust must be none|huber|cauchy, got {self.robust!r}")
        if self.covariance_scale not in ("fixed", "estimate"):
            raise ConfigError(
                f"lm config: covariance_scale must be fixed|estimate, not {self.covariance_scale!r}"
            )
        if self.initial_damping < 0:
            raise ConfigError(f"lm config: initial_damping must be >= 0, got {self.initial_damping}")


def robust_weights(e: np.ndarray, kind: RobustLoss, k: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weights w (ρ'(e)/e) and per-residual costs ρ(e) of normalised residuals e (N,)."""
    a = np.abs(e)
    if kind == "none":
        return np.ones_like(e), 0.5 * e * e
    if kind == "huber":
        inl = a <= k
        w = np.where(inl, 1.0, k / np.maximum(a, 1e-300))
        rho = np.where(inl, 0.5 * e * e, k * a - 0.5 * k * k)
        return w, rho
    q = (e / k) ** 2
    return 1.0 / (1.0 + q), 0.5 * k * k * np.log1p(q)


class LevenbergMarquardtSolver:
    """Robust Levenberg–Marquardt on ``Σ ρ(r_i/σ) + ½ (c − μ)ᵀ Λ (c − μ)``.

    Each iteration linearises once (residuals + exact Jacobian) at the trial point; an accepted trial's
    linearisation is reused, so a warm-started frame that needs one step costs two linearisations, and one
    whose start is already within a tenth of a standard deviation costs one. The returned covariance is
    ``(Jᵀ W J / σ² + Λ)⁻¹`` at the estimate (optionally scaled by the fitted variance factor).
    """

    cold_from_prior: ClassVar[bool] = True
    """Cold, it starts from the prior mean (:class:`LatentSolver`): a warm solve can be re-anchored there."""

    def __init__(self, config: LMConfig | None = None) -> None:
        self.config = config or LMConfig()

    def _cost(
        self, r: np.ndarray, c: np.ndarray, prior: LatentPrior | None
    ) -> tuple[float, np.ndarray]:
        cfg = self.config
        w, rho = robust_weights(r / cfg.noise_sigma, cfg.robust, cfg.robust_scale)
        cost = cfg.data_weight * float(rho.sum()) + (prior.cost(c) if prior is not None else 0.0)
        return cost, w

    def _bounded(self, c: np.ndarray, prior: LatentPrior | None) -> tuple[np.ndarray, bool]:
        """c pulled back radially onto the trust region's ellipsoid when outside it; and whether it was."""
        radius = self.config.trust_radius
        if radius is None or prior is None:
            return c, False
        dev = c - prior.mean
        m2 = float(dev @ prior.precision @ dev)
        if not m2 > radius * radius:
            return c, False
        return prior.mean + dev * (radius / math.sqrt(m2)), True

    def solve(self, problem: LatentProblem, init: np.ndarray | None = None) -> SolveResult:
        """Solve from ``init`` (d,) float (default: the prior mean, else zeros)."""
        cfg = self.config
        t0 = time.perf_counter()
        d = problem.dim
        prior = problem.prior
        if problem.num_data < cfg.min_data:
            msg = f"{problem.num_data} observed points (< {cfg.min_data})"
            return _failed(d, SolveStatus.NO_DATA, msg, t0)
        if init is None:
            c = prior.mean.copy() if prior is not None else np.zeros(d)
        else:
            c = np.asarray(init, dtype=np.float64).reshape(d).copy()
        if not np.all(np.isfinite(c)):
            c = prior.mean.copy() if prior is not None else np.zeros(d)
        c, _ = self._bounded(c, prior)
        r, J = problem.linearize(c)
        iterations = 1
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return _failed(d, SolveStatus.NON_FINITE, "non-finite residuals or Jacobian at the start", t0)
        cost, w = self._cost(r, c, prior)
        lam = cfg.initial_damping
        s2 = cfg.noise_sigma**2 / cfg.data_weight
        status = SolveStatus.MAX_ITERATIONS
        message = ""
        while True:
            H = (J.T * w) @ J / s2
            g = J.T @ (w * r) / s2
            if prior is not None:
                H = H + prior.precision
                g = g + prior.precision @ (c - prior.mean)
            gn = _damped_step(H, g, 0.0)
            step = gn if lam == 0.0 else _damped_step(H, g, lam)
            if gn is None or step is None:
                status, message = SolveStatus.DIVERGED, "singular normal equations"
                break
            mahal = float(gn @ H @ gn)  # twice the decrease the undamped model predicts
            if mahal < cfg.step_tolerance:
                c = self._bounded(c + gn, prior)[0]  # within a fraction of a std of this linearisation's optimum
                status = SolveStatus.CONVERGED
                break
            if iterations >= cfg.max_iterations:
                break
            accepted = False
            on_bound = False
            while True:
                c_try, clipped = self._bounded(c + step, prior)
                if clipped:
                    moved = c_try - c
                    if float(moved @ H @ moved) < cfg.step_tolerance:  # only pushing against the bound
                        on_bound = True
                        break
                r_t, J_t = problem.linearize(c_try)
                iterations += 1
                finite = bool(np.all(np.isfinite(r_t)) and np.all(np.isfinite(J_t)))
                if finite:
                    cost_t, w_t = self._cost(r_t, c_try, prior)
                    if cost_t <= cost:
                        accepted = True
                        break
                lam = max(lam * 10.0, 1e-4)
                if lam > cfg.max_damping or iterations >= cfg.max_iterations:
                    break
                step = _damped_step(H, g, lam)
                if step is None:
                    break
            if on_bound:
                status, message = SolveStatus.CONVERGED, "on the trust-region bound"
                break
            if not accepted:
                if lam > cfg.max_damping:
                    if 0.5 * mahal < cfg.stall_decrease:  # no better point nearby: a (kinked) minimum
                        status = SolveStatus.CONVERGED
                    else:
                        status, message = SolveStatus.DIVERGED, "no decreasing step (damping ran away)"
                break
            decrease = cost - cost_t
            c, r, J, cost, w = c_try, r_t, J_t, cost_t, w_t
            lam = lam / 10.0 if lam > 0 else 0.0
            if decrease < cfg.cost_tolerance and 0.5 * mahal < cfg.stall_decrease:
                status = SolveStatus.CONVERGED  # stalled close to the optimum (the model has kinks)
                break
        n = problem.num_data
        cov = _laplace_covariance(J, w, cfg.noise_sigma / math.sqrt(cfg.data_weight), prior=prior)
        sigma_used = cfg.noise_sigma
        if cfg.covariance_scale == "estimate":
            active = (np.abs(r) > 0) | np.any(J != 0, axis=1)
            n_eff = float(w[active].sum()) - d
            if n_eff > 0:
                factor = float((w * (r / cfg.noise_sigma) ** 2)[active].sum()) / n_eff
                data = np.abs(r[:n])[active[:n]]
                if cfg.robust == "cauchy" and len(data) > d:
                    # Cauchy weights fall below 1 inside the noise too, so the weighted sum above comes out ~0.6×
                    # for Gaussian residuals: the median absolute residual gives the noise level instead (1.4826:
                    # its ratio to σ for a normal distribution), unmoved by up to half the points being outliers
                    factor = (1.4826 * float(np.median(data)) / cfg.noise_sigma) ** 2
                if math.isfinite(factor) and factor > 0:
                    sigma_used = cfg.noise_sigma * math.sqrt(factor)
                    cov = _laplace_covariance(J, w, sigma_used, prior=prior)
        return SolveResult(
            c=c, covariance=cov, residual=float(np.abs(r[:n]).mean()), cost=cost, iterations=iterations,
            status=status, noise_sigma=sigma_used, elapsed_s=time.perf_counter() - t0, message=message,
        )


def best_start(problem: LatentProblem, prior: LatentPrior, codes: np.ndarray, config: LMConfig) -> np.ndarray:
    """A cold solve's start: whichever of the prior mean and ``codes`` (n, k) — the object's training codes;
    a variable longer than k (a jointly estimated force) takes the rest from the prior mean — has the lowest
    robust cost (``config``'s loss and σ, plus the prior's) on ``problem``, one batched residual evaluation;
    the prior mean among equal costs."""
    codes = np.asarray(codes, np.float64).reshape(len(codes), -1) if len(codes) else np.zeros((0, 0))
    if len(codes) == 0:
        return prior.mean.copy()
    cands = np.repeat(prior.mean[None, :], 1 + len(codes), axis=0)
    cands[1:, : codes.shape[1]] = codes
    _, rho = robust_weights(problem.evaluate_many(cands) / config.noise_sigma, config.robust, config.robust_scale)
    d = cands - prior.mean
    costs = config.data_weight * rho.sum(axis=1) + 0.5 * np.einsum("bi,ij,bj->b", d, prior.precision, d)
    return cands[int(np.argmin(costs))].copy()


class GaussNewtonSolver(LevenbergMarquardtSolver):
    """Gauss–Newton: :class:`LevenbergMarquardtSolver` without initial damping (damped on failed steps)."""

    def __init__(self, config: LMConfig | None = None) -> None:
        base = config or LMConfig()
        super().__init__(LMConfig(**{**base.__dict__, "initial_damping": 0.0}))


def _damped_step(H: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray | None:
    A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        return None
    y = np.linalg.solve(L, -g)
    step = np.linalg.solve(L.T, y)
    return step if np.all(np.isfinite(step)) else None


def _laplace_covariance(
    J: np.ndarray, w: np.ndarray, sigma: float, *, prior: LatentPrior | None
) -> np.ndarray:
    d = J.shape[1]
    H = (J.T * w) @ J / sigma**2
    if prior is not None:
        H = H + prior.precision
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full((d, d), np.nan)
    cov = 0.5 * (cov + cov.T)
    if not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(cov) <= 0):
        return np.full((d, d), np.nan)
    return cov


def _failed(d: int, status: SolveStatus, message: str, t0: float) -> SolveResult:
    nan = float("nan")
    return SolveResult(
        c=np.full(d, np.nan), covariance=np.full((d, d), np.nan), residual=nan, cost=nan, iterations=0,
        status=status, elapsed_s=time.perf_counter() - t0, message=message,
    )



# --------------------------------------------------------------------------------------------- VIRDO


class _PatternCache:
    """θ_d as an affine map of the latent while Ψ_d's ReLU pattern holds, kept across calls.

    Each hyper-network MLP is θ_j(v) = W_j relu(A_j v + b_j) + bl_j; for a fixed pattern m_j (which hidden units
    are on) that is T_j v + t_j with T_j = W_j (m_j ⊙ A_j) and t_j = W_j (m_j ⊙ b_j) + bl_j. A warm solve's
    linearisations, and the next frame's, mostly share the pattern, so θ_d and its tangents then cost one
    (numel × d) product instead of a pass over the (numel × hidden) last layers (5 MB for the cpu profile:
    2.4 → ~0.2 ms a linearisation, ``benchmarks/estimator_parts.py``); a changed pattern costs a rank-r update
    of the span (r flipped units), a full recompute when r is large, when the span's weights change (the
    linear head's force-folded last layer) and every ``refresh_every`` updates (float32 round-off stays at the
    level of a direct product: the rank updates add one rounding each).
    """

    refresh_every = 32
    max_flips = 8

    def __init__(self) -> None:
        # per span: (W, bl, mask, T (numel, d), t (numel,), updates since the last full product)
        self._state: dict[int, tuple[Tensor, Tensor, Tensor, Tensor, Tensor, int]] = {}
        # the (A, b) the state was made for, held (not their id()s: a freed tensor's id is reused by the next
        # one, and the paper head makes a new b for every frame's force)
        self._pre: tuple[Tensor, Tensor] | None = None
        self.rank_updates = 0  # span updates by flipped units, and full products (counts, for tests and benchmarks)
        self.full_products = 0

    def evaluate(
        self, spans: Sequence[tuple[int, int]], lasts: Sequence[tuple[Tensor, Tensor]], A: Tensor, b: Tensor,
        v: Tensor,
    ) -> tuple[list[Tensor], list[Tensor]]:
        """Each MLP's output (numel_j,) at v (d,) and its Jacobian T_j (numel_j, d), for the stacked
        pre-activation map (A (Σ hid, d), b) — the same tensors from call to call (a new A or b drops the
        cache)."""
        if self._pre is None or self._pre[0] is not A or self._pre[1] is not b:
            self._state.clear()
            self._pre = (A, b)
        active = torch.addmv(b, A, v) > 0
        outs, tans = [], []
        for j, ((lo, hi), (W, bl)) in enumerate(zip(spans, lasts, strict=True)):
            m = active[lo:hi]
            st = self._state.get(j)
            if st is not None and st[0] is W and st[1] is bl and st[5] < self.refresh_every:
                flips = torch.nonzero(m != st[2]).reshape(-1)
                if len(flips) == 0:
                    T, t, n = st[3], st[4], st[5]
                elif len(flips) <= self.max_flips:
                    sign = m[flips].to(W.dtype) * 2.0 - 1.0
                    Wf = W[:, flips] * sign  # the flipped units' columns, + on / − off
                    T = st[3] + Wf @ A[lo:hi][flips]
                    t = st[4] + Wf @ b[lo:hi][flips]
                    n = st[5] + 1
                    self.rank_updates += 1
                else:
                    st = None
            else:
                st = None
            if st is None:
                mf = m.to(W.dtype)
                T = W @ (A[lo:hi] * mf[:, None])
                t = W @ (b[lo:hi] * mf) + bl
                n = 0
                self.full_products += 1
            self._state[j] = (W, bl, m, T, t, n)
            outs.append(torch.addmv(t, T, v))
            tans.append(T)
        return outs, tans


@dataclass(frozen=True)
class HyperAffine:
    """Ψ_d's hidden pre-activations as an affine function of the latent c and the normalised force ũ, for one
    model and object: pre = A_c c + A_u ũ + b0 (stacked over the hyper-network's MLPs), since z = fc2([c ; ũ])
    is affine and the first layer of each MLP sees [z ; α]. Computed once per estimator (:meth:`of`), so that a
    frame's :class:`VirdoLatentProblem` costs only ``pre_activation``; like the estimator's cached θ_o it
    holds the weights of the moment it was made.
    """

    obj_idx: int
    A_c: Tensor  # (Σ hidden, k) float64
    A_u: Tensor  # (Σ hidden, 3) float64
    b0: Tensor  # (Σ hidden,) float64
    u_mean: Tensor  # (3,) float64
    u_std: Tensor  # (3,) float64
    lasts: list[tuple[Tensor, Tensor]]  # each MLP's last layer (weight, bias), float32
    spans: list[tuple[int, int]]  # rows lo:hi of each MLP in the stack
    shapes: tuple[tuple[int, int], ...]  # the hypo-network's (out, in) layers as θ_d has them (3 outputs)
    linear: bool = False
    folds: tuple[Tensor, ...] = ()
    """The linear head: the last hypo layer's MLP outputs (weight, bias of its weight target; weight, bias of its
    bias target) rearranged j-major, (3, …), so that folding with ũ is one vector–matrix product each."""
    _cache: dict[bytes, list[tuple[Tensor, Tensor]]] = field(default_factory=dict, compare=False, repr=False)
    _pre: dict[str, tuple[Tensor, Tensor]] = field(default_factory=dict, compare=False, repr=False)
    _pattern: _PatternCache = field(default_factory=_PatternCache, compare=False, repr=False)
    """The linear head (``deform_head == "linear"``): A_u is empty (z does not see the force) and the MLPs of
    the last hypo layer generate J (9 outputs); :meth:`lasts_for` folds those MLPs' last layers with ũ, which
    is the same as folding their output (the fold is linear), so θ_d comes out with 3 outputs."""

    @classmethod
    def of(cls, model: VirdoModel, obj_idx: int) -> HyperAffine:
        k = model.config.contact_dim
        m = model.config.force_code_dim
        with torch.no_grad():
            fc2 = model.force.fc2
            Wc = fc2.weight[:, :k].double()  # (m, k)
            Wu = fc2.weight[:, k:].double()  # (m, 3)
            b2 = fc2.bias.double()
            alpha = model.object_codes.weight[int(obj_idx)].double()
            Ac, Au, b0, lasts = [], [], [], []
            for net in model.deform_hyper.nets:
                first: nn.Linear = net[0]  # type: ignore[index]
                last: nn.Linear = net[2]  # type: ignore[index]
                W1 = first.weight.double()
                Ac.append(W1[:, :m] @ Wc)
                Au.append(W1[:, :m] @ Wu)
                b0.append(W1[:, :m] @ b2 + W1[:, m:] @ alpha + first.bias.double())
                lasts.append((last.weight.detach(), last.bias.detach()))
            bounds = np.cumsum([0] + [a.shape[0] for a in Ac])
            linear = bool(model.linear_head)
            shapes = list(model.deform_hyper.shapes)
            folds: tuple[Tensor, ...] = ()
            if linear:
                shapes[-1] = (3, shapes[-1][1])
                width = shapes[-1][1]
                (Ww, bw), (Wb, bb) = lasts[-2], lasts[-1]  # the last hypo layer's weight and bias targets
                folds = (Ww.reshape(3, 3, -1).transpose(0, 1).reshape(3, -1).contiguous(),
                         bw.reshape(3, 3, width).transpose(0, 1).reshape(3, -1).contiguous(),
                         Wb.reshape(3, 3, -1).transpose(0, 1).reshape(3, -1).contiguous(),
                         bb.reshape(3, 3).t().contiguous())
            return cls(
                int(obj_idx), torch.cat(Ac), torch.cat(Au), torch.cat(b0), model.u_mean.detach().double().clone(),
                model.u_std.detach().double().clone(), lasts,
                [(int(a), int(b)) for a, b in itertools.pairwise(bounds)], tuple(shapes), linear, folds,
            )

    def lasts_for(self, force_N: np.ndarray | None) -> list[tuple[Tensor, Tensor]]:
        """The MLPs' last layers for a force (3,) N: as they are for the paper head; for the linear head, those
        of the last hypo layer's weight and bias contracted with ũ = u / u_std."""
        if not self.linear:
            return self.lasts
        if force_N is None:
            raise InferenceError("the linear deformation head needs a force: estimating the force jointly with "
                                 "c is supported for the paper head only")
        u = np.asarray(force_N, dtype=np.float64).reshape(3)
        key = u.tobytes()
        hit = self._cache.get(key)
        if hit is not None:  # a frame's problem and its mesh use the same force
            return hit
        ut = torch.as_tensor(u / self.u_std.numpy(), dtype=torch.float32)
        out = list(self.lasts)
        width = self.shapes[-1][1]
        hid = self.lasts[-1][0].shape[1]
        Fw, Fbw, Fb, Fbb = self.folds
        out[-2] = ((ut @ Fw).reshape(3 * width, hid), ut @ Fbw)  # J's rows contracted with ũ
        out[-1] = ((ut @ Fb).reshape(3, hid), ut @ Fbb)
        self._cache.clear()
        self._cache[key] = out
        return out

    def theta(self, c: np.ndarray, force_N: np.ndarray) -> HypoParams:
        """θ_d (batch 1, float32) for a contact feature c (k,) and a force (3,) N: the hyper-network's value,
        one product per MLP instead of its module calls."""
        A, b = self.pre_activation(force_N)
        with torch.no_grad():
            v = torch.as_tensor(np.asarray(c, dtype=np.float32))
            outs, _ = self._pattern.evaluate(self.spans, self.lasts_for(force_N), A, b, v)
            return HypoParams(*self.pack(outs))

    def theta_at(
        self, A: Tensor, b: Tensor, v: Tensor, lasts: Sequence[tuple[Tensor, Tensor]] | None = None
    ) -> HypoParams:
        """θ_d at v for the pre-activation map (A, b) of :meth:`pre_activation` and the last layers of
        :meth:`lasts_for` (None: the paper head's own) (differentiable in v: the Adam baseline
        back-propagates through it)."""
        if lasts is None:
            if self.linear:
                raise InferenceError("theta_at: the linear deformation head needs the lasts of a force")
            lasts = self.lasts
        hidden = torch.relu(torch.addmv(b, A, v))
        outs = [W @ hidden[lo:hi] + bl for (lo, hi), (W, bl) in zip(self.spans, lasts, strict=True)]
        return HypoParams(*self.pack(outs))

    def pack(
        self, outs: Sequence[Tensor], *, tangent: bool = False
    ) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
        """The MLPs' flat outputs (weight, bias, weight, … in layer order) as HypoParams tensors (batch 1); with
        ``tangent``, each output has a leading direction axis that is kept."""
        weights, biases = [], []
        lead = (outs[0].shape[0],) if tangent else ()
        for li, (o, i) in enumerate(self.shapes):
            weights.append(outs[2 * li].reshape(*lead, 1, o, i))
            biases.append(outs[2 * li + 1].reshape(*lead, 1, o))
        return tuple(weights), tuple(biases)

    def pre_activation(self, force_N: np.ndarray | None) -> tuple[Tensor, Tensor]:
        """(A, b) float32 with pre = A v + b: v = c for a given force (3,) N, or v = [c ; u_N] (k + 3) when
        ``force_N`` is None (the force estimated with c)."""
        with torch.no_grad():
            if self.linear:  # z does not see the force (it enters through the folded last layer)
                if force_N is None:
                    self.lasts_for(None)  # raises: joint force estimation needs the paper head
                return self._fixed_pre("linear", lambda: (self.A_c, self.b0))
            if force_N is None:  # ũ = (u − ū)/σ_u: A_u ũ = (A_u/σ_u) u − A_u (ū/σ_u)
                return self._fixed_pre("joint", lambda: (torch.cat([self.A_c, self.A_u / self.u_std], dim=1),
                                                         self.b0 - self.A_u @ (self.u_mean / self.u_std)))
            u = torch.as_tensor(np.asarray(force_N, dtype=np.float64).reshape(3))
            A = self.A_c
            b = self.b0 + self.A_u @ ((u - self.u_mean) / self.u_std)
            return A.float().contiguous(), b.float().contiguous()


    def _fixed_pre(self, name: str, make: Callable[[], tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
        """A force-independent (A, b), made once in float32: the same tensors for every frame, which keeps
        :class:`_PatternCache` warm from frame to frame."""
        hit = self._pre.get(name)
        if hit is None:
            A, b = make()
            hit = self._pre[name] = (A.float().contiguous(), b.float().contiguous())
        return hit

    def theta_and_tangents(
        self, A: Tensor, b: Tensor, v: Tensor, lasts: Sequence[tuple[Tensor, Tensor]]
    ) -> tuple[HypoParams, HypoParams]:
        """θ_d at v (d,) for (A, b) of :meth:`pre_activation` and ``lasts`` of :meth:`lasts_for`, and its d
        tangents (a tangent HypoParams, leading axis d), through the pattern cache (no autograd)."""
        outs, tans = self._pattern.evaluate(self.spans, lasts, A, b, v)
        w, bb = self.pack(outs)
        dw, db = self.pack([T.t() for T in tans], tangent=True)
        return HypoParams(w, bb), HypoParams(dw, db)


class VirdoLatentProblem(LatentProblem):
    """The VIRDO latent problem of one frame: residuals ``s(x_i; v)`` at the observed points.

    model: a :class:`~virdo_est.model.VirdoModel` (its weights are read, never changed); ``obj_idx``: the
    object's index in the model's table; ``theta_o``: θ_o of that object (B = 1), computed once per object by
    the caller; ``points`` (N, 3) float32, *normalised* object frame; ``force_N`` (3,) newtons, object frame
    (the fixture's reaction) — required unless ``estimate_force``; ``free_points`` (M, 3) normalised, samples
    on the camera rays in front of the observed surface, each adding ``free_weight · min(s, 0)``;
    ``prior`` over the variable v; ``affine``: the model's :class:`HyperAffine` for this object (made here when
    None; an estimator passes the one it keeps).

    The variable v is c (k,) or, with ``estimate_force=True``, ``[c ; u_N]`` (k + 3): z = fc2([c ; ũ]) with
    ũ = (u − ū)/σ_u is affine in v, so each hyper-network MLP's hidden pre-activation is ``A v + b`` with A
    and b computed here once (from ``affine``); a linearisation then costs one pass of Ψ_d's last layers with
    d + 1 columns, a forward-mode pass of D with d tangents and one forward + reverse pass of O.
    """

    def __init__(
        self,
        model: VirdoModel,
        *,
        obj_idx: int,
        theta_o: HypoParams,
        points: np.ndarray | Tensor,
        force_N: np.ndarray | None = None,
        estimate_force: bool = False,
        free_points: np.ndarray | Tensor | None = None,
        free_weight: float = 1.0,
        prior: LatentPrior | None = None,
        affine: HyperAffine | None = None,
    ) -> None:
        k = model.config.contact_dim
        pts = points if isinstance(points, Tensor) else torch.as_tensor(np.asarray(points, np.float32))
        if pts.dim() != 2 or pts.shape[1] != 3:
            raise InferenceError(f"observed points must be (N, 3), got {tuple(pts.shape)}")
        free = None
        if free_points is not None:
            free = (
                free_points if isinstance(free_points, Tensor)
                else torch.as_tensor(np.asarray(free_points, np.float32))
            )
            if free.dim() != 2 or free.shape[1] != 3:
                raise InferenceError(f"free-space points must be (M, 3), got {tuple(free.shape)}")
            if free.shape[0] == 0:
                free = None
        if not estimate_force:
            if force_N is None:
                raise InferenceError("force_N is required unless estimate_force=True")
            u = np.asarray(force_N, dtype=np.float64).reshape(-1)
            if u.shape != (3,) or not np.all(np.isfinite(u)):
                raise InferenceError(f"force_N must be 3 finite newtons, got {force_N!r}")
        self.model = model
        self.k = k
        self.estimate_force = bool(estimate_force)
        self._dim = k + 3 if estimate_force else k
        self.prior = prior
        if prior is not None and prior.mean.shape != (self._dim,):
            raise InferenceError(f"prior mean must be ({self._dim},), got {prior.mean.shape}")
        self.theta_o = theta_o.detach()
        self.n_data = int(pts.shape[0])
        self.n_free = int(free.shape[0]) if free is not None else 0
        self.free_weight = float(free_weight)
        x = pts.float() if free is None else torch.cat([pts.float(), free.float()], dim=0)
        self.x = x.unsqueeze(0).contiguous()  # (1, N + M, 3)
        aff = affine if affine is not None else HyperAffine.of(model, obj_idx)
        if aff.obj_idx != int(obj_idx):
            raise InferenceError(f"the HyperAffine is for object {aff.obj_idx}, not {obj_idx}")
        self._aff = aff
        # stacked over the target tensors (one pre-activation product per evaluation); rows lo:hi of target j
        self._A_all, self._b_all = aff.pre_activation(None if estimate_force else u)
        self._lasts = aff.lasts_for(None if estimate_force else u)
        self.last_linearization: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def num_data(self) -> int:
        return self.n_data

    # -- θ_d(v) and its tangents
    def _theta(self, v: Tensor) -> HypoParams:
        if torch.is_grad_enabled():  # differentiable (Adam back-propagates through θ_d; jacfwd pushes tangents)
            return self._aff.theta_at(self._A_all, self._b_all, v, self._lasts)
        return self._aff.theta_and_tangents(self._A_all, self._b_all, v, self._lasts)[0]  # evaluate(): no grad

    def _theta_with_tangents(self, v: Tensor) -> tuple[HypoParams, HypoParams]:
        return self._aff.theta_and_tangents(self._A_all, self._b_all, v, self._lasts)

    def _finish(self, s: Tensor) -> Tensor:
        if self.n_free == 0:
            return s
        free = torch.clamp(s[self.n_data :], max=0.0) * self.free_weight
        return torch.cat([s[: self.n_data], free])

    def residuals(self, c: Tensor) -> Tensor:
        """v (d,) float32 → (N + M,) float32: deformed SDF at the observed points, then free-space terms."""
        theta_d = self._theta(c.float())
        x = self.x
        y = x + hypo_forward(x, theta_d)
        s = hypo_forward(y, self.theta_o).reshape(-1)
        return self._finish(s)

    def evaluate_many(self, cs: np.ndarray) -> np.ndarray:
        """Residuals (B, N + M) float64 at B variables cs (B, d) in one batched pass: θ_d of all B from one
        product per hyper-network MLP (the ReLU patterns differ from variable to variable, so the pattern
        cache, which serves one variable at a time, is not used), then D and O over the B point sets at once.
        A cold start ranks the training codes with it: one call instead of B evaluations."""
        cs = np.asarray(cs, dtype=np.float32).reshape(-1, self._dim)
        B = len(cs)
        if B == 0:
            return np.zeros((0, self.n_data + self.n_free))
        with torch.no_grad():
            V = torch.as_tensor(cs)
            hidden = torch.relu(torch.addmm(self._b_all, V, self._A_all.t()))  # (B, Σ hidden)
            outs = [torch.addmm(bl, hidden[:, lo:hi], W.t())
                    for (lo, hi), (W, bl) in zip(self._aff.spans, self._lasts, strict=True)]
            weights, biases = [], []
            for li, (o, i) in enumerate(self._aff.shapes):
                weights.append(outs[2 * li].reshape(B, o, i))
                biases.append(outs[2 * li + 1].reshape(B, o))
            theta_d = HypoParams(tuple(weights), tuple(biases))
            x = self.x.expand(B, -1, -1)
            y = x + hypo_forward(x, theta_d)
            theta_o = HypoParams(tuple(w.expand(B, -1, -1) for w in self.theta_o.weights),
                                 tuple(b.expand(B, -1) for b in self.theta_o.biases))
            s = hypo_forward(y, theta_o)[..., 0]  # (B, N + M)
            if self.n_free:
                s = torch.cat([s[:, : self.n_data], torch.clamp(s[:, self.n_data :], max=0.0) * self.free_weight],
                              dim=1)
        return s.double().numpy()

    def linearize(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (N + M,) and the exact Jacobian (N + M, d) at v, float64.

        s_i = O(x_i + D(x_i; θ_d(v))): one forward pass of D keeping its activations, ∇O at the displaced
        points by a hand-written reverse pass, then that cotangent is pulled back through D; at each layer the
        d tangent weights of θ_d contract with the activations and the back-propagated signal (about six
        D-passes of work in all, against nine for forward mode).
        """
        with torch.no_grad():
            v = torch.as_tensor(np.asarray(c, dtype=np.float32))
            theta_d, dtheta = self._theta_with_tangents(v)
            x = self.x[0]
            # forward through D, keeping the inputs of every layer and the ReLU masks
            h = x
            inputs: list[Tensor] = []
            masks: list[Tensor] = []
            L = theta_d.num_layers
            for i in range(L):
                inputs.append(h)
                a = torch.addmm(theta_d.biases[i][0], h, theta_d.weights[i][0].t())
                if i < L - 1:
                    mask = a > 0
                    masks.append(mask)
                    h = a * mask
                else:
                    h = a
            y = x + h
            s, delta = _mlp_value_and_input_grad(y, self.theta_o)  # (N,), (N, 3) = ∂s/∂(D out)
            n, d = x.shape[0], self._dim
            J = torch.zeros((n, d), dtype=x.dtype)
            for i in range(L - 1, -1, -1):
                dW = dtheta.weights[i][:, 0]  # (d, out, in)
                db = dtheta.biases[i][:, 0]  # (d, out)
                out_f, in_f = dW.shape[1], dW.shape[2]
                # Σ_o δ[n, o] (dW_j h_n)[o]  =  Σ_in (δ_n dW_j)[in] h_n[in]
                if in_f <= out_f:
                    q = delta @ dW.permute(1, 0, 2).reshape(out_f, d * in_f)  # (N, d·in)
                    J += torch.bmm(q.view(n, d, in_f), inputs[i].unsqueeze(2)).squeeze(2)
                else:
                    p = inputs[i] @ dW.permute(2, 0, 1).reshape(in_f, d * out_f)  # (N, d·out)
                    J += torch.bmm(p.view(n, d, out_f), delta.unsqueeze(2)).squeeze(2)
                J += delta @ db.t()
                if i > 0:
                    delta = (delta @ theta_d.weights[i][0]) * masks[i - 1]
            if self.n_free:
                inside = (s[self.n_data :] < 0).to(s.dtype) * self.free_weight
                J[self.n_data :] *= inside.unsqueeze(1)
            r = self._finish(s)
        out = r.double().numpy(), J.double().numpy()
        self.last_linearization = (np.asarray(c, dtype=np.float64).copy(), *out)
        return out

    def residual_near(self, v: np.ndarray) -> float:
        """Mean |r_data| at v from the last linearisation (first order; exact evaluation if there is none)."""
        if self.last_linearization is None:
            return float(np.abs(self.evaluate(v)[: self.n_data]).mean())
        v0, r, J = self.last_linearization
        dv = np.asarray(v, dtype=np.float64) - v0
        return float(np.abs(r[: self.n_data] + J[: self.n_data] @ dv).mean())


def _mlp_value_and_input_grad(x: Tensor, params: HypoParams) -> tuple[Tensor, Tensor]:
    """A scalar-output hypo-network (B = 1) at x (N, 3): value (N,) and its gradient w.r.t. x (N, 3).

    One forward pass keeping the ReLU masks and one hand-written reverse pass (no autograd graph).
    """
    h = x
    masks = []
    last = params.num_layers - 1
    for i, (w, b) in enumerate(zip(params.weights, params.biases, strict=True)):
        h = torch.addmm(b[0], h, w[0].t())
        if i < last:
            mask = h > 0
            masks.append(mask)
            h = h * mask
    value = h[:, 0]
    g = params.weights[last][0].expand(x.shape[0], -1)  # (N, H) = ∂out/∂h_last
    for i in range(last - 1, -1, -1):
        g = (g * masks[i]) @ params.weights[i][0]
    return value, g
