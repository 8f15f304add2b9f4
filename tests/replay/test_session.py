"""The replay session's consumers: each keeps what it needs of a frame's result, and no more."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from replay.results import FrameResult
from replay.session import AccuracyAccumulator, CallbackConsumer, ReportAccumulator, StreamingWriter
from replay.sinks import FrameOutput
from tests.replay.conftest import shape_estimate
from virdo_est.records import EstimateStatus

V = 40
PERIOD = 33_333_333


def result(i: int, status: EstimateStatus = EstimateStatus.OK) -> FrameResult:
    rng = np.random.default_rng(i)
    defl = 1e-3 * rng.normal(size=(V, 3))
    est = shape_estimate(rng.normal(size=(V, 3)), rng.integers(0, V, size=(70, 3)), defl, rng.normal(size=4),
                         np.eye(4), status=status, residual=0.01 * i, iterations=i)
    return FrameResult(index=i, log_time_ns=10**9 + i * PERIOD, stamp_ns=10**9 + i * PERIOD,
                       cloud_m=rng.normal(size=(200, 3)).astype(np.float32), force_N=np.zeros(3),
                       contact_force_sensor_N=np.ones(3), contact_torque_sensor_Nm=np.zeros(3), estimate=est,
                       note="empty crop: x" if i == 2 else "", wrench_frame_id="ft")


STATUSES = [EstimateStatus.OK, EstimateStatus.GATED, EstimateStatus.NO_POINTS, EstimateStatus.GATED,
            EstimateStatus.OK]


def test_the_report_keeps_the_scalars_only() -> None:
    report = ReportAccumulator()
    results = [result(i, s) for i, s in enumerate(STATUSES)]
    for r in results:
        report.take(r, None)
    assert report.frames == 5
    assert report.flagged == 3
    assert report.flag_counts() == {"gated": 2, "no_points": 1}
    assert np.isclose(report.duration_s, 5 * PERIOD / 1e9)  # four periods between the frames, one past the last
    for kept, r in zip(report.results, results, strict=True):
        assert kept.estimate.vertices_m.shape == (0, 3)
        assert kept.estimate.deflection_m.shape == (0, 3)
        assert kept.cloud_m.shape == (0, 3)
        np.testing.assert_array_equal(kept.estimate.tip_deflection_m, r.estimate.tip_deflection_m)
        np.testing.assert_array_equal(kept.estimate.latent, r.estimate.latent)
        assert kept.estimate.residual == r.estimate.residual


def test_the_accuracy_keeps_the_shapes_not_the_clouds() -> None:
    acc = AccuracyAccumulator(Path("unused.truth.npz"), scale_m=0.1)
    r = result(1)
    acc.take(r, None)
    (kept,) = acc._results
    assert kept.estimate is r.estimate
    assert kept.cloud_m.shape == (0, 3)


class _FakeWriter:
    def __init__(self) -> None:
        self.got: list[FrameOutput] = []

    def put(self, out: FrameOutput) -> None:
        self.got.append(out)


def test_the_writers_get_the_estimate_and_its_frame_context() -> None:
    """The streaming writer and the callback hand on a FrameOutput composed of the estimate (arrays in the sinks'
    dtypes) and the frame's context (the note as the reason where the estimate gives none)."""
    fake = _FakeWriter()
    seen: list[Any] = []
    writer = StreamingWriter(fake, object_frame="tool")  # type: ignore[arg-type]
    callback = CallbackConsumer(seen.append, object_frame="tool")
    results = [result(i, s) for i, s in enumerate(STATUSES)]
    for r in results:
        writer.take(r, None)
        callback.take(r, None)
    assert [o.index for o in fake.got] == [o.index for o in seen] == list(range(5))
    out = fake.got[2]
    assert out.status == "no_points"
    assert out.flagged
    assert out.reason == "empty crop: x"
    assert out.vertices_m.dtype == np.float32
    assert out.faces.dtype == np.int32
    np.testing.assert_allclose(out.vertices_m, results[2].estimate.vertices_m, rtol=1e-6)  # float32 of float64
    assert out.frame_id == "tool"
    assert out.wrench_frame_id == "ft"
    np.testing.assert_array_equal(out.cloud_m, results[2].cloud_m)
    assert writer.wait_s > 0
