"""The rest detector of ``--tare auto`` (calibration/rest.py): a slow load ramp out of rest is not taken for rest,
pure rest is found whole, the same defaults hold from 0.01 to 0.2 N of sensor noise (white or low-pass filtered),
and a stream that never rests is a clear error."""

from __future__ import annotations

import numpy as np
import pytest

from calibration import CalibrationError, tare
from calibration.rest import RestConfig, find_rest, tare_at_rest

RATE = 500.0
BIAS_F = np.array([1.3, -0.7, 2.1])
BIAS_T = np.array([0.04, -0.025, 0.015])


def _noise(rng: np.random.Generator, n: int, sigma: float, rho: float) -> np.ndarray:
    """(n, 3) noise of std ``sigma``: white (rho = 0) or AR(1) with lag-1 correlation ``rho`` (a filtered sensor)."""
    e = rng.normal(0.0, sigma, (n, 3))
    if rho:
        out = np.empty_like(e)
        out[0] = e[0]
        for i in range(1, n):
            out[i] = rho * out[i - 1] + np.sqrt(1 - rho * rho) * e[i]
        e = out
    return e


def _stream(profile: np.ndarray, sigma: float, *, seed: int, rho: float = 0.0) -> tuple[np.ndarray, ...]:
    """Stamps, force, torque: the biases plus ``profile`` (n,) N along a mostly-z direction (its moment on the
    torques) plus noise (torque noise sigma / 25 N m)."""
    rng = np.random.default_rng(seed)
    n = len(profile)
    d = np.array([0.15, 0.0, 1.0]) / np.linalg.norm([0.15, 0.0, 1.0])
    force = BIAS_F + profile[:, None] * d + _noise(rng, n, sigma, rho)
    torque = BIAS_T + profile[:, None] * np.array([0.0, 0.02, 0.0]) + _noise(rng, n, sigma / 25, rho)
    stamps = 1_700_000_000_000_000_000 + np.rint(np.arange(n) * 1e9 / RATE).astype(np.int64)
    return stamps, force, torque


def _ramp(rest_s: float = 1.0, ramp_s: float = 1.2, peak: float = 0.9, total_s: float = 5.0) -> np.ndarray:
    """Unloaded for ``rest_s``, then a smooth (smoothstep) ramp to ``peak`` N over ``ramp_s``, then held: the slow
    load of issue 14 (0.9 N over 1.2 s never moves a 0.2 s window's std past a noise threshold)."""
    t = np.arange(int(total_s * RATE)) / RATE
    x = np.clip((t - rest_s) / ramp_s, 0.0, 1.0)
    return peak * x * x * (3.0 - 2.0 * x)


@pytest.mark.parametrize("sigma", [0.01, 0.05, 0.1, 0.2])
@pytest.mark.parametrize("rho", [0.0, 0.6])
def test_a_slow_ramp_out_of_rest_is_not_absorbed(sigma: float, rho: float) -> None:
    for seed in range(3):
        stamps, force, torque = _stream(_ramp(), sigma, seed=seed, rho=rho)
        cal, rest = tare_at_rest(stamps, force, torque)
        err = float(np.abs(cal.bias_force_N - BIAS_F).max())
        # bound: 0.3 sigma white, 0.6 sigma filtered (its samples are worth fewer independent ones); the mean of
        # 0.5 s of white noise alone scatters by 0.06 sigma; measured here (3 seeds x 4 noise levels): up to
        # 0.13 sigma (white), 0.25 sigma (rho 0.6)
        assert err <= (0.3 if rho == 0 else 0.6) * sigma, (seed, err)
        # the stretch is the rest: it starts at the beginning and stops early in the ramp (by 0.4 s the ramp has
        # risen by 0.14 N, by 0.6 s by 0.45 N; a filtered sensor's noisier mean hides the onset longer)
        assert rest.start_index == 0
        assert 0.5 <= rest.duration_s <= (1.4 if rho == 0 else 1.6)
        assert rest.ended_by == "change"
        # it reports how still it was: the noise it measured (the stream's own) and a trend within its bound
        np.testing.assert_allclose(rest.noise_force_N, sigma, rtol=0.25)
        assert np.all(np.abs(rest.trend_t) <= RestConfig().trend_t)
        if rho == 0:
            assert rest.correlation.max() < 0.25
        else:
            np.testing.assert_allclose(rest.correlation[:3], rho, atol=0.2)
    if sigma <= 0.1 and rho == 0:  # the window-std detector it replaces absorbs the ramp (issue 14: 0.5 N off)
        assert np.abs(tare(stamps, force, torque).bias_force_N - BIAS_F).max() > 0.3


@pytest.mark.parametrize("sigma", [0.01, 0.05, 0.2])
def test_pure_rest_is_found_whole(sigma: float) -> None:
    stamps, force, torque = _stream(np.zeros(int(3.0 * RATE)), sigma, seed=7)
    cal, rest = tare_at_rest(stamps, force, torque)
    assert rest.ended_by == "end of data"
    assert rest.start_index == 0
    assert rest.stop_index == len(stamps)
    # the mean of 1500 white samples: within 4 standard errors
    assert np.abs(cal.bias_force_N - BIAS_F).max() <= 4 * sigma / np.sqrt(len(stamps))
    assert np.abs(cal.bias_torque_Nm - BIAS_T).max() <= 4 * sigma / 25 / np.sqrt(len(stamps))
    np.testing.assert_allclose(rest.noise_force_N, sigma, rtol=0.1)


def test_rest_after_motion_and_a_step_are_told_apart() -> None:
    t = np.arange(int(6.0 * RATE)) / RATE
    # swinging (a 0.4 N, 1.5 Hz sine) for 1.5 s, at rest for 2 s, then a contact: a 0.3 N step held
    profile = np.where(t < 1.5, 0.4 * np.sin(2 * np.pi * 1.5 * t), 0.0) + np.where(t >= 3.5, 0.3, 0.0)
    stamps, force, torque = _stream(profile, 0.05, seed=2)
    cal, rest = tare_at_rest(stamps, force, torque)
    t0 = stamps[0]
    assert 1.5 <= (rest.start_ns - t0) / 1e9 <= 2.0
    assert 3.0 <= (rest.stop_ns - t0) / 1e9 <= 3.5
    assert np.abs(cal.bias_force_N - BIAS_F).max() <= 0.3 * 0.05


@pytest.mark.parametrize("kind", ["drift", "swing", "taps"])
def test_no_rest_at_all_is_a_clear_error(kind: str) -> None:
    t = np.arange(int(4.0 * RATE)) / RATE
    if kind == "drift":  # a load creeping up the whole time (0.3 N/s)
        profile = 0.3 * t
    elif kind == "swing":  # the tool swinging the whole time
        profile = 0.5 * np.sin(2 * np.pi * 0.8 * t)
    else:  # tapped: the load steps by 0.2 N every 0.3 s, never still for 0.5 s
        profile = 0.2 * (np.floor(t / 0.3) % 2)
    stamps, force, torque = _stream(profile, 0.05, seed=3)
    assert find_rest(stamps, force, torque) is None
    with pytest.raises(CalibrationError, match="no rest stretch"):
        tare_at_rest(stamps, force, torque)


def test_a_longer_read_finds_the_same_stretch() -> None:
    """Every decision looks only at samples up to the block it tests: the first 3 s and the whole 8 s agree
    exactly when the 3 s read saw the change that ended the stretch (what ``--tare auto``'s progressive read
    relies on)."""
    stamps, force, torque = _stream(_ramp(total_s=8.0), 0.05, seed=11)
    short = int(3.0 * RATE)
    a = find_rest(stamps[:short], force[:short], torque[:short])
    b = find_rest(stamps, force, torque)
    assert a is not None
    assert b is not None
    assert a.ended_by == "change"
    assert (a.start_index, a.stop_index) == (b.start_index, b.stop_index)
    np.testing.assert_array_equal(a.mean_force_N, b.mean_force_N)


def test_bad_input() -> None:
    stamps, force, torque = _stream(np.zeros(100), 0.05, seed=0)
    with pytest.raises(CalibrationError, match="shape"):
        find_rest(stamps, force[:, :2], torque)
    with pytest.raises(CalibrationError, match="non-decreasing"):
        find_rest(stamps[::-1], force, torque)
    bad = force.copy()
    bad[5, 1] = np.nan
    with pytest.raises(CalibrationError, match="non-finite"):
        find_rest(stamps, bad, torque)
    with pytest.raises(CalibrationError, match="noise_ratio"):
        RestConfig(noise_ratio=1.0)
    assert find_rest(stamps[:5], force[:5], torque[:5]) is None
