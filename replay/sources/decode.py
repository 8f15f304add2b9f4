"""Turn decoded ROS messages (from rosbags or from mcap_ros2) into typed records.

Both decoding stacks give objects with attribute access; they differ in how arrays come back (rosbags:
numpy arrays; mcap_ros2: ``bytes`` for ``uint8[]`` and lists otherwise) and ROS 1 and ROS 2 differ in field
names (``K`` vs ``k``, ``nsec`` vs ``nanosec``). The functions here accept all of these.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from replay.errors import LogReadError
from replay.records import (
    CameraInfo,
    DepthImage,
    PointCloud,
    Record,
    TransformStamped,
    WrenchStamped,
)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
WRENCH = "geometry_msgs/msg/Wrench"
TF2 = "tf2_msgs/msg/TFMessage"
TF1 = "tf/msg/tfMessage"

#: Message types :func:`to_records` decodes, by role.
DEPTH_TYPES = (IMAGE, COMPRESSED_IMAGE)
CAMERA_INFO_TYPES = (CAMERA_INFO,)
CLOUD_TYPES = (POINT_CLOUD2,)
WRENCH_TYPES = (WRENCH_STAMPED, WRENCH)
TF_TYPES = (TF2, TF1)
SUPPORTED_TYPES = frozenset(DEPTH_TYPES + CAMERA_INFO_TYPES + CLOUD_TYPES + WRENCH_TYPES + TF_TYPES)

_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def normalize_type(name: str) -> str:
    """``pkg/Type`` (ROS 1, MCAP ros1 profile) or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _field(msg: Any, *names: str) -> Any:
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(f"message has none of the fields {', '.join(names)}")


def stamp_ns(stamp: Any) -> int:
    """A ROS time (``sec`` + ``nanosec``/``nsec``) as int nanoseconds."""
    try:
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    except AttributeError:
        sec = int(_field(stamp, "sec", "secs"))
        nsec = int(_field(stamp, "nanosec", "nsec", "nsecs"))
        return sec * 1_000_000_000 + nsec


def _bytes(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1)
    if isinstance(data, bytes | bytearray | memoryview):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8)


def _f64(values: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    return arr.reshape(shape) if shape is not None else arr


def _depth_record(msg: Any, *, topic: str, log_time_ns: int, pixels: np.ndarray, encoding: str,
                  scale: float) -> DepthImage:
    """The :class:`DepthImage` of a depth message (its header's stamp and frame), its pixels made read-only."""
    pixels.flags.writeable = False
    return DepthImage(
        topic=topic,
        log_time_ns=log_time_ns,
        header_stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        pixels=pixels,
        encoding=encoding,
        depth_scale_m=scale,
    )


_COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport's ConfigHeader


def decode_compressed_depth(msg: Any, *, topic: str, log_time_ns: int) -> DepthImage:
    """A depth ``sensor_msgs/CompressedImage`` -> :class:`DepthImage`, lossless for 16-bit depth. Two kinds:

    - ``compressed_depth_image_transport`` (the ``…/compressedDepth`` topics; format ``"16UC1; compressedDepth
      png"``, ``"32FC1; compressedDepth png"`` or, from older versions, ``"16UC1; compressedDepth"``): a 12-byte
      header (format, two float32 quantisation parameters A, B) and a 16-bit PNG: the millimetres themselves for
      16UC1 (A and B unused, whatever they hold); for 32FC1 a quantised inverse depth q, depth = A / (q − B)
      metres, 0 = no depth (NaN);
    - image_transport's ``compressed`` plugin given a 16-bit image (``…/compressed`` topics; format ``"16UC1; png
      compressed"``, ``"mono16; png compressed …"``, or plain ``"png"`` from old drivers): a plain 16-bit PNG of
      the millimetres, no header.

    RVL-coded images, JPEG and 8-bit or colour images are refused with the reason."""
    import cv2

    fmt = str(msg.format)
    enc, _, rest = fmt.partition(";")
    enc, rest = enc.strip(), rest.strip()
    if not rest.startswith("compressedDepth"):
        if (rest.split()[:1] or [enc]) == ["png"]:
            return _png_depth(msg, fmt, enc, topic=topic, log_time_ns=log_time_ns)
        raise LogReadError(
            f"topic {topic}: CompressedImage with format {fmt!r} is not a compressedDepth or 16-bit PNG depth "
            "image (JPEG is lossy and for colour images); give the depth topic with --depth-topic"
        )
    method = rest.removeprefix("compressedDepth").strip() or "png"
    if method != "png":
        raise LogReadError(
            f"topic {topic}: compressedDepth {method!r} images are not supported (png is): record the raw Image "
            "topic or compressedDepth with png"
        )
    if enc not in ("16UC1", "mono16", "32FC1"):
        raise LogReadError(f"topic {topic}: compressedDepth encoding {enc!r} is not 16UC1, mono16 or 32FC1")
    buf = _bytes(msg.data)
    head = _COMPRESSED_DEPTH_HEADER.size
    if buf.size <= head:
        raise LogReadError(f"topic {topic}: compressedDepth data of {buf.size} bytes holds no image")
    _, quant_a, quant_b = _COMPRESSED_DEPTH_HEADER.unpack_from(buf[:head].tobytes())
    img = cv2.imdecode(np.ascontiguousarray(buf[head:]), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        got = "nothing" if img is None else f"a {img.dtype} image of shape {img.shape}"
        raise LogReadError(f"topic {topic}: the compressedDepth PNG decodes to {got}, not a 16-bit depth image")
    pixels: np.ndarray
    if enc == "32FC1":
        q = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (q - np.float32(quant_b))
        pixels = np.where(img > 0, depth, np.float32(np.nan)).astype(np.float32)
        scale = 1.0
    else:
        pixels, scale = img, 0.001
    return _depth_record(msg, topic=topic, log_time_ns=log_time_ns, pixels=pixels, encoding=enc, scale=scale)


def _png_depth(msg: Any, fmt: str, enc: str, *, topic: str, log_time_ns: int) -> DepthImage:
    """The plain 16-bit PNG of image_transport's ``compressed`` plugin (no compressedDepth header)."""
    import cv2

    if enc not in ("16UC1", "mono16", "png"):
        raise LogReadError(
            f"topic {topic}: CompressedImage with format {fmt!r} holds a {enc} image, not 16-bit depth (16UC1 or "
            "mono16)"
        )
    img = cv2.imdecode(np.ascontiguousarray(_bytes(msg.data)), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        got = "nothing" if img is None else f"a {img.dtype} image of shape {img.shape}"
        raise LogReadError(f"topic {topic}: the PNG of format {fmt!r} decodes to {got}, not a 16-bit depth image")
    return _depth_record(msg, topic=topic, log_time_ns=log_time_ns, pixels=img, encoding="16UC1", scale=0.001)


def decode_depth(msg: Any, *, topic: str, log_time_ns: int) -> DepthImage:
    """A ``sensor_msgs/Image`` with encoding 16UC1/mono16 (mm) or 32FC1 (m) -> :class:`DepthImage`."""
    enc = str(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    big = bool(msg.is_bigendian)
    dtype: np.dtype[Any]
    if enc in ("16UC1", "mono16"):
        dtype, scale = np.dtype(">u2" if big else "<u2"), 0.001
    elif enc == "32FC1":
        dtype, scale = np.dtype(">f4" if big else "<f4"), 1.0
    else:
        raise LogReadError(
            f"topic {topic}: image encoding {enc!r} is not a depth encoding (expected 16UC1, mono16 or 32FC1)"
        )
    buf = _bytes(msg.data)
    row = w * dtype.itemsize
    if step < row or buf.size < step * (h - 1) + row:
        raise LogReadError(
            f"topic {topic}: image data of {buf.size} bytes too short for {w}x{h} {enc} with step {step}"
        )
    pixels: np.ndarray[tuple[int, int], np.dtype[Any]]
    if h == 0 or w == 0:
        pixels = np.zeros((h, w), dtype=dtype)
    elif step == row:
        pixels = buf[: h * row].view(dtype).reshape(h, w)
    else:
        rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
        pixels = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    if not pixels.dtype.isnative:
        pixels = pixels.astype(pixels.dtype.newbyteorder("="))
    return _depth_record(msg, topic=topic, log_time_ns=log_time_ns, pixels=pixels, encoding=enc, scale=scale)


def decode_camera_info(msg: Any, *, topic: str, log_time_ns: int) -> CameraInfo:
    """A ``sensor_msgs/CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d`` names) -> :class:`CameraInfo`."""
    return CameraInfo(
        topic=topic,
        log_time_ns=log_time_ns,
        header_stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        width=int(msg.width),
        height=int(msg.height),
        K=_f64(_field(msg, "k", "K"), (3, 3)),
        D=_f64(_field(msg, "d", "D")),
        distortion_model=str(msg.distortion_model),
        R=_f64(_field(msg, "r", "R"), (3, 3)),
        P=_f64(_field(msg, "p", "P"), (3, 4)),
    )


def decode_point_cloud(msg: Any, *, topic: str, log_time_ns: int) -> PointCloud:
    """A ``sensor_msgs/PointCloud2`` with float x, y, z fields (any order, padding, row padding)."""
    fields = {str(f.name): f for f in msg.fields}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise LogReadError(f"topic {topic}: PointCloud2 has no field {missing[0]!r}")
    h, w = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    end = ">" if bool(msg.is_bigendian) else "<"
    names, formats, offsets = [], [], []
    for c in "xyz":
        f = fields[c]
        if int(f.datatype) not in _PF_DTYPES:
            raise LogReadError(f"topic {topic}: PointCloud2 field {c!r} has unknown datatype {f.datatype}")
        names.append(c)
        formats.append(end + _PF_DTYPES[int(f.datatype)])
        offsets.append(int(f.offset))
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    buf = _bytes(msg.data)
    if point_step <= 0 or row_step < w * point_step or buf.size < (row_step * (h - 1) + w * point_step if h else 0):
        raise LogReadError(
            f"topic {topic}: PointCloud2 data of {buf.size} bytes does not fit {w}x{h} points "
            f"(point_step {point_step}, row_step {row_step})"
        )
    if h * w == 0:
        pts = np.zeros((0, 3), dtype=np.float32)
    else:
        if row_step == w * point_step or h == 1:
            a = np.frombuffer(buf[: h * w * point_step].tobytes(), dtype=dt)
        else:
            a = np.concatenate(
                [np.frombuffer(buf[r * row_step : r * row_step + w * point_step].tobytes(), dtype=dt) for r in range(h)]
            )
        pts = np.stack([a["x"], a["y"], a["z"]], axis=-1).astype(np.float32)
    return PointCloud(
        topic=topic,
        log_time_ns=log_time_ns,
        header_stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        points=pts,
        height=h,
        width=w,
    )


def _vec(v: Any) -> np.ndarray:
    return np.array([float(v.x), float(v.y), float(v.z)], dtype=np.float64)


def decode_wrench(msg: Any, msgtype: str, *, topic: str, log_time_ns: int) -> WrenchStamped:
    """``geometry_msgs/WrenchStamped`` or header-less ``geometry_msgs/Wrench`` -> :class:`WrenchStamped`."""
    if msgtype == WRENCH:
        return WrenchStamped(
            topic=topic,
            log_time_ns=log_time_ns,
            header_stamp_ns=log_time_ns,
            frame_id="",
            force=_vec(msg.force),
            torque=_vec(msg.torque),
        )
    f, t = msg.wrench.force, msg.wrench.torque
    ft = np.array(((f.x, f.y, f.z), (t.x, t.y, t.z)), dtype=np.float64)  # one allocation per sample
    return WrenchStamped(
        topic=topic,
        log_time_ns=log_time_ns,
        header_stamp_ns=stamp_ns(msg.header.stamp),
        frame_id=str(msg.header.frame_id),
        force=ft[0],
        torque=ft[1],
    )


_U32 = struct.Struct("<I")
_TIME2 = struct.Struct("<iI")
_HDR1 = struct.Struct("<III")
_SIX = struct.Struct("<6d")


def fast_wrench_stamped(data: bytes, *, ros2: bool, topic: str, log_time_ns: int) -> WrenchStamped | None:
    """Decode a serialized ``geometry_msgs/WrenchStamped`` without building message objects.

    ``data``: little-endian ROS 2 CDR (``ros2``) or ROS 1 bytes. Returns None when the bytes do not have
    exactly the expected layout (big-endian CDR, wrong length ...): the caller then uses the generic decoder,
    which reports the precise problem. Tested to agree with rosbags on both encodings.
    """
    try:
        if ros2:
            if data[:2] != b"\x00\x01":
                return None
            sec, nsec = _TIME2.unpack_from(data, 4)
            (n,) = _U32.unpack_from(data, 12)
            end = 16 + n
            frame = data[16 : end - 1]
            off = 4 + ((end - 4 + 7) & ~7)  # 8-byte alignment relative to the payload
        else:
            _seq, sec, nsec = _HDR1.unpack_from(data, 0)
            (n,) = _U32.unpack_from(data, 12)
            end = 16 + n
            frame = data[16:end]
            off = end
        if len(data) != off + 48:
            return None
        ft = np.array(_SIX.unpack_from(data, off), dtype=np.float64).reshape(2, 3)
    except (struct.error, ValueError):
        return None
    return WrenchStamped(
        topic=topic,
        log_time_ns=log_time_ns,
        header_stamp_ns=sec * 1_000_000_000 + nsec,
        frame_id=bytes(frame).decode(errors="replace"),
        force=ft[0],
        torque=ft[1],
    )


def decode_tf(msg: Any, *, topic: str, log_time_ns: int) -> list[TransformStamped]:
    """A ``tf2_msgs/TFMessage`` or legacy ``tf/tfMessage`` -> one record per transform."""
    static = topic.rstrip("/").endswith("tf_static")
    out = []
    for tr in msg.transforms:
        q = tr.transform.rotation
        parent = str(tr.header.frame_id).lstrip("/")
        out.append(
            TransformStamped(
                topic=topic,
                log_time_ns=log_time_ns,
                header_stamp_ns=stamp_ns(tr.header.stamp),
                frame_id=parent,
                parent=parent,
                child=str(tr.child_frame_id).lstrip("/"),
                translation=_vec(tr.transform.translation),
                quaternion_xyzw=np.array([float(q.x), float(q.y), float(q.z), float(q.w)], dtype=np.float64),
                static=static,
            )
        )
    return out


def to_records(msg: Any, msgtype: str, *, topic: str, log_time_ns: int) -> list[Record]:
    """Decode one message of a supported type (see :data:`SUPPORTED_TYPES`) into records.

    Raises :class:`LogReadError` naming the topic for an unsupported type or malformed content.
    """
    try:
        if msgtype in WRENCH_TYPES:  # the most frequent first
            return [decode_wrench(msg, msgtype, topic=topic, log_time_ns=log_time_ns)]
        if msgtype == IMAGE:
            return [decode_depth(msg, topic=topic, log_time_ns=log_time_ns)]
        if msgtype == COMPRESSED_IMAGE:
            return [decode_compressed_depth(msg, topic=topic, log_time_ns=log_time_ns)]
        if msgtype == CAMERA_INFO:
            return [decode_camera_info(msg, topic=topic, log_time_ns=log_time_ns)]
        if msgtype in TF_TYPES:
            return list(decode_tf(msg, topic=topic, log_time_ns=log_time_ns))
        if msgtype == POINT_CLOUD2:
            return [decode_point_cloud(msg, topic=topic, log_time_ns=log_time_ns)]
    except (AttributeError, ValueError, TypeError) as exc:
        raise LogReadError(f"topic {topic}: malformed {msgtype} message: {exc}") from exc
    raise LogReadError(
        f"topic {topic}: message type {msgtype} is not one replay decodes "
        f"(supported: {', '.join(sorted(SUPPORTED_TYPES))})"
    )
