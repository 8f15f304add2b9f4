"""Latent solvers on a stand-in problem of known structure (a sphere whose centre and radius are affine in c).

s(x; c) = |x − (m0 + A c)| − (r0 + b·c): the points of a partial view sampled on the true sphere with radial
noise ε ~ N(0, σ²) have residual exactly ε at the true c, so the Laplace covariance can be checked by χ².
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.stats import chi2

from virdo_est.errors import ConfigError
from virdo_est.infer import (
    AdamConfig,
    AdamSolver,
    GaussNewtonSolver,
    LatentPrior,
    LatentProblem,
    LevenbergMarquardtSolver,
    LMConfig,
    SolveStatus,
    robust_weights,
)

K = 4
RNG_A = np.random.default_rng(123)
M = RNG_A.normal(0, 0.3, (4, K))  # c → (centre offset (3), radius offset (1)): invertible
M0 = np.array([0.1, -0.05, 0.0, 0.5])


class SphereProblem(LatentProblem):
    def __init__(self, points: np.ndarray, prior: LatentPrior | None = None) -> None:
        self.x = torch.as_tensor(points, dtype=torch.float32)
        self.M = torch.as_tensor(M, dtype=torch.float32)
        self.M0 = torch.as_tensor(M0, dtype=torch.float32)
        self.prior = prior

    @property
    def dim(self) -> int:
        return K

    @property
    def num_data(self) -> int:
        return int(self.x.shape[0])

    def residuals(self, c: torch.Tensor) -> torch.Tensor:
        p = self.M0 + self.M @ c
        return torch.linalg.norm(self.x - p[:3], dim=-1) - p[3]


def sphere_view(c: np.ndarray, n: int, sigma: float, rng: np.random.Generator, outliers: float = 0.0):
    """n points on the cap facing +z (a partial view) of the sphere of code c, radial noise σ."""
    p = M0 + M @ c
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius = p[3] + rng.normal(0, sigma, n)
    if outliers:
        bad = rng.random(n) < outliers
        radius[bad] += rng.uniform(0.1, 0.3, bad.sum())
    return p[:3] + d * radius[:, None]


def weak_prior() -> LatentPrior:
    return LatentPrior.isotropic(np.zeros(K), 10.0)


def test_lm_recovers_codes_within_reported_covariance_chi2() -> None:
    rng = np.random.default_rng(0)
    sigma = 0.003
    solver = LevenbergMarquardtSolver(LMConfig(noise_sigma=sigma, robust="huber", max_iterations=30))
    stats = []
    for _ in range(150):
        c_true = rng.normal(0, 0.3, K)
        prob = SphereProblem(sphere_view(c_true, 300, sigma, rng), prior=weak_prior())
        res = solver.solve(prob, init=np.zeros(K))
        assert res.status is SolveStatus.CONVERGED, res.message
        e = res.c - c_true
        stats.append(e @ np.linalg.solve(res.covariance, e))
    stats = np.array(stats)
    # χ²_k: mean k, and the 95 % quantile holds ~95 % of the frames
    assert 0.75 * K < stats.mean() < 1.3 * K
    assert 0.9 < np.mean(stats < chi2.ppf(0.95, K)) <= 1.0


def test_warm_start_needs_no_more_iterations_than_cold() -> None:
    rng = np.random.default_rng(1)
    solver = LevenbergMarquardtSolver(LMConfig(noise_sigma=0.003, max_iterations=30))
    t = np.linspace(0, 0.25, 40)  # a smooth sequence: 30 Hz frames of a slow motion
    codes = np.stack([0.4 * np.sin(2 * np.pi * t + ph) for ph in (0, 1, 2, 3)], axis=1)
    prev = None
    warm_its, cold_its = [], []
    for c_true in codes:
        prob = SphereProblem(sphere_view(c_true, 300, 0.003, rng), prior=weak_prior())
        cold = solver.solve(prob, init=np.zeros(K))
        warm = solver.solve(prob, init=prev if prev is not None else np.zeros(K))
        assert cold.ok
        assert warm.ok
        assert np.allclose(cold.c, warm.c, atol=5 * np.sqrt(np.diag(cold.covariance)).max())
        warm_its.append(warm.iterations)
        cold_its.append(cold.iterations)
        prev = warm.c
    assert all(w <= c for w, c in zip(warm_its[1:], cold_its[1:], strict=True))
    assert np.mean(warm_its[1:]) < np.mean(cold_its[1:])


def test_robust_loss_resists_outliers() -> None:
    rng = np.random.default_rng(2)
    errs = {"none": [], "huber": [], "cauchy": []}
    for _ in range(10):
        c_true = rng.normal(0, 0.3, K)
        pts = sphere_view(c_true, 400, 0.003, rng, outliers=0.15)
        for kind, out in errs.items():
            res = LevenbergMarquardtSolver(LMConfig(noise_sigma=0.003, robust=kind, max_iterations=30)).solve(
                SphereProblem(pts, prior=weak_prior()), init=np.zeros(K)
            )
            out.append(np.linalg.norm(res.c - c_true))
    assert np.mean(errs["huber"]) < 0.5 * np.mean(errs["none"])
    assert np.mean(errs["cauchy"]) < 0.5 * np.mean(errs["none"])


def test_gauss_newton_and_adam_baseline_reach_the_truth() -> None:
    rng = np.random.default_rng(3)
    c_true = rng.normal(0, 0.2, K)
    prob = SphereProblem(sphere_view(c_true, 300, 0.002, rng), prior=weak_prior())
    gn = GaussNewtonSolver(LMConfig(noise_sigma=0.002)).solve(prob, init=np.zeros(K))
    assert gn.ok
    assert np.linalg.norm(gn.c - c_true) < 0.05
    adam = AdamSolver(AdamConfig(steps=300)).solve(prob)
    assert adam.status is SolveStatus.MAX_ITERATIONS
    assert adam.iterations == 300
    # the paper's loss went down from the cold start, and the estimate moved towards the truth
    r0 = prob.evaluate(np.zeros(K))
    assert adam.residual < 0.5 * np.abs(r0).mean()
    assert np.linalg.norm(adam.c - c_true) < 0.5 * np.linalg.norm(c_true)
    assert np.all(np.isfinite(adam.covariance))


def test_default_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(4)
    prob = SphereProblem(sphere_view(np.zeros(K), 50, 0.0, rng))
    c = rng.normal(0, 0.1, K)
    r, J = prob.linearize(c)
    h = 1e-3
    Jfd = np.stack([(prob.evaluate(c + h * e) - prob.evaluate(c - h * e)) / (2 * h) for e in np.eye(K)], 1)
    assert np.allclose(J, Jfd, atol=2e-3)
    assert np.allclose(r, prob.evaluate(c))


class NaNProblem(SphereProblem):
    def residuals(self, c: torch.Tensor) -> torch.Tensor:
        return super().residuals(c) * torch.nan


def test_failures_are_reported_not_raised() -> None:
    rng = np.random.default_rng(5)
    empty = SphereProblem(np.zeros((0, 3)))
    res = LevenbergMarquardtSolver().solve(empty)
    assert res.status is SolveStatus.NO_DATA
    assert not res.ok
    assert np.all(np.isnan(res.c))
    assert AdamSolver().solve(empty).status is SolveStatus.NO_DATA
    res = LevenbergMarquardtSolver().solve(NaNProblem(sphere_view(np.zeros(K), 50, 0.0, rng)))
    assert res.status is SolveStatus.NON_FINITE
    assert not res.ok


def test_bad_solver_config() -> None:
    with pytest.raises(ConfigError, match="robust"):
        LMConfig(robust="l1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_iterations"):
        LMConfig(max_iterations=0)
    with pytest.raises(ConfigError, match="adam"):
        AdamConfig(lr=-1.0)
    with pytest.raises(ConfigError, match="prior sigma"):
        LatentPrior.isotropic(np.zeros(K), 0.0)


def test_data_weight_is_a_smaller_noise_for_the_information_not_for_the_outlier_threshold() -> None:
    """``LMConfig.data_weight`` λ: without a robust loss the solve equals one at σ/√λ (the same problem: cost, step
    and covariance scale alike; 1e-8 covers float64 round-off over a few iterations), and the weight pulls the
    estimate off the prior towards the points; the robust loss's threshold stays at σ."""
    rng = np.random.default_rng(7)
    c_true = rng.normal(0, 0.3, K)
    prior = LatentPrior.isotropic(np.zeros(K), 0.05)  # a prior that matters against the points
    pts = sphere_view(c_true, 200, 0.002, rng)
    prob = SphereProblem(pts, prior=prior)
    base = LMConfig(noise_sigma=0.01, robust="none", max_iterations=40, step_tolerance=1e-6, cost_tolerance=1e-9,
                    covariance_scale="fixed")
    weighted = LevenbergMarquardtSolver(replace(base, data_weight=25.0)).solve(prob, init=np.zeros(K))
    small = LevenbergMarquardtSolver(replace(base, noise_sigma=0.002)).solve(prob, init=np.zeros(K))
    assert np.allclose(weighted.c, small.c, atol=1e-8)
    assert np.allclose(weighted.covariance, small.covariance, rtol=1e-6, atol=1e-12)
    assert weighted.cost == pytest.approx(small.cost, rel=1e-8)
    # the weight pulls the estimate off the prior towards the points' code
    plain = LevenbergMarquardtSolver(base).solve(prob, init=np.zeros(K))
    assert np.linalg.norm(weighted.c - c_true) < 0.5 * np.linalg.norm(plain.c - c_true)
    # Cauchy: the solver's IRLS weights and cost take r/σ whatever the weight (λ × the cost at σ): a point
    # 0.006 off (3σ/√λ, an outlier at 0.002) keeps the weight of 0.6σ at σ = 0.01
    cauchy = replace(base, robust="cauchy", data_weight=25.0)
    r = np.array([0.0, 0.006, 0.03])
    cost, w = LevenbergMarquardtSolver(cauchy)._cost(r, np.zeros(K), None)
    want_w, rho = robust_weights(r / 0.01, "cauchy", cauchy.robust_scale)
    assert np.allclose(w, want_w)
    assert cost == pytest.approx(25.0 * rho.sum())
    assert w[1] > 0.9 > 0.5 > robust_weights(np.array([0.006 / 0.002]), "cauchy", cauchy.robust_scale)[0][0]
