"""``--tare auto``: the F/T bias from the wrench stream's first rest stretch (:mod:`calibration.rest`), read from
as little of the log as gives the same answer (re-exported by :mod:`replay.pipeline`)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import CalibrationError, FTCalibration
from calibration.rest import RestConfig, RestStretch, find_rest, tare_at_rest
from replay.errors import ReplayError

F64 = NDArray[np.float64]

__all__ = ["TARE_READ_NS", "TARE_REST", "TARE_SHORT_NS", "auto_tare", "auto_tare_rest"]


TARE_REST = (
    RestConfig(),
    # short sessions: 60 ms still averages 30+ samples of a 500 Hz-1 kHz sensor
    RestConfig(min_duration_ns=60_000_000, block_ns=20_000_000),
)
"""Rest detectors tried in turn by ``--tare auto`` (:mod:`calibration.rest`: no trend and no level change
against the stream's own noise; the default first, then, for a wrench stream shorter than
:data:`TARE_SHORT_NS`, a short-session one)."""
TARE_SHORT_NS = 2_000_000_000
"""Wrench streams shorter than this may rest for only 60 ms (a test session of 20 frames); longer ones need the
default 0.5 s (60 ms of a vigorously shaken tool can look as still as rest)."""


def _tare_rest(stamps: NDArray[np.int64], forces: F64, torques: F64, *,
               frame: str) -> tuple[FTCalibration, RestStretch]:
    """The bias of the first rest stretch and the stretch, with the detectors of :data:`TARE_REST` in turn."""
    last: CalibrationError | None = None
    short = len(stamps) > 0 and int(stamps[-1]) - int(stamps[0]) < TARE_SHORT_NS
    for cfg in TARE_REST if short else TARE_REST[:1]:
        try:
            return tare_at_rest(stamps, forces, torques, frame=frame, config=cfg)
        except CalibrationError as exc:
            last = exc
    assert last is not None
    raise last


def _tare(stamps: NDArray[np.int64], forces: F64, torques: F64, *, frame: str) -> FTCalibration:
    """The bias of the first rest stretch (:func:`_tare_rest` without the stretch)."""
    return _tare_rest(stamps, forces, torques, frame=frame)[0]


TARE_READ_NS = (3_000_000_000, 30_000_000_000)
"""``--tare auto`` reads the wrench stream's first 3 s, and its first 30 s only when those hold no settled
static stretch (reading a wrench topic decompresses the log's chunks, depth images and all)."""


def auto_tare(source: Any, topic: str) -> FTCalibration:
    """The bias of the first rest stretch of ``topic`` within the log's first 30 s (``--tare auto``)."""
    return auto_tare_rest(source, topic)[0]


def auto_tare_rest(source: Any, topic: str) -> tuple[FTCalibration, RestStretch, int]:
    """:func:`auto_tare` with the rest stretch it used and the stamp (ns) of the stream's first sample.

    The same answer as reading all 30 s, sooner: a rest stretch that the default detector ends on a change (a
    trend, a level or noise change) more than a block before the end of a shorter read is found the same way in
    the longer one (every decision of the detector depends only on the samples up to the block it tests);
    otherwise the read grows."""
    first = TARE_REST[0]
    short, full = TARE_READ_NS
    stamps, forces, torques, frame = _wrench_samples(source, topic, short)
    rest = find_rest(stamps, forces, torques, config=first)
    if rest is not None and rest.ended_by == "change" and rest.stop_ns + 2 * first.block_ns < int(stamps[-1]):
        cal = FTCalibration(bias_force_N=rest.mean_force_N, bias_torque_Nm=rest.mean_torque_Nm, frame=frame,
                            n_segments=1)
        return cal, rest, int(stamps[0])
    stamps, forces, torques, frame = _wrench_samples(source, topic, full)
    cal, rest = _tare_rest(stamps, forces, torques, frame=frame)
    return cal, rest, int(stamps[0])


def _wrench_samples(source: Any, topic: str, limit_ns: int) -> tuple[NDArray[np.int64], F64, F64, str]:
    """The first ``limit_ns`` of the wrench stream (for the tare): stamps, forces, torques, frame id."""
    stamps: list[int] = []
    forces: list[F64] = []
    torques: list[F64] = []
    frame = ""
    start: int | None = None
    for rec in source.messages([topic]):
        if not hasattr(rec, "force"):
            continue
        start = rec.log_time_ns if start is None else start
        if rec.log_time_ns - start > limit_ns:
            break
        stamps.append(rec.header_stamp_ns)
        forces.append(rec.force)
        torques.append(rec.torque)
        frame = rec.frame_id or frame
    if not stamps:
        raise ReplayError(f"{source.path}: topic {topic} holds no wrench sample")
    order = np.argsort(np.asarray(stamps), kind="stable")
    return (
        np.asarray(stamps, dtype=np.int64)[order],
        np.asarray(forces)[order],
        np.asarray(torques)[order],
        frame,
    )
