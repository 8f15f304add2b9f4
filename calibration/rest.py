# ruff: noqa: N815  (unit suffixes such as _N, _Nm are part of the documented field names)
"""Rest detection in a wrench stream: the first stretch where the reading holds still, judged against the noise
measured from the stream itself (for ``--tare auto``).

A window-std threshold (the static-segment detector of :mod:`calibration.segments`) cannot tell rest from a slow
load: a ramp of 0.9 N over 1.2 s moves a 0.2 s window's std by only 0.07 N, below any threshold that also passes a
sensor's own noise, so the "static" stretch runs into the ramp and the tare absorbs part of the load. Here a
stretch is rest when, on every force and torque axis:

* **no trend** — the slope of a least-squares line through the stretch is not significant against the noise:
  ``|t| = |slope| / SE(slope) <= trend_t``;
* **no level change** — the scatter about that line is what the noise explains: the residual variance over the
  noise variance stays below ``1 + level_z · sqrt(5 / n_eff)`` (a step, a bump, a curving load or a swing all add
  variance the noise does not have);
* **no noise change** — each block added while the stretch grows is not noisier than ``noise_ratio`` × the
  stretch (the sensor starting to shake).

The noise comes from the first differences of the stretch (they do not see a level or a linear trend):
``σ_d = std(Δx)``, and their lag-1 autocorrelation gives the noise's own (AR(1)) correlation
``ρ = 1 + 2 corr(Δx_i, Δx_{i+1})`` (0 for white noise, clipped to [0, 0.95]), so a low-pass filtered sensor is
neither taken for a trending one nor judged on too many independent samples: ``σ² = σ_d² / (2 (1 − ρ))``,
``n_eff = n (1 − ρ) / (1 + ρ)``, ``SE(slope) = σ / sqrt(Σ (t − t̄)²) · sqrt((1 + ρ) / (1 − ρ))``.

:func:`find_rest` tries each block start in turn; the first whose first ``min_duration_ns`` is rest is grown
block by block while it stays rest; when something changes (rather than the data ending) the last block is
dropped too, so the onset of a load that the tests only just caught is not averaged in. Every decision depends
only on the samples up to the block it tests, so a longer read of the same stream finds the same stretch when
the shorter read saw the change that ended it (:attr:`RestStretch.ended_by`).

No absolute threshold is used: the same defaults hold for a 0.01 N and a 0.2 N sensor (tests/calibration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from calibration.wrench import FTCalibration

FloatArray = NDArray[np.float64]

AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


@dataclass(frozen=True)
class RestConfig:
    """Settings of :func:`find_rest` (the tests' thresholds are in units of the stream's own noise)."""

    min_duration_ns: int = 500_000_000
    """Shortest rest stretch (ns)."""
    block_ns: int = 100_000_000
    """Growth step and end margin (ns)."""
    trend_t: float = 4.0
    """Largest |t| of a stretch's slope on any axis."""
    level_z: float = 4.0
    """Largest excess of the residual variance over the noise, in standard deviations of that ratio."""
    noise_ratio: float = 3.0
    """Largest noise (std of the first differences) of an added block, relative to the stretch's."""

    def __post_init__(self) -> None:
        if self.min_duration_ns <= 0 or self.block_ns <= 0:
            raise CalibrationError(
                f"rest detector: min_duration_ns and block_ns must be positive, got {self.min_duration_ns}, "
                f"{self.block_ns}"
            )
        if not (self.trend_t > 0 and self.level_z > 0 and self.noise_ratio > 1):
            raise CalibrationError(
                "rest detector: trend_t and level_z must be positive and noise_ratio above 1, got "
                f"{self.trend_t}, {self.level_z}, {self.noise_ratio}"
            )


@dataclass(frozen=True)
class RestStretch:
    """A stretch at rest: samples ``[start_index, stop_index)``, stamps (ns, the input's clock), the mean wrench,
    and how still it was, per axis: ``noise_*`` the noise σ (from the first differences), ``trend_*`` the change
    the fitted line makes over the stretch, ``trend_t`` (6,) its t statistic (fx, fy, fz, tx, ty, tz),
    ``correlation`` (6,) the noise's lag-1 correlation ρ; ``ended_by``: ``"change"`` (a trend, a level or noise
    change follows) or ``"end of data"``."""

    start_index: int
    stop_index: int
    start_ns: int
    stop_ns: int
    mean_force_N: FloatArray
    mean_torque_Nm: FloatArray
    noise_force_N: FloatArray
    noise_torque_Nm: FloatArray
    trend_force_N: FloatArray
    trend_torque_Nm: FloatArray
    trend_t: FloatArray
    correlation: FloatArray
    ended_by: str

    @property
    def n_samples(self) -> int:
        """Samples in the stretch."""
        return self.stop_index - self.start_index

    @property
    def duration_s(self) -> float:
        """First to last stamp of the stretch, seconds."""
        return (self.stop_ns - self.start_ns) / 1e9

    def describe(self, origin_ns: int | None = None) -> str:
        """One line: where (seconds from ``origin_ns``, default the stretch's start) and how still."""
        o = self.start_ns if origin_ns is None else origin_ns
        return (
            f"{(self.start_ns - o) / 1e9:.2f}-{(self.stop_ns - o) / 1e9:.2f} s ({self.n_samples} samples), noise "
            f"{float(self.noise_force_N.max()):.3g} N / {float(self.noise_torque_Nm.max()):.3g} N m, trend "
            f"{float(np.abs(self.trend_force_N).max()):.3g} N over it (largest |t| "
            f"{float(np.abs(self.trend_t).max()):.1f})"
        )

    def to_dict(self, origin_ns: int | None = None) -> dict[str, object]:
        """JSON-ready summary (times in seconds from ``origin_ns``, default the stretch's start)."""
        o = self.start_ns if origin_ns is None else origin_ns
        return {
            "start_s": (self.start_ns - o) / 1e9,
            "stop_s": (self.stop_ns - o) / 1e9,
            "samples": self.n_samples,
            "noise_force_N": self.noise_force_N.tolist(),
            "noise_torque_Nm": self.noise_torque_Nm.tolist(),
            "trend_force_N": self.trend_force_N.tolist(),
            "trend_torque_Nm": self.trend_torque_Nm.tolist(),
            "trend_t_max": float(np.abs(self.trend_t).max()),
            "noise_correlation_max": float(self.correlation.max()),
            "ended_by": self.ended_by,
        }


class _Sums:
    """Prefix sums that give any stretch's line fit and difference statistics in O(1) (all six axes at once)."""

    def __init__(self, t_s: FloatArray, x: FloatArray) -> None:
        def cum(v: FloatArray) -> FloatArray:
            return np.concatenate([np.zeros((1, *v.shape[1:])), np.cumsum(v, axis=0)])

        tt = t_s[:, None]
        self.t = cum(tt)
        self.tt = cum(tt * tt)
        self.x = cum(x)
        self.xx = cum(x * x)
        self.tx = cum(tt * x)
        d = np.diff(x, axis=0)
        self.d = cum(d)
        self.dd = cum(d * d)
        self.dlag = cum(d[:-1] * d[1:]) if len(d) > 1 else np.zeros((1, x.shape[1]))

    def stats(self, a: int, b: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float]:
        """(noise σ, ρ, slope t, variance ratio excess in σ units, fitted change over the stretch, span s) of
        samples [a, b), per axis."""
        n = b - a
        St, Stt = self.t[b] - self.t[a], self.tt[b] - self.tt[a]
        Sx, Sxx, Stx = self.x[b] - self.x[a], self.xx[b] - self.xx[a], self.tx[b] - self.tx[a]
        ctt = max(float((Stt - St * St / n)[0]), 1e-300)
        ctx = Stx - St * Sx / n
        cxx = np.maximum(Sxx - Sx * Sx / n, 0.0)
        slope = ctx / ctt
        rss = np.maximum(cxx - slope * ctx, 0.0)
        m = n - 1  # differences d[a .. b-2]
        D, DD = self.d[b - 1] - self.d[a], self.dd[b - 1] - self.dd[a]
        var_d = np.maximum(DD / m - (D / m) ** 2, 0.0)
        L = self.dlag[b - 2] - self.dlag[a] if m > 1 else np.zeros_like(D)
        mean_d = D / m
        lag_cov = L / max(m - 1, 1) - mean_d * mean_d
        r1 = np.divide(lag_cov, var_d, out=np.full_like(var_d, -0.5), where=var_d > 0)
        rho = np.clip(1.0 + 2.0 * r1, 0.0, 0.95)
        sigma2 = var_d / (2.0 * (1.0 - rho))
        infl = (1.0 + rho) / (1.0 - rho)
        tiny = 1e-24  # a noiseless (or fully quantised) axis: zero slope and scatter stay zero
        se = np.sqrt((sigma2 + tiny) / ctt * infl)
        t_stat = slope / se
        n_eff = np.maximum(n / infl, 3.0)
        ratio = rss / max(n - 2, 1) / (sigma2 + tiny)
        excess = (ratio - 1.0) / np.sqrt(5.0 / n_eff)
        span = float(np.sqrt(ctt * 12.0 / n))  # ≈ the duration for evenly spaced samples
        return np.sqrt(sigma2), rho, t_stat, excess, slope * span, span


def find_rest(
    stamps_ns: ArrayLike, force: ArrayLike, torque: ArrayLike, *, config: RestConfig | None = None
) -> RestStretch | None:
    """The first rest stretch of a wrench stream (see the module docstring), or None when it holds none.

    ``stamps_ns`` (N,) int ns, non-decreasing; ``force`` (N, 3) N and ``torque`` (N, 3) N m."""
    cfg = config or RestConfig()
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    F = np.asarray(force, dtype=np.float64)
    T = np.asarray(torque, dtype=np.float64)
    n = len(t)
    if F.shape != (n, 3) or T.shape != (n, 3):
        raise CalibrationError(f"wrench: expected force and torque of shape ({n}, 3), got {F.shape} and {T.shape}")
    if n < 8:
        return None
    if np.any(np.diff(t) < 0):
        raise CalibrationError("wrench stamps must be non-decreasing")
    X = np.concatenate([F, T], axis=1)
    if not np.all(np.isfinite(X)):
        raise CalibrationError("wrench: the stream holds non-finite values (NaN or inf)")
    sums = _Sums((t - t[0]) / 1e9, X - X[0])
    # block boundaries on the read's own clock (the same for a longer read of the same stream)
    edges = np.searchsorted(t, t[0] + np.arange(0, int(t[-1] - t[0]) // cfg.block_ns + 2) * cfg.block_ns)
    edges = np.unique(np.append(edges, n))

    def ok(a: int, b: int) -> bool:
        _, _, ts, excess, _, _ = sums.stats(a, b)
        return bool(np.all(np.abs(ts) <= cfg.trend_t) and np.all(excess <= cfg.level_z))

    def noise_d(a: int, b: int) -> FloatArray:
        m = b - a - 1
        D, DD = sums.d[b - 1] - sums.d[a], sums.dd[b - 1] - sums.dd[a]
        out: FloatArray = np.sqrt(np.maximum(DD / m - (D / m) ** 2, 0.0))
        return out

    for a_edge in edges[:-1]:
        a = int(a_edge)
        b = int(np.searchsorted(t, t[a] + cfg.min_duration_ns, side="left")) + 1
        if b > n:
            break
        if b - a < 8 or not ok(a, b):
            continue
        ended = "end of data"
        while b < n:
            nxt = min(int(edges[np.searchsorted(edges, b + 1, side="left")]), n)  # the next block edge, 2+ samples on
            ref = noise_d(a, b)
            new = noise_d(b - 1, nxt)
            if not ok(a, nxt) or np.any(new > cfg.noise_ratio * np.maximum(ref, 1e-12)):
                ended = "change"
                break
            b = nxt
        if ended == "change":  # drop the last block: the onset the tests only just caught
            cut = int(np.searchsorted(t, t[b - 1] - cfg.block_ns, side="right"))
            if cut > a and t[cut - 1] - t[a] >= cfg.min_duration_ns:
                b = cut
        sigma, rho, ts, _, change, _ = sums.stats(a, b)
        return RestStretch(
            start_index=a,
            stop_index=b,
            start_ns=int(t[a]),
            stop_ns=int(t[b - 1]),
            mean_force_N=F[a:b].mean(axis=0),
            mean_torque_Nm=T[a:b].mean(axis=0),
            noise_force_N=sigma[:3].copy(),
            noise_torque_Nm=sigma[3:].copy(),
            trend_force_N=change[:3].copy(),
            trend_torque_Nm=change[3:].copy(),
            trend_t=ts.copy(),
            correlation=rho.copy(),
            ended_by=ended,
        )
    return None


def tare_at_rest(
    stamps_ns: ArrayLike, force: ArrayLike, torque: ArrayLike, *, frame: str = "", config: RestConfig | None = None
) -> tuple[FTCalibration, RestStretch]:
    """A bias-only calibration from the mean wrench over the first rest stretch (the tool assumed unloaded there),
    and the stretch. The payload's weight is folded into the bias (right while the sensor keeps that orientation).
    Raises :class:`CalibrationError` saying why when the stream never rests for ``min_duration_ns``."""
    cfg = config or RestConfig()
    rest = find_rest(stamps_ns, force, torque, config=cfg)
    if rest is None:
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        span = (int(t[-1]) - int(t[0])) / 1e9 if len(t) else 0.0
        raise CalibrationError(
            f"no rest stretch in the wrench stream ({len(t)} samples over {span:.2f} s): it never holds still "
            f"(no trend, no level change against its own noise) for {cfg.min_duration_ns / 1e9:.2g} s; the tool "
            "must rest unloaded somewhere, or give an F/T calibration"
        )
    cal = FTCalibration(bias_force_N=rest.mean_force_N, bias_torque_Nm=rest.mean_torque_Nm, frame=frame, n_segments=1)
    return cal, rest
