"""Alignment: one frame per depth image, wrench interpolated at the stamp, TF handed on, drops counted."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.align import Prefetch, frames
from replay.errors import ReplayError, TopicError
from replay.records import DepthImage, RawMessage, Record, WrenchStamped
from replay.sources import open_log
from replay.sources.base import LogSource, TopicInfo
from replay.topics import TopicOverrides, TopicSelection, discover, select_topics
from tests.replay.conftest import DEPTH_TOPIC, FRAME_DT, WRENCH_TOPIC, K, force_at, torque_at

MakeSession = Callable[..., Any]


@pytest.mark.parametrize("kind", ["mcap_ros2", "ros1", "ros2_sqlite3"])
def test_wrench_interpolated_at_header_stamp(make_session: MakeSession, kind: str) -> None:
    s = make_session(kind, n_frames=6)
    with open_log(s.path) as log:
        al = frames(log, select_topics(log))
        out = list(al)
    assert [f.index for f in out] == list(range(6))
    assert [f.stamp_ns for f in out] == s.depth_stamp_ns
    assert [f.log_time_ns for f in out] == s.depth_log_ns
    stamps = np.array(s.depth_stamp_ns)
    # the F/T samples are linear in time, so interpolation at the stamp is exact
    np.testing.assert_allclose([f.wrench.force for f in out], force_at(stamps), atol=1e-9)
    np.testing.assert_allclose([f.wrench.torque for f in out], torque_at(stamps), atol=1e-9)
    assert all(f.wrench.header_stamp_ns == f.stamp_ns for f in out)
    assert all(f.wrench.frame_id == "ft_sensor" for f in out)
    # intrinsics arrive just after each image: every frame has them
    assert all(f.camera_info is not None for f in out)
    np.testing.assert_array_equal(out[0].camera_info.K, K)
    # every TF record is handed on exactly once, static first
    assert sum(len(f.transforms) for f in out) + al.stats.tf_after_last_frame == 7
    assert out[0].transforms[0].static
    assert al.stats.frames == 6
    assert al.stats.wrench_missing == 0


def test_log_time_source(make_session: MakeSession) -> None:
    s = make_session("mcap_ros2")
    with open_log(s.path) as log:
        out = list(frames(log, select_topics(log), time_source="log"))
    t = np.array(s.depth_log_ns)
    assert [f.stamp_ns for f in out] == s.depth_log_ns
    # on the log clock the F/T samples are 1 ms late: the force at log time t was measured at t - 1 ms
    np.testing.assert_allclose([f.wrench.force for f in out], force_at(t - 1_000_000), atol=1e-9)


def test_samples_outside_tolerance_are_dropped_and_counted(make_session: MakeSession) -> None:
    # one F/T sample per frame: the nearest is 6-7 ms from each stamp
    s = make_session("mcap_ros2", wrench_per_frame=1)
    with open_log(s.path) as log:
        sel = select_topics(log)
        strict = frames(log, sel, tolerance_ns=1_000_000)
        out = list(strict)
        assert all(f.wrench is None for f in out)
        assert strict.stats.wrench_missing == s.n_frames
        loose = frames(log, sel, tolerance_ns=FRAME_DT + 1)
        out = list(loose)
    assert loose.stats.wrench_missing == 0
    np.testing.assert_allclose([f.wrench.force for f in out], force_at(np.array(s.depth_stamp_ns)), atol=1e-9)


def test_missing_wrench_topic_warns_and_frames_have_none(make_session: MakeSession) -> None:
    s = make_session("ros1", with_wrench=False)
    with open_log(s.path) as log:
        with pytest.warns(UserWarning, match="no wrench topic"):
            sel = select_topics(log)
        assert sel.wrench is None
        out = list(frames(log, sel))
        assert len(out) == s.n_frames
        assert all(f.wrench is None for f in out)
        with pytest.raises(TopicError, match="no wrench topic"):
            select_topics(log, require_wrench=True)


def test_missing_depth_topic(make_session: MakeSession) -> None:
    s = make_session("mcap_ros2", with_depth=False)
    with open_log(s.path) as log, pytest.raises(TopicError, match=r"no depth topic"):
        select_topics(log)


def test_bad_options(make_session: MakeSession) -> None:
    s = make_session("mcap_ros2")
    with open_log(s.path) as log:
        sel = select_topics(log)
        with pytest.raises(ReplayError, match="time source 'wall'"):
            frames(log, sel, time_source="wall")  # type: ignore[arg-type]
        with pytest.raises(ReplayError, match="must be >= 0"):
            frames(log, sel, tolerance_ns=-1)


class ListSource(LogSource):
    """A log held in a list of records (for edge cases the writers cannot produce)."""

    format = storage = backend = "memory"

    def __init__(self, records: list[Record]) -> None:
        self.path = Path("memory")
        self.records = records

    def close(self) -> None:
        pass

    @property
    def topics(self) -> list[TopicInfo]:
        types = {DepthImage: "sensor_msgs/msg/Image", WrenchStamped: "geometry_msgs/msg/WrenchStamped"}
        names: dict[str, TopicInfo] = {}
        for r in self.records:
            old = names.get(r.topic)
            names[r.topic] = TopicInfo(r.topic, types[type(r)], (old.count if old else 0) + 1)
        return sorted(names.values(), key=lambda t: t.name)

    @property
    def start_ns(self) -> int | None:
        return self.records[0].log_time_ns

    @property
    def end_ns(self) -> int | None:
        return self.records[-1].log_time_ns

    def raw_messages(
        self, topics: Iterable[str] | None = None, *, start_ns: int | None = None, stop_ns: int | None = None
    ) -> Iterator[RawMessage]:
        raise NotImplementedError

    def decode(self, raw: RawMessage) -> Any:
        raise NotImplementedError

    def _records(self, names: list[str], start_ns: int | None, stop_ns: int | None) -> Iterator[Record]:
        return iter(sorted((r for r in self.records if r.topic in names), key=lambda r: r.log_time_ns))


def _depth(t_log: int, t_stamp: int) -> DepthImage:
    return DepthImage(DEPTH_TOPIC, t_log, t_stamp, "cam", np.ones((2, 2), np.float32), "32FC1")


def _wrench(t_log: int, t_stamp: int, fx: float) -> WrenchStamped:
    return WrenchStamped(WRENCH_TOPIC, t_log, t_stamp, "ft", np.array([fx, 0.0, 0.0]), np.zeros(3))


def _select(src: LogSource) -> TopicSelection:
    return discover(src.topics, TopicOverrides(), warn=False)


def test_out_of_order_depth_dropped_and_late_wrench_counted() -> None:
    ms = 1_000_000
    recs: list[Record] = [
        _depth(100 * ms, 100 * ms),
        _depth(140 * ms, 90 * ms),  # stamp goes backwards: dropped
        _depth(170 * ms, 170 * ms),
    ]
    recs += [_wrench(t * ms, t * ms, float(t)) for t in range(0, 301, 10)]
    recs.append(_wrench(200 * ms + 1, 50 * ms, -1.0))  # arrives after frame 170 ms was emitted, stamp far older
    src = ListSource(recs)
    al = frames(src, _select(src), tolerance_ns=15 * ms)
    out = list(al)
    assert [f.stamp_ns for f in out] == [100 * ms, 170 * ms]
    assert al.stats.depth_out_of_order == 1
    assert al.stats.wrench_late == 1
    np.testing.assert_allclose([f.wrench.force[0] for f in out], [100.0, 170.0])


def test_interpolation_between_uneven_samples_and_hold_at_the_end() -> None:
    ms = 1_000_000
    recs: list[Record] = [_depth(33 * ms, 33 * ms), _depth(70 * ms, 70 * ms)]
    recs += [_wrench(30 * ms, 30 * ms, 1.0), _wrench(40 * ms, 40 * ms, 2.0), _wrench(65 * ms, 65 * ms, 5.0)]
    src = ListSource(recs)
    al = frames(src, _select(src), tolerance_ns=10 * ms)
    out = list(al)
    np.testing.assert_allclose(out[0].wrench.force[0], 1.0 + 0.3 * 1.0)
    # no sample after 70 ms: the one 5 ms before is held, and counted
    np.testing.assert_allclose(out[1].wrench.force[0], 5.0)
    assert al.stats.wrench_held == 1
    assert out[1].wrench.interpolated


def test_a_wrench_window_averages_the_samples_around_the_stamp() -> None:
    """A centred 20 ms window over 500 Hz samples: a linear ramp comes out exact (no lag), the noise of ten
    averaged samples is about 1/√10 of one interpolated sample's; fewer than two samples in the window (the
    log's end) fall back to interpolation / holding; a window wider than twice the tolerance is refused."""
    ms = 1_000_000
    rng = np.random.default_rng(0)
    stamps = [100 * ms + 33 * ms * i for i in range(200)]
    t_f = np.arange(0, stamps[-1] // ms + 3, 2)  # every 2 ms, up to just after the last frame
    noise = rng.normal(0.0, 0.05, len(t_f))
    recs: list[Record] = [_depth(s, s) for s in stamps]
    recs += [_wrench(int(t) * ms, int(t) * ms, 0.001 * float(t) + float(n)) for t, n in zip(t_f, noise, strict=True)]
    src = ListSource(recs)
    ramp = 0.001 * np.array(stamps) / ms
    interp = np.array([f.wrench.force[0] for f in frames(src, _select(src))])
    out = list(frames(src, _select(src), wrench_window_ns=20 * ms))
    mean = np.array([f.wrench.force[0] for f in out])
    assert [f.stamp_ns for f in out] == stamps
    clean = [_wrench(int(t) * ms, int(t) * ms, 0.001 * float(t)) for t in t_f]
    src_clean = ListSource([_depth(s, s) for s in stamps] + clean)
    np.testing.assert_allclose([f.wrench.force[0] for f in frames(src_clean, _select(src_clean),
                                                                   wrench_window_ns=20 * ms)], ramp, atol=1e-12)
    sd_interp, sd_mean = float(np.std(interp - ramp)), float(np.std(mean - ramp))
    assert sd_interp > 0.04  # one sample's noise (0.05), as the interpolation between neighbours gives
    assert sd_mean < 0.5 * sd_interp  # 11 samples in the window: ~0.015 expected
    with pytest.raises(ReplayError, match="wrench_window_ns"):
        frames(src, _select(src), tolerance_ns=5 * ms, wrench_window_ns=20 * ms)


def test_memory_stays_bounded_over_a_long_stream() -> None:
    # 20 s of 1 kHz F/T with 30 Hz depth: the aligner keeps only a window of samples
    ms = 1_000_000
    n_frames = 600
    recs: list[Record] = [_depth(i * 33 * ms + 5 * ms, i * 33 * ms) for i in range(n_frames)]
    recs += [_wrench(t * ms, t * ms, float(t)) for t in range(n_frames * 33 + 10)]
    src = ListSource(recs)
    al = frames(src, _select(src))
    it = iter(al)
    peak = 0
    count = 0
    for f in it:
        count += 1
        peak = max(peak, len(al._it.gi_frame.f_locals["w_t"]))  # type: ignore[attr-defined]
        np.testing.assert_allclose(f.wrench.force[0], f.stamp_ns / ms)
    assert count == n_frames
    assert peak < 600  # far below the 19 800 samples of the stream


def test_prefetch_keeps_the_order_and_raises_where_the_source_failed() -> None:
    def items() -> Iterator[int]:
        yield from range(7)
        raise ReplayError("log.mcap: chunk 3 is truncated")

    pf = Prefetch(items(), depth=2)
    got = [next(pf) for _ in range(7)]
    with pytest.raises(ReplayError, match="chunk 3 is truncated"):
        next(pf)
    assert got == list(range(7))
    assert list(pf) == []  # finished: no second error, no hang
    pf.close()
    assert list(Prefetch(iter(range(100)), depth=3)) == list(range(100))
    with pytest.raises(ValueError, match="depth must be >= 1"):
        Prefetch(iter([]), depth=0)


def test_prefetch_close_stops_reading_early() -> None:
    """The consumer stops after two items: the thread stops within its queue's depth and the wrapped source is not
    read to its end (the pipeline closes the log right after)."""
    import threading

    read: list[int] = []
    many = threading.Event()

    def items() -> Iterator[int]:
        for i in range(10_000):
            read.append(i)
            if i > 20:
                many.set()
            yield i

    pf = Prefetch(items(), depth=4)
    assert [next(pf), next(pf)] == [0, 1]
    pf.close()
    assert not pf._thread.is_alive()
    assert len(read) <= 2 + 4 + 2  # two consumed, the queue's four, the one being put and the one after
    assert not many.is_set()
    with pytest.raises(StopIteration):
        next(pf)
