"""Latent Kalman filter and RTS smoother: consistency, SPD covariances, gating, guards, smoother ≤ filter."""

from __future__ import annotations

import numpy as np
import pytest

from virdo_est.errors import ConfigError
from virdo_est.filter import FilterConfig, FilterStatus, LatentFilter

K = 4
DT_NS = 33_333_333


def _simulate(rng: np.random.Generator, T: int, q: float, r: float, motion: str = "random_walk"):
    dt = DT_NS * 1e-9
    c = np.zeros((T, K))
    v = rng.normal(0, 1.0, K) if motion == "constant_velocity" else np.zeros(K)
    c[0] = rng.normal(0, 1, K)
    for t in range(1, T):
        if motion == "random_walk":
            c[t] = c[t - 1] + rng.normal(0, q * np.sqrt(dt), K)
        else:
            v = v + rng.normal(0, q * np.sqrt(dt), K)
            c[t] = c[t - 1] + v * dt
    Rs = []
    zs = []
    for t in range(T):
        A = rng.normal(0, 1, (K, K))
        R = r**2 * (A @ A.T / K + 0.2 * np.eye(K))  # a different, non-diagonal R each frame
        Rs.append(R)
        zs.append(rng.multivariate_normal(c[t], R))
    return c, np.array(zs), np.array(Rs)


@pytest.mark.parametrize("motion", ["random_walk", "constant_velocity"])
def test_covariance_stays_spd_and_smoother_never_exceeds_filter(motion: str) -> None:
    rng = np.random.default_rng(1)
    truth, zs, Rs = _simulate(rng, 400, q=1.0, r=0.3, motion=motion)
    filt = LatentFilter(K, FilterConfig(motion=motion, process_noise=1.0, gate_probability=0.999999))
    for t, (z, R) in enumerate(zip(zs, Rs, strict=True)):
        step = filt.step(z, R, t * DT_NS)
        assert step is not None
        P = step.P
        assert np.allclose(P, P.T, atol=0.0)
        assert np.linalg.eigvalsh(P).min() > 0
    xf, Pf = filt.filtered()
    xs, Ps = filt.smooth()
    for t in range(len(zs)):
        assert np.allclose(Ps[t], Ps[t].T)
        assert np.linalg.eigvalsh(Ps[t]).min() > 0
        # smoother covariance ≤ filter covariance in the PSD order (hence every variance too)
        assert np.linalg.eigvalsh(Pf[t] - Ps[t]).min() > -1e-12
        assert np.all(np.diag(Ps[t]) <= np.diag(Pf[t]) + 1e-12)
    # against the simulated truth: raw > filter > smoother
    err_raw = np.sqrt(np.mean((zs - truth) ** 2))
    err_f = np.sqrt(np.mean((xf - truth) ** 2))
    err_s = np.sqrt(np.mean((xs - truth) ** 2))
    assert err_f < 0.9 * err_raw
    assert err_s < 0.9 * err_f


def test_filter_is_consistent_nees_near_dimension() -> None:
    rng = np.random.default_rng(2)
    truth, zs, Rs = _simulate(rng, 1500, q=0.8, r=0.05)
    # the simulated R is exact here, so no inflation: the filter must then be consistent
    filt = LatentFilter(K, FilterConfig(process_noise=0.8, measurement_inflation=1.0, gate_probability=0.999999))
    nees = []
    for t, (z, R) in enumerate(zip(zs, Rs, strict=True)):
        filt.step(z, R, t * DT_NS)
        if t > 20:
            e = filt.x - truth[t]
            nees.append(e @ np.linalg.solve(filt.P, e))
    assert 0.8 * K < np.mean(nees) < 1.25 * K


def test_outlier_is_gated_not_fused_and_repeated_outliers_reset() -> None:
    rng = np.random.default_rng(3)
    _truth, zs, Rs = _simulate(rng, 30, q=0.5, r=0.02)
    filt = LatentFilter(K, FilterConfig(process_noise=0.5, max_consecutive_gated=3))
    for t in range(20):
        filt.step(zs[t], Rs[t], t * DT_NS)
    prior = filt.predict(20 * DT_NS)
    assert prior is not None
    step = filt.step(zs[20] + 5.0, Rs[20], 20 * DT_NS)
    assert step is not None
    assert step.status is FilterStatus.GATED
    assert step.nis > filt.gate
    assert np.allclose(filt.x, prior[0])  # the outlier did not move the state
    # a good frame after one outlier is fused again
    step = filt.step(zs[21], Rs[21], 21 * DT_NS)
    assert step is not None
    assert step.status is FilterStatus.FUSED
    # the object really moved: three gated frames in a row → reset to the measurement, new segment
    seg = step.segment
    statuses = [filt.step(zs[t] + 5.0, Rs[t], t * DT_NS).status for t in (22, 23, 24)]  # type: ignore[union-attr]
    assert statuses == [FilterStatus.GATED, FilterStatus.GATED, FilterStatus.RESET]
    assert np.allclose(filt.x, zs[24] + 5.0)
    assert filt.history[-1].segment == seg + 1  # type: ignore[union-attr]
    # smoothing still works across the reset and stays finite
    xs, Ps = filt.smooth()
    assert np.all(np.isfinite(xs))
    assert np.all(np.isfinite(Ps))


def test_nan_measurements_skip_and_uninitialised_frames_have_no_state() -> None:
    filt = LatentFilter(K)
    assert filt.step(None, None, 0) is None
    assert filt.step(np.full(K, np.nan), np.eye(K), DT_NS) is None
    assert filt.predict(2 * DT_NS) is None
    s = filt.step(np.zeros(K), 0.01 * np.eye(K), 2 * DT_NS)
    assert s is not None
    assert s.status is FilterStatus.INITIALISED
    s = filt.step(np.array([np.nan, 0, 0, 0]), 0.01 * np.eye(K), 3 * DT_NS)
    assert s is not None
    assert s.status is FilterStatus.SKIPPED
    P_before = s.P.copy()
    s = filt.step(np.zeros(K), -np.eye(K), 4 * DT_NS)  # not SPD → skipped
    assert s is not None
    assert s.status is FilterStatus.SKIPPED
    assert np.trace(s.P) > np.trace(P_before)  # prediction only: uncertainty grows
    xs, _ = filt.smooth()
    assert np.all(np.isnan(xs[:2]))
    assert np.all(np.isfinite(xs[2:]))


def test_divergence_guard_resets() -> None:
    filt = LatentFilter(K, FilterConfig(process_noise=1.0, max_state_std=0.5))
    filt.step(np.zeros(K), 0.01 * np.eye(K), 0)
    # ten seconds without a measurement: the state std grows past the guard → state dropped, next frame resets
    assert filt.step(None, None, 10_000_000_000) is None
    s = filt.step(np.ones(K), 0.01 * np.eye(K), 10_033_000_000)
    assert s is not None
    assert s.status is FilterStatus.RESET
    assert np.allclose(filt.x, 1.0)


def test_process_noise_scales_with_time_step() -> None:
    filt = LatentFilter(K, FilterConfig(process_noise=2.0))
    F, Q = filt.transition(0.5)
    assert np.allclose(F, np.eye(K))
    assert np.allclose(Q, 4.0 * 0.5 * np.eye(K))
    cv = LatentFilter(K, FilterConfig(motion="constant_velocity", process_noise=2.0))
    F, Q = cv.transition(0.1)
    x = np.r_[np.zeros(K), np.ones(K)]
    assert np.allclose((F @ x)[:K], 0.1)
    assert np.linalg.eigvalsh(Q).min() > 0


def test_bad_config_and_measurement_shape() -> None:
    with pytest.raises(ConfigError, match="motion"):
        FilterConfig(motion="ballistic")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="process_noise"):
        FilterConfig(process_noise=-1.0)
    filt = LatentFilter(K)
    with pytest.raises(Exception, match="measurement must be"):
        filt.step(np.zeros(3), np.eye(3), 0)
