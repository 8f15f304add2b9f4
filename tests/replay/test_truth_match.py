"""``--truth`` frames matched by header stamp (nearest within half a frame period), log time for stamp-less data.

The estimates here are the truth itself (each frame's own deflection), so a frame matched to the wrong truth
frame shows as a deflection error, and a right match as zero.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from replay.errors import ReplayError
from replay.pipeline import FrameResult, accuracy_against_truth, match_truth_frames

T0 = 1_760_000_000_000_000_000
PERIOD = 33_333_333
N = 6
NOMINAL = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.0, 0.02]])
FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int32)


def deflection(i: int) -> np.ndarray:
    d = np.zeros((4, 3))
    d[1, 2] = 0.002 * (i + 1)  # the tip (vertex 1) bends more each frame
    return d


@pytest.fixture
def truth(tmp_path: Path) -> Path:
    stamps = T0 + PERIOD * np.arange(N, dtype=np.int64)
    path = tmp_path / "session.truth.npz"
    np.savez(
        path,
        frame_stamp_ns=stamps,
        frame_log_time_ns=stamps + 8_000_000,  # received 8 ms after the stamp
        frame_written=np.array([True] * (N - 1) + [False]),  # the last frame was dropped from the log
        vertices_m=np.stack([NOMINAL + deflection(i) for i in range(N)]),
        deflection_m=np.stack([deflection(i) for i in range(N)]),
        nominal_vertices_m=NOMINAL,
        tip_vertex=np.int64(1),
    )
    return path


def result(i: int, *, stamp_ns: int, log_time_ns: int) -> FrameResult:
    est = SimpleNamespace(vertices_m=NOMINAL + deflection(i), deflection_m=deflection(i), faces=FACES, flagged=False,
                          tip_deflection_m=deflection(i)[1])
    return FrameResult(index=i, log_time_ns=log_time_ns, stamp_ns=stamp_ns, cloud_m=np.zeros((0, 3), np.float32),
                       force_N=None, contact_force_sensor_N=None, contact_torque_sensor_Nm=None, estimate=est)


def test_a_re_recorded_log_matches_by_header_stamp(truth: Path) -> None:
    """Receive times moved by up to ±2 ms (another rig), header stamps unchanged: every written frame matches."""
    jitter = [2_000_000, -1_500_000, 900_000, -2_000_000, 1_000]
    res = [result(i, stamp_ns=T0 + i * PERIOD, log_time_ns=T0 + i * PERIOD + 8_000_000 + jitter[i]) for i in range(5)]
    acc = accuracy_against_truth(res, truth, scale_m=0.1)
    assert acc["frames_compared"] == 5
    assert acc["frames_matched_by_stamp"] == 5
    assert acc["frames_matched_by_log_time"] == 0
    assert acc["deflection_err_m_mean"] == pytest.approx(0.0, abs=1e-15)  # each frame with its own truth
    assert acc["tip_deflection_m_mean"] == pytest.approx(np.mean([0.002 * (i + 1) for i in range(5)]))


def test_stamps_off_by_a_few_milliseconds_still_match_the_nearest_frame(truth: Path) -> None:
    res = [result(i, stamp_ns=T0 + i * PERIOD + (-1) ** i * 3_000_000, log_time_ns=0) for i in range(5)]
    got = match_truth_frames(res, *_clocks(truth))
    assert got == {i: (i, "stamp") for i in range(5)}


def test_stamp_less_frames_fall_back_to_log_time(truth: Path) -> None:
    res = [result(i, stamp_ns=0, log_time_ns=T0 + i * PERIOD + 8_000_000 + 1_000_000) for i in range(5)]
    acc = accuracy_against_truth(res, truth, scale_m=0.1)
    assert (acc["frames_matched_by_stamp"], acc["frames_matched_by_log_time"]) == (0, 5)
    assert acc["deflection_err_m_mean"] == pytest.approx(0.0, abs=1e-15)


def test_frames_beyond_half_a_period_or_not_written_match_nothing(truth: Path) -> None:
    res = [
        result(0, stamp_ns=T0 + PERIOD // 2 + 1_000_000, log_time_ns=0),  # nearest frame 1, within half a period
        result(2, stamp_ns=T0 + 2 * PERIOD, log_time_ns=0),
        result(5, stamp_ns=T0 + 5 * PERIOD, log_time_ns=0),  # that truth frame was never written
        result(9, stamp_ns=T0 + 40 * PERIOD, log_time_ns=0),  # far outside the session
    ]
    got = match_truth_frames(res, *_clocks(truth))
    assert got == {0: (1, "stamp"), 1: (2, "stamp")}
    with pytest.raises(ReplayError, match="no estimated frame matches a frame of the truth file"):
        accuracy_against_truth([res[3]], truth, scale_m=0.1)


def test_a_sidecar_without_stamps_matches_by_log_time(truth: Path, tmp_path: Path) -> None:
    with np.load(truth) as z:
        old = {k: z[k] for k in z.files if k != "frame_stamp_ns"}
    path = tmp_path / "old.truth.npz"
    np.savez(path, **old)
    res = [result(i, stamp_ns=T0 + i * PERIOD, log_time_ns=T0 + i * PERIOD + 8_000_000) for i in range(5)]
    acc = accuracy_against_truth(res, path, scale_m=0.1)
    assert (acc["frames_matched_by_stamp"], acc["frames_matched_by_log_time"]) == (0, 5)


def _clocks(truth: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with np.load(truth) as z:
        return z["frame_log_time_ns"], z["frame_stamp_ns"], z["frame_written"]
