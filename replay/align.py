"""Time alignment: one :class:`~replay.records.Frame` per depth image, streaming.

For each depth image the aligner waits (in stream order, never by wall clock) until the wrench and TF
streams have passed the image's stamp, or until the log has moved ``max_latency_ns`` past the image, then
emits the frame with:

- ``wrench``: the raw F/T sample linearly interpolated at the stamp from the samples just before and after,
  each within ``tolerance_ns`` of it; when only one side lies within the tolerance, that sample is held; when
  none does, ``wrench`` is None and ``stats.wrench_missing`` counts the frame. With ``wrench_window_ns`` > 0,
  the mean of the samples within half that window either side of the stamp instead (narrowed to stay
  symmetric where the stream ends sooner), where there are at least two: a centred mean, no lag on a load that
  changes linearly over the window, and the F/T noise divided by the square root of the samples averaged;
  else the interpolation.
- ``camera_info``: the latest intrinsics read so far.
- ``transforms``: every TF record read since the previous frame, static ones first (feed them to a TF
  buffer and look up at ``stamp_ns``).

Times: ``time_source="header"`` aligns on ``header.stamp`` (depth, wrench and TF), ``"log"`` on the log
times. Depth images whose time does not increase are dropped (``stats.depth_out_of_order``); wrench samples
older than what has already been emitted are dropped (``stats.wrench_late``). Memory is bounded by the
latency window: a few frames and the F/T samples that span them.
"""

from __future__ import annotations

import bisect
import itertools
import queue
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any, Literal, TypeVar

import numpy as np

from replay.errors import ReplayError
from replay.records import CameraInfo, DepthImage, Frame, TransformStamped, WrenchStamped
from replay.sources.base import LogSource
from replay.topics import TopicSelection

T = TypeVar("T")

TimeSource = Literal["header", "log"]

DEFAULT_TOLERANCE_NS = 20_000_000
"""Default pairing tolerance: 20 ms (F/T runs at 100-1000 Hz, so two samples bracket every stamp)."""
DEFAULT_MAX_LATENCY_NS = 500_000_000
"""Default wait for late wrench/TF samples, in log time: 0.5 s."""


@dataclass
class AlignStats:
    """Counters of one alignment run (updated while frames stream)."""

    depth_images: int = 0
    frames: int = 0
    depth_out_of_order: int = 0
    wrench_samples: int = 0
    wrench_late: int = 0
    wrench_missing: int = 0
    wrench_held: int = 0
    camera_info_missing: int = 0
    tf_records: int = 0
    tf_after_last_frame: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a JSON-ready dict."""
        return asdict(self)


class FrameAligner:
    """An iterator of :class:`Frame` over a log; ``stats`` holds the counters (final once exhausted)."""

    def __init__(
        self,
        source: LogSource,
        selection: TopicSelection,
        *,
        time_source: TimeSource = "header",
        tolerance_ns: int = DEFAULT_TOLERANCE_NS,
        max_latency_ns: int = DEFAULT_MAX_LATENCY_NS,
        start_ns: int | None = None,
        stop_ns: int | None = None,
        wrench_window_ns: int = 0,
    ) -> None:
        if time_source not in ("header", "log"):
            raise ReplayError(f"time source {time_source!r} is not 'header' or 'log'")
        if tolerance_ns < 0 or max_latency_ns < 0:
            raise ReplayError(f"tolerance_ns ({tolerance_ns}) and max_latency_ns ({max_latency_ns}) must be >= 0")
        if not 0 <= wrench_window_ns <= 2 * tolerance_ns:
            raise ReplayError(f"wrench_window_ns ({wrench_window_ns}) must be between 0 and twice tolerance_ns "
                              f"({2 * tolerance_ns})")
        self.wrench_half_window_ns = int(wrench_window_ns) // 2
        self.source = source
        self.selection = selection
        self.time_source = time_source
        self.tolerance_ns = int(tolerance_ns)
        self.max_latency_ns = int(max_latency_ns)
        self.start_ns = start_ns
        self.stop_ns = stop_ns
        self.stats = AlignStats()
        self._it = self._run()

    def __iter__(self) -> FrameAligner:
        return self

    def __next__(self) -> Frame:
        return next(self._it)

    def _t(self, rec: DepthImage | WrenchStamped | TransformStamped) -> int:
        return rec.header_stamp_ns if self.time_source == "header" else rec.log_time_ns

    def _run(self) -> Iterator[Frame]:
        sel = self.selection
        dynamic_tf = {n for n in sel.tf if not n.rstrip("/").endswith("tf_static")}
        pending: deque[DepthImage] = deque()
        w_t: list[int] = []
        w_rec: list[WrenchStamped] = []
        info: CameraInfo | None = None
        tf_buf: list[TransformStamped] = []
        tf_latest: int | None = None
        last_stamp: int | None = None
        stats = self.stats

        def ready(d: DepthImage, now: int) -> bool:
            if now - d.log_time_ns > self.max_latency_ns + self.tolerance_ns:
                return True
            s = self._t(d)
            if sel.wrench is not None and (not w_t or w_t[-1] < s + self.wrench_half_window_ns):
                return False
            if dynamic_tf and (tf_latest is None or tf_latest < s):
                return False
            return not (sel.camera_info is not None and info is None)

        def emit(d: DepthImage) -> Frame | None:
            nonlocal last_stamp, tf_buf
            s = self._t(d)
            if last_stamp is not None and s <= last_stamp:
                stats.depth_out_of_order += 1
                return None
            last_stamp = s
            wrench = self._wrench_at(s, d, w_t, w_rec) if sel.wrench is not None else None
            if sel.camera_info is not None and info is None:
                stats.camera_info_missing += 1
            transforms = tuple(sorted(tf_buf, key=lambda r: not r.static))
            tf_buf = []
            frame = Frame(
                index=stats.frames,
                log_time_ns=d.log_time_ns,
                stamp_ns=s,
                depth=d,
                camera_info=info,
                wrench=wrench,
                transforms=transforms,
            )
            stats.frames += 1
            # forget F/T samples no later frame can use (keep one before the horizon)
            horizon = s - self.tolerance_ns
            k = bisect.bisect_left(w_t, horizon) - 1
            if k > 256:
                del w_t[:k], w_rec[:k]
            return frame

        for rec in self.source.messages(sel.topics(), self.start_ns, self.stop_ns):
            topic = rec.topic
            if topic == sel.wrench and isinstance(rec, WrenchStamped):  # the most frequent first
                stats.wrench_samples += 1
                t = self._t(rec)
                if last_stamp is not None and t < last_stamp - self.tolerance_ns:
                    stats.wrench_late += 1
                elif not w_t or t >= w_t[-1]:
                    w_t.append(t)
                    w_rec.append(rec)
                else:
                    i = bisect.bisect_right(w_t, t)
                    w_t.insert(i, t)
                    w_rec.insert(i, rec)
            elif topic == sel.depth and isinstance(rec, DepthImage):
                stats.depth_images += 1
                pending.append(rec)
            elif topic == sel.camera_info and isinstance(rec, CameraInfo):
                info = rec
            elif isinstance(rec, TransformStamped):
                stats.tf_records += 1
                tf_buf.append(rec)
                if rec.topic in dynamic_tf:
                    t = self._t(rec)
                    tf_latest = t if tf_latest is None else max(tf_latest, t)
            now = rec.log_time_ns
            while pending and ready(pending[0], now):
                frame = emit(pending.popleft())
                if frame is not None:
                    yield frame
        while pending:
            frame = emit(pending.popleft())
            if frame is not None:
                yield frame
        stats.tf_after_last_frame = len(tf_buf)

    def _wrench_at(self, s: int, d: DepthImage, w_t: list[int], w_rec: list[WrenchStamped]) -> WrenchStamped | None:
        half = min(self.wrench_half_window_ns, w_t[-1] - s, s - w_t[0]) if w_t else 0
        if half > 0:  # symmetric about the stamp even at the stream's ends (a ramp's mean is its middle)
            lo, hi = bisect.bisect_left(w_t, s - half), bisect.bisect_right(w_t, s + half)
            if hi - lo >= 2:
                src = w_rec[lo]
                return WrenchStamped(
                    topic=src.topic, log_time_ns=d.log_time_ns, header_stamp_ns=s, frame_id=src.frame_id,
                    force=np.mean([r.force for r in w_rec[lo:hi]], axis=0).astype(np.float64),
                    torque=np.mean([r.torque for r in w_rec[lo:hi]], axis=0).astype(np.float64),
                    interpolated=True,
                )
        tol = self.tolerance_ns
        i = bisect.bisect_left(w_t, s)
        before = i - 1 if i - 1 >= 0 and s - w_t[i - 1] <= tol else None
        after = i if i < len(w_t) and w_t[i] - s <= tol else None
        if after is not None and w_t[after] == s:
            before = None
        if before is not None and after is not None:
            t0, t1 = w_t[before], w_t[after]
            a = (s - t0) / (t1 - t0)
            r0, r1 = w_rec[before], w_rec[after]
            force = (1.0 - a) * r0.force + a * r1.force
            torque = (1.0 - a) * r0.torque + a * r1.torque
            src = r0
        elif before is not None or after is not None:
            src = w_rec[before if before is not None else after]  # type: ignore[index]
            force, torque = src.force.copy(), src.torque.copy()
            if w_t[before if before is not None else after] != s:  # type: ignore[index]
                self.stats.wrench_held += 1
        else:
            self.stats.wrench_missing += 1
            return None
        return WrenchStamped(
            topic=src.topic,
            log_time_ns=d.log_time_ns,
            header_stamp_ns=s,
            frame_id=src.frame_id,
            force=np.asarray(force, dtype=np.float64),
            torque=np.asarray(torque, dtype=np.float64),
            interpolated=True,
        )


def frames(
    source: LogSource,
    selection: TopicSelection,
    *,
    time_source: TimeSource = "header",
    tolerance_ns: int = DEFAULT_TOLERANCE_NS,
    max_latency_ns: int = DEFAULT_MAX_LATENCY_NS,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    wrench_window_ns: int = 0,
) -> FrameAligner:
    """Aligned frames of ``source`` (an iterator; its ``.stats`` counts what was dropped).

    ``tolerance_ns``: the largest gap between a frame's stamp and a wrench sample used for it;
    ``max_latency_ns``: how far (in log time) past a depth image to wait for late samples;
    ``start_ns``/``stop_ns``: the log-time window read; ``wrench_window_ns``: average the F/T samples over this
    window centred on the stamp (0: interpolate). See the module docstring.
    """
    return FrameAligner(
        source,
        selection,
        time_source=time_source,
        tolerance_ns=tolerance_ns,
        max_latency_ns=max_latency_ns,
        start_ns=start_ns,
        stop_ns=stop_ns,
        wrench_window_ns=wrench_window_ns,
    )


def first_frames(
    source: LogSource, selection: TopicSelection, *, time_source: TimeSource = "header", max_frames: int | None = None,
    wrench_window_ns: int = 0,
) -> tuple[Iterator[Frame], AlignStats]:
    """:func:`frames`, stopped after ``max_frames`` (None: all), and the aligner's live counters."""
    aligner = frames(source, selection, time_source=time_source, wrench_window_ns=wrench_window_ns)
    out: Iterator[Frame] = aligner if max_frames is None else itertools.islice(aligner, max_frames)
    return out, aligner.stats


class Prefetch(Iterator[T]):
    """Iterate ``items`` in a background thread, up to ``depth`` items ahead (a bounded queue).

    For the log: decompressing and decoding the next depth images (zstd and numpy release the GIL) overlaps the
    estimation of the current one. Exceptions raised by ``items`` are re-raised here, in the consumer, at the
    position where they occurred; :meth:`close` stops the thread (call it before closing what ``items`` reads:
    the thread is a daemon, but until then it may still be reading). The wrapped iterator is only ever advanced
    by the thread.
    """

    _DONE = object()

    def __init__(self, items: Iterator[T], *, depth: int = 4, name: str = "virdo-est-prefetch") -> None:
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._finished = False

        def run() -> None:
            try:
                for item in items:
                    if not self._put(item):
                        return
                self._put(Prefetch._DONE)
            except BaseException as exc:  # handed to the consumer
                self._put(_Raised(exc))

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __next__(self) -> T:
        if self._finished:
            raise StopIteration
        item = self._queue.get()
        if item is Prefetch._DONE:
            self._finished = True
            raise StopIteration
        if isinstance(item, _Raised):
            self._finished = True
            raise item.exc
        return item

    def close(self) -> None:
        """Stop the thread (it exits after at most one more item) and wait for it."""
        self._finished = True
        self._stop.set()
        self._thread.join()


@dataclass(frozen=True)
class _Raised:
    exc: BaseException
