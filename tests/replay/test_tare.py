"""``--tare auto``: the progressive read (3 s, then 30 s) gives exactly the bias of reading the first 30 s."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from calibration import CalibrationError
from replay.pipeline import _tare, _wrench_samples, auto_tare


@dataclass(frozen=True)
class _Wrench:
    log_time_ns: int
    header_stamp_ns: int
    force: np.ndarray
    torque: np.ndarray
    frame_id: str = "ft_sensor"


class _Source:
    """A log with one wrench topic at 500 Hz; counts how far it was read."""

    path = "fake.mcap"

    def __init__(self, force: np.ndarray, torque: np.ndarray, rate_hz: float = 500.0) -> None:
        self.force, self.torque = force, torque
        self.dt = round(1e9 / rate_hz)
        self.read = 0

    def messages(self, topics: list[str]) -> Iterator[_Wrench]:
        for i in range(len(self.force)):
            self.read = i + 1
            t = 1_000_000_000 + i * self.dt
            yield _Wrench(t, t - 2_000_000, self.force[i], self.torque[i])


def _stream(static_from_s: float, seconds: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Loaded and shaking until ``static_from_s``, then 1.5 s still, then shaking again; 500 Hz."""
    n = int(seconds * 500)
    t = np.arange(n) / 500.0
    moving = (t < static_from_s) | (t > static_from_s + 1.5)
    force = np.array([0.5, -0.3, 2.0]) + rng.normal(0, 0.02, (n, 3))
    torque = np.array([0.01, 0.02, -0.01]) + rng.normal(0, 0.002, (n, 3))
    force[moving] += 3.0 * np.sin(7.0 * t[moving])[:, None] + rng.normal(0, 0.5, (int(moving.sum()), 3))
    torque[moving] += 0.3 * np.sin(5.0 * t[moving])[:, None] + rng.normal(0, 0.05, (int(moving.sum()), 3))
    return force, torque


@pytest.mark.parametrize("static_from_s", [0.0, 1.0, 2.5, 10.0])
def test_progressive_tare_equals_the_30_s_read(static_from_s: float) -> None:
    rng = np.random.default_rng(int(static_from_s * 10))
    force, torque = _stream(static_from_s, 40.0, rng)
    full = _tare(*_wrench_samples(_Source(force, torque), "/ft", 30_000_000_000)[:3], frame="ft_sensor")
    src = _Source(force, torque)
    got = auto_tare(src, "/ft")
    np.testing.assert_array_equal(got.bias_force_N, full.bias_force_N)
    np.testing.assert_array_equal(got.bias_torque_Nm, full.bias_torque_Nm)
    np.testing.assert_allclose(got.bias_force_N, [0.5, -0.3, 2.0], atol=0.01)
    if static_from_s <= 1.0:  # found in the first 3 s: the rest of the log was not read
        assert src.read < 3.1 * 500
    else:
        assert src.read > 29 * 500


def test_no_static_stretch_is_an_error() -> None:
    rng = np.random.default_rng(1)
    force, torque = _stream(100.0, 35.0, rng)  # never still within the first 30 s
    with pytest.raises(CalibrationError):
        auto_tare(_Source(force, torque), "/ft")
