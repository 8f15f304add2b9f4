"""Typed records decoded from robot logs (one frozen dataclass per message kind).

Every record carries the topic it came from, ``log_time_ns`` (the time the recorder wrote it, the log's
own clock) and ``header_stamp_ns`` (the sender's ``header.stamp``; for header-less messages such as
``geometry_msgs/Wrench`` it equals ``log_time_ns``), both ``int`` nanoseconds, and the ``frame_id`` the data
is expressed in. Arrays are numpy; a record's arrays are not shared with other records (a depth image's
``pixels`` may view the message buffer it was decoded from, read-only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RawMessage:
    """One undecoded message as stored in the log.

    ``data`` is the serialized payload, byte for byte (CDR for ROS 2 logs, ROS 1 serialization for ``.bag``);
    ``msgtype`` is the normalised ROS 2 style type name (``pkg/msg/Type``); ``channel_id`` the reader's id of
    the channel/connection it came on (-1 when unknown).
    """

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes
    channel_id: int = -1


@dataclass(frozen=True)
class DepthImage:
    """A depth image, in the camera frame ``frame_id`` (an ``*_optical_frame``: z forward).

    ``pixels`` (H, W) as recorded (native byte order, row padding removed): uint16 millimetres for
    ``16UC1``/``mono16``, float32 metres for ``32FC1``; ``depth_scale_m`` is metres per pixel unit (0.001 or
    1.0), so ``calibration.depth_to_points(rec.pixels, K, depth_scale_m=rec.depth_scale_m)`` needs no
    conversion. ``depth_m`` (H, W) float32 metres is computed on first access (about 0.5 ms for 640x480)
    and cached. Invalid pixels keep their recorded value, 0 or NaN: treat NaN and values <= 0 as invalid.
    ``encoding`` is the recorded encoding.
    """

    topic: str
    log_time_ns: int
    header_stamp_ns: int
    frame_id: str
    pixels: NDArray[np.generic]
    encoding: str
    depth_scale_m: float = 1.0

    @cached_property
    def depth_m(self) -> F32:
        """(H, W) float32 metres (a new array; cached)."""
        if self.depth_scale_m == 1.0:
            return np.array(self.pixels, dtype=np.float32)
        return np.multiply(self.pixels, np.float32(self.depth_scale_m), dtype=np.float32)


@dataclass(frozen=True)
class CameraInfo:
    """Camera intrinsics as recorded (``sensor_msgs/CameraInfo``).

    ``K`` (3, 3) float64 pixels, ``D`` (n,) float64, ``R`` (3, 3), ``P`` (3, 4) float64; ``width``/``height``
    pixels; ``distortion_model`` as recorded (``plumb_bob``, ``rational_polynomial``, ``equidistant`` ...).
    """

    topic: str
    log_time_ns: int
    header_stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: F64
    D: F64
    distortion_model: str
    R: F64
    P: F64


@dataclass(frozen=True)
class PointCloud:
    """A point cloud (``sensor_msgs/PointCloud2``, x/y/z only).

    ``points`` (N, 3) float32 metres in ``frame_id``; N = height × width, row-major, non-finite points
    kept (organised clouds mark missing returns with NaN); ``height``/``width`` as recorded (height 1:
    unorganised).
    """

    topic: str
    log_time_ns: int
    header_stamp_ns: int
    frame_id: str
    points: F32
    height: int
    width: int


@dataclass(frozen=True)
class WrenchStamped:
    """A force/torque sample as recorded (raw: bias and payload not removed).

    ``force`` (3,) float64 newtons, ``torque`` (3,) float64 newton-metres, both in the sensor frame
    ``frame_id`` (empty for a header-less ``geometry_msgs/Wrench``). ``interpolated`` is True for a sample the
    aligner interpolated at a frame's stamp.
    """

    topic: str
    log_time_ns: int
    header_stamp_ns: int
    frame_id: str
    force: F64
    torque: F64
    interpolated: bool = False


@dataclass(frozen=True)
class TransformStamped:
    """One transform of a TF message: the pose of ``child`` in ``parent``.

    ``translation`` (3,) float64 metres, ``quaternion_xyzw`` (4,) float64 (unit, ROS order x, y, z, w), so
    that ``p_parent = R(q) @ p_child + t``. ``frame_id`` equals ``parent``. ``static``: from ``/tf_static``.
    """

    topic: str
    log_time_ns: int
    header_stamp_ns: int
    frame_id: str
    parent: str
    child: str
    translation: F64
    quaternion_xyzw: F64
    static: bool


Record = DepthImage | CameraInfo | PointCloud | WrenchStamped | TransformStamped


@dataclass(frozen=True)
class Frame:
    """One aligned frame: a depth image with what replay needs at its stamp.

    ``index`` counts emitted frames from 0; ``log_time_ns`` is the depth image's log time; ``stamp_ns`` the
    time the frame is aligned at (the depth header stamp with ``time_source="header"``, else its log time).
    ``wrench`` is the raw wrench linearly interpolated at ``stamp_ns`` (None when no sample lies within the
    tolerance); ``camera_info`` the latest intrinsics received (None if the log has none);
    ``transforms`` the TF records read since the previous frame, static ones first.
    """

    index: int
    log_time_ns: int
    stamp_ns: int
    depth: DepthImage
    camera_info: CameraInfo | None
    wrench: WrenchStamped | None
    transforms: tuple[TransformStamped, ...] = field(default=())
