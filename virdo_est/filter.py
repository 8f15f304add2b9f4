"""The latent filter: a Kalman filter over the contact feature c, and its offline RTS smoother.

State: c (k,) for the ``random_walk`` motion model, or [c ; ċ] (2k,) for ``constant_velocity``. The
measurement of a frame is the latent solver's estimate of c with its Laplace covariance as R (optionally
inflated and floored). Time steps come from the frames' ``t_ns`` (int nanoseconds), so the process noise
scales with the real interval:

* random walk: ``c_t = c_{t-1} + w``, ``Q = q² Δt I`` (q in latent units per √s);
* constant velocity: white-noise acceleration of spectral density q² per latent dimension
  (``Q = q² [[Δt³/3, Δt²/2], [Δt²/2, Δt]] ⊗ I``).

Guards: a measurement whose normalised innovation squared (NIS, χ²_k under the model) exceeds the gate is
*gated* — flagged, not fused, the state keeps the prediction; after ``max_consecutive_gated`` gated
frames in a row the filter resets to the measurement (the track is lost, not the measurement). A
non-finite or non-SPD measurement is *skipped*. A non-finite or runaway state resets at the next usable
measurement. Every reset starts a new *segment*; the RTS smoother (filterpy's ``KalmanFilter.rts_smoother``)
runs per segment, so nothing is smoothed across a reset.

filterpy 2.0 notes (see the research note): ``KalmanFilter.rts_smoother(Xs, Ps, Fs, Qs)`` uses ``Fs[k+1]``
and ``Qs[k+1]`` for the transition k → k+1 and returns four values; ``update`` uses the Joseph form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from virdo_est.errors import ConfigError, VirdoError
from virdo_est.records import FilterStatus  # defined there (no torch), re-exported here

MotionModel = Literal["random_walk", "constant_velocity"]


@dataclass(frozen=True)
class FilterConfig:
    """Settings of the latent Kalman filter (latent units are those of c: dimensionless)."""

    enabled: bool = True
    """Run the filter (off: every frame uses the solver's estimate alone)."""
    motion: MotionModel = "random_walk"
    """``random_walk`` (state c) or ``constant_velocity`` (state [c ; ċ])."""
    process_noise: float = 3.0
    """q: random walk — std of the change of c per √s; constant velocity — std of ċ's change per √s.
    Default from replays of simulated sessions with the shipped model (q ∈ {1, 3, 4} × inflation ∈ {1, 2, 4}):
    q = 3 with inflation 2 gated no frame on the load ramps and gave the lowest deflection errors."""
    initial_rate_std: float = 1.0
    """Constant velocity: prior std of ċ (latent units per s) at (re)initialisation."""
    measurement_inflation: float = 2.0
    """R = inflation × the solver's covariance (> 1 when the model's residuals are correlated; the Laplace
    covariance of a ReLU network's SDF is too small by about 1.5–2×)."""
    min_measurement_std: float = 1e-3
    """Floor on R's standard deviations (latent units): an over-confident solve cannot freeze the filter."""
    gate_probability: float = 0.9999
    """Innovation gate: a measurement with NIS above the χ²_k quantile of this probability is not fused."""
    max_consecutive_gated: int = 3
    """After this many gated frames in a row, reset to the measurement."""
    max_state_std: float = 1e3
    """Divergence guard: a state std above this (or a non-finite state) resets the filter."""
    default_dt_s: float = 1.0 / 30.0
    """Δt used when a frame's ``t_ns`` does not advance past the previous one's (s)."""

    def __post_init__(self) -> None:
        if self.motion not in ("random_walk", "constant_velocity"):
            raise ConfigError(
                f"filter config: motion must be random_walk|constant_velocity, not {self.motion!r}"
            )
        for name in ("process_noise", "initial_rate_std", "measurement_inflation", "min_measurement_std",
                     "max_state_std", "default_dt_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"filter config: {name} must be a positive number, got {v!r}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(
                f"filter config: gate_probability must be in (0, 1), not {self.gate_probability}"
            )
        if self.max_consecutive_gated < 1:
            raise ConfigError(
                f"filter config: max_consecutive_gated must be >= 1, not {self.max_consecutive_gated}"
            )


@dataclass(frozen=True)
class FilterStep:
    """One frame of filter history: posterior state (dim_x,), covariance (dim_x, dim_x), the transition (F, Q)
    that led into it from the previous frame of the same segment, the outcome, the NIS, and the segment id."""

    t_ns: int
    x: np.ndarray
    P: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    status: FilterStatus
    nis: float
    segment: int


class LatentFilter:
    """Kalman filter over the latent c, with gating, guards and a per-segment RTS smoother.

    ``step(z, R, t_ns)`` does predict + update for one frame (``z`` None for no measurement) and returns the
    :class:`FilterStep`; ``predict(t_ns)`` gives the prior mean/covariance of c at ``t_ns`` without changing
    the state (the solver's warm start); ``smooth()`` returns the smoothed means (T, k) and covariances
    (T, k, k), one per ``step`` call (NaN for frames before the first measurement).
    """

    def __init__(self, dim: int, config: FilterConfig | None = None) -> None:
        if dim < 1:
            raise ConfigError(f"filter: latent dimension must be >= 1, got {dim}")
        self.config = config or FilterConfig()
        self.k = int(dim)
        self.cv = self.config.motion == "constant_velocity"
        self.dim_x = 2 * self.k if self.cv else self.k
        self.kf = KalmanFilter(dim_x=self.dim_x, dim_z=self.k)
        H = np.zeros((self.k, self.dim_x))
        H[:, : self.k] = np.eye(self.k)
        self.kf.H = H
        self.gate = float(chi2.ppf(self.config.gate_probability, df=self.k))
        self.history: list[FilterStep | None] = []
        self._initialised = False
        self._t_ns: int | None = None
        self._gated_run = 0
        self._segment = -1
        self._needs_reset = False

    # ----------------------------------------------------------------------------------------- model
    def transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """F (dim_x, dim_x) and Q (dim_x, dim_x) of the motion model over Δt seconds."""
        q2 = self.config.process_noise**2
        k = self.k
        eye = np.eye(k)
        if not self.cv:
            return np.eye(k), q2 * dt_s * eye
        F = np.block([[eye, dt_s * eye], [np.zeros((k, k)), eye]])
        Q = q2 * np.block([[dt_s**3 / 3 * eye, dt_s**2 / 2 * eye], [dt_s**2 / 2 * eye, dt_s * eye]])
        return F, Q

    def _dt(self, t_ns: int) -> float:
        if self._t_ns is None:
            return self.config.default_dt_s
        dt = (int(t_ns) - self._t_ns) * 1e-9
        return dt if dt > 0 else self.config.default_dt_s if dt < 0 else 0.0

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def x(self) -> np.ndarray:
        """Current posterior mean of c (k,) (NaN before the first measurement)."""
        if not self._initialised:
            return np.full(self.k, np.nan)
        return np.asarray(self.kf.x, dtype=np.float64).reshape(-1)[: self.k].copy()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the filter's symbol)
        """Current posterior covariance of c (k, k)."""
        if not self._initialised:
            return np.full((self.k, self.k), np.nan)
        return np.asarray(self.kf.P)[: self.k, : self.k].copy()

    def predict(self, t_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Prior mean (k,) and covariance (k, k) of c at ``t_ns`` (state unchanged); None before init."""
        if not self._initialised or self._needs_reset:
            return None
        F, Q = self.transition(self._dt(t_ns))
        x = F @ np.asarray(self.kf.x).reshape(-1)
        P = F @ self.kf.P @ F.T + Q
        return x[: self.k].copy(), P[: self.k, : self.k].copy()

    # ----------------------------------------------------------------------------------------- step
    def _usable(self, z: np.ndarray | None, R: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        if z is None or R is None:
            return None
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        R = np.asarray(R, dtype=np.float64)
        if z.shape != (self.k,) or R.shape != (self.k, self.k):
            raise VirdoError(f"filter: measurement must be ({self.k},) with R ({self.k}, {self.k}), "
                             f"got {z.shape} and {R.shape}")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
            return None
        R = 0.5 * (R + R.T) * self.config.measurement_inflation
        vals, vecs = np.linalg.eigh(R)
        if np.any(vals <= 0):
            return None
        vals = np.maximum(vals, self.config.min_measurement_std**2)
        return z, (vecs * vals) @ vecs.T

    def _initialise(self, z: np.ndarray, R: np.ndarray, t_ns: int, status: FilterStatus) -> FilterStep:
        x = np.zeros(self.dim_x)
        x[: self.k] = z
        P = np.zeros((self.dim_x, self.dim_x))
        P[: self.k, : self.k] = R
        if self.cv:
            P[self.k :, self.k :] = self.config.initial_rate_std**2 * np.eye(self.k)
        self.kf.x = x
        self.kf.P = P
        self._initialised = True
        self._needs_reset = False
        self._gated_run = 0
        self._segment += 1
        self._t_ns = int(t_ns)
        eye = np.eye(self.dim_x)
        step = FilterStep(int(t_ns), x.copy(), P.copy(), eye, np.zeros_like(eye), status, 0.0, self._segment)
        self.history.append(step)
        return step

    def step(self, z: np.ndarray | None, R: np.ndarray | None, t_ns: int) -> FilterStep | None:
        """Predict to ``t_ns``; fuse the measurement z (k,) with covariance R (k, k) if usable and not gated.

        Returns the frame's :class:`FilterStep`, or None while the filter has never been initialised.
        """
        meas = self._usable(z, R)
        if not self._initialised:
            if meas is None:
                self.history.append(None)
                return None
            return self._initialise(*meas, t_ns, FilterStatus.INITIALISED)
        if self._needs_reset:
            if meas is None:
                self.history.append(None)
                return None
            return self._initialise(*meas, t_ns, FilterStatus.RESET)
        F, Q = self.transition(self._dt(t_ns))
        self.kf.predict(F=F, Q=Q)
        self._t_ns = max(int(t_ns), self._t_ns or int(t_ns))
        status = FilterStatus.SKIPPED
        nis = float("nan")
        if meas is not None:
            zz, RR = meas
            Hm = self.kf.H
            y = zz - Hm @ np.asarray(self.kf.x).reshape(-1)
            S = Hm @ self.kf.P @ Hm.T + RR
            try:
                nis = float(y @ np.linalg.solve(S, y))
            except np.linalg.LinAlgError:
                nis = float("inf")
            if nis <= self.gate:
                self.kf.update(zz, R=RR)
                status = FilterStatus.FUSED
                self._gated_run = 0
            else:
                self._gated_run += 1
                status = FilterStatus.GATED
                if self._gated_run >= self.config.max_consecutive_gated:
                    return self._initialise(zz, RR, t_ns, FilterStatus.RESET)
        P = np.asarray(self.kf.P, dtype=np.float64)
        P = 0.5 * (P + P.T)
        self.kf.P = P
        x = np.asarray(self.kf.x, dtype=np.float64).reshape(-1)
        if not self._healthy(x, P):
            self._needs_reset = True
            if meas is not None:
                return self._initialise(*meas, t_ns, FilterStatus.RESET)
            self.history.append(None)
            return None
        step = FilterStep(int(t_ns), x.copy(), P.copy(), F, Q, status, nis, self._segment)
        self.history.append(step)
        return step

    def _healthy(self, x: np.ndarray, P: np.ndarray) -> bool:
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            return False
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            return False
        return float(np.sqrt(np.max(np.diag(P)))) <= self.config.max_state_std

    # ----------------------------------------------------------------------------------------- smoother
    def filtered(self) -> tuple[np.ndarray, np.ndarray]:
        """Filtered means (T, k) and covariances (T, k, k) of c, one per ``step`` call (NaN where none)."""
        T = len(self.history)
        xs = np.full((T, self.k), np.nan)
        Ps = np.full((T, self.k, self.k), np.nan)
        for i, s in enumerate(self.history):
            if s is not None:
                xs[i] = s.x[: self.k]
                Ps[i] = s.P[: self.k, : self.k]
        return xs, Ps

    def smooth(self) -> tuple[np.ndarray, np.ndarray]:
        """RTS-smoothed means (T, k) and covariances (T, k, k) of c, per segment (NaN where no state)."""
        T = len(self.history)
        xs = np.full((T, self.k), np.nan)
        Ps = np.full((T, self.k, self.k), np.nan)
        segments: dict[int, list[int]] = {}
        for i, s in enumerate(self.history):
            if s is not None:
                segments.setdefault(s.segment, []).append(i)
        for idx in segments.values():
            steps = [self.history[i] for i in idx]
            X = np.stack([s.x for s in steps if s is not None])
            P = np.stack([s.P for s in steps if s is not None])
            Fs = np.stack([s.F for s in steps if s is not None])
            Qs = np.stack([s.Q for s in steps if s is not None])
            if len(idx) > 1:
                X, P, _, _ = self.kf.rts_smoother(X, P, Fs, Qs)
            for j, i in enumerate(idx):
                Pi = 0.5 * (P[j] + P[j].T)
                xs[i] = X[j][: self.k]
                Ps[i] = Pi[: self.k, : self.k]
        return xs, Ps
