"""Decoding of message objects into records, for layouts the writers in conftest do not produce."""

from __future__ import annotations

from types import SimpleNamespace as Ns

import numpy as np
import pytest

from replay.errors import LogReadError
from replay.sources.decode import (
    decode_camera_info,
    decode_compressed_depth,
    decode_depth,
    decode_point_cloud,
    normalize_type,
    to_records,
)

HDR = Ns(stamp=Ns(sec=12, nanosec=345), frame_id="cam")


def image(pixels: np.ndarray, encoding: str, *, big: bool = False, pad: int = 0) -> Ns:
    h, w = pixels.shape
    dt = pixels.dtype.newbyteorder(">" if big else "<")
    rows = [pixels[r].astype(dt).tobytes() + b"\xee" * pad for r in range(h)]
    return Ns(
        header=HDR,
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(big),
        step=w * pixels.dtype.itemsize + pad,
        data=b"".join(rows),
    )


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 3])
def test_depth_16uc1_any_endianness_and_step(big: bool, pad: int) -> None:
    mm = np.arange(12, dtype=np.uint16).reshape(3, 4) * 100 + 1
    rec = decode_depth(image(mm, "16UC1", big=big, pad=pad), topic="/d", log_time_ns=7)
    np.testing.assert_allclose(rec.depth_m, mm / 1000.0, rtol=1e-6)
    # the recorded pixels, native byte order, read-only, with their scale
    assert rec.pixels.dtype == np.dtype("=u2")
    np.testing.assert_array_equal(rec.pixels, mm)
    assert rec.depth_scale_m == 0.001
    assert not rec.pixels.flags.writeable
    assert rec.depth_m is rec.depth_m  # converted once
    assert rec.header_stamp_ns == 12 * 10**9 + 345
    assert rec.log_time_ns == 7
    assert rec.depth_m.dtype == np.float32


def test_depth_32fc1_and_mono16() -> None:
    m = np.array([[0.5, np.nan], [0.0, 2.25]], dtype=np.float32)
    rec = decode_depth(image(m, "32FC1", pad=4), topic="/d", log_time_ns=0)
    np.testing.assert_array_equal(rec.depth_m, m)  # NaN and 0 stay as recorded: both invalid
    assert rec.depth_scale_m == 1.0
    assert rec.pixels.dtype == np.float32
    rec16 = decode_depth(image(np.array([[1000]], np.uint16), "mono16"), topic="/d", log_time_ns=0)
    assert rec16.depth_m[0, 0] == pytest.approx(1.0)


def test_depth_rejects_colour_and_short_data() -> None:
    with pytest.raises(LogReadError, match=r"topic /c: image encoding 'bgr8' is not a depth encoding"):
        decode_depth(image(np.zeros((2, 2), np.uint8), "bgr8"), topic="/c", log_time_ns=0)
    msg = image(np.zeros((4, 4), np.uint16), "16UC1")
    msg.data = msg.data[:-1]
    with pytest.raises(LogReadError, match="too short"):
        decode_depth(msg, topic="/d", log_time_ns=0)


def cloud_msg(points: np.ndarray, *, height: int, big: bool = False, row_pad: int = 0, f64: bool = False) -> Ns:
    n = points.shape[0]
    width = n // height
    fmt = (">" if big else "<") + ("f8" if f64 else "f4")
    size = 8 if f64 else 4
    # fields y, intensity, x, z with 2 bytes of padding at the end of each point
    names, offsets = ["y", "intensity", "x", "z"], [0, size, 2 * size, 3 * size]
    point_step = 4 * size + 2
    dt = np.dtype({"names": names, "formats": [fmt] * 4, "offsets": offsets, "itemsize": point_step})
    rec = np.zeros(n, dtype=dt)
    rec["x"], rec["y"], rec["z"], rec["intensity"] = points[:, 0], points[:, 1], points[:, 2], 9.0
    raw = rec.tobytes()
    row = width * point_step
    data = b"".join(raw[r * row : (r + 1) * row] + b"\x00" * row_pad for r in range(height))
    fields = [Ns(name=nm, offset=o, datatype=8 if f64 else 7, count=1) for nm, o in zip(names, offsets, strict=True)]
    return Ns(
        header=HDR,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=big,
        point_step=point_step,
        row_step=row + row_pad,
        data=data,
        is_dense=False,
    )


@pytest.mark.parametrize(
    ("height", "row_pad", "big", "f64"), [(1, 0, False, False), (3, 5, False, False), (2, 0, True, True)]
)
def test_point_cloud_layouts(height: int, row_pad: int, big: bool, f64: bool) -> None:
    pts = np.random.default_rng(3).normal(size=(6, 3)).astype(np.float32)
    pts[4] = np.nan  # organised clouds keep missing returns
    rec = decode_point_cloud(
        cloud_msg(pts, height=height, row_pad=row_pad, big=big, f64=f64), topic="/p", log_time_ns=0
    )
    assert (rec.height, rec.width) == (height, 6 // height)
    np.testing.assert_array_equal(rec.points, pts)


def test_point_cloud_errors() -> None:
    msg = cloud_msg(np.zeros((2, 3), np.float32), height=1)
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(LogReadError, match="no field 'z'"):
        decode_point_cloud(msg, topic="/p", log_time_ns=0)
    msg = cloud_msg(np.zeros((2, 3), np.float32), height=1)
    msg.data = msg.data[:5]
    with pytest.raises(LogReadError, match="does not fit"):
        decode_point_cloud(msg, topic="/p", log_time_ns=0)


def test_camera_info_ros1_and_ros2_names() -> None:
    k = list(range(9))
    common = {"header": HDR, "width": 4, "height": 3, "distortion_model": "plumb_bob"}
    ros1 = Ns(**common, D=[1.0, 2.0], K=k, R=list(range(9)), P=list(range(12)))
    ros2 = Ns(**common, d=np.array([1.0, 2.0]), k=np.array(k, float), r=np.arange(9.0), p=np.arange(12.0))
    a = decode_camera_info(ros1, topic="/i", log_time_ns=0)
    b = decode_camera_info(ros2, topic="/i", log_time_ns=0)
    for x in (a, b):
        np.testing.assert_array_equal(x.K, np.arange(9.0).reshape(3, 3))
        assert x.P.shape == (3, 4)
        np.testing.assert_array_equal(x.D, [1.0, 2.0])


def test_wrench_without_header_and_malformed() -> None:
    v = Ns(x=1.0, y=2.0, z=3.0)
    [rec] = to_records(Ns(force=v, torque=v), "geometry_msgs/msg/Wrench", topic="/w", log_time_ns=99)
    assert rec.header_stamp_ns == 99  # no header: the log time
    np.testing.assert_array_equal(rec.force, [1, 2, 3])
    with pytest.raises(LogReadError, match="topic /w: malformed geometry_msgs/msg/WrenchStamped"):
        to_records(Ns(force=v), "geometry_msgs/msg/WrenchStamped", topic="/w", log_time_ns=0)
    with pytest.raises(LogReadError, match="not one replay decodes"):
        to_records(Ns(), "std_msgs/msg/String", topic="/s", log_time_ns=0)


def test_tf_frames_lose_leading_slash_and_static_flag() -> None:
    tr = Ns(
        header=Ns(stamp=Ns(sec=1, nsec=5), frame_id="/world"),
        child_frame_id="/base",
        transform=Ns(translation=Ns(x=1.0, y=0.0, z=0.0), rotation=Ns(x=0.0, y=0.0, z=0.0, w=1.0)),
    )
    [rec] = to_records(Ns(transforms=[tr]), "tf/msg/tfMessage", topic="/tf_static", log_time_ns=0)
    assert (rec.parent, rec.child, rec.static) == ("world", "base", True)
    assert rec.header_stamp_ns == 1_000_000_005


def test_normalize_type() -> None:
    assert normalize_type("sensor_msgs/Image") == "sensor_msgs/msg/Image"
    assert normalize_type("sensor_msgs/msg/Image") == "sensor_msgs/msg/Image"


@pytest.mark.parametrize("ros_version", [1, 2])
def test_fast_wrench_decoder_agrees_with_rosbags(ros_version: int) -> None:
    from replay.sinks.rosmsg import build_message, typestore
    from replay.sources.decode import decode_wrench, fast_wrench_stamped

    ts = typestore(ros_version)
    typ = "geometry_msgs/msg/WrenchStamped"
    rng = np.random.default_rng(ros_version)
    for n in range(12):  # frame_id lengths 0..11 exercise every alignment
        f, t = rng.normal(size=3), rng.normal(size=3)
        data = {
            "header": {"stamp": {"sec": 1_700_000_000 + n, "nanosec": 999_999_999 - n}, "frame_id": "s" * n},
            "wrench": {
                "force": dict(zip("xyz", f.tolist(), strict=True)),
                "torque": dict(zip("xyz", t.tolist(), strict=True)),
            },
        }
        msg = build_message(ts, typ, data)
        raw = bytes(ts.serialize_cdr(msg, typ) if ros_version == 2 else ts.serialize_ros1(msg, typ))
        fast = fast_wrench_stamped(raw, ros2=ros_version == 2, topic="/w", log_time_ns=5)
        ref = decode_wrench(
            ts.deserialize_cdr(raw, typ) if ros_version == 2 else ts.deserialize_ros1(raw, typ),
            typ,
            topic="/w",
            log_time_ns=5,
        )
        assert fast is not None
        assert (fast.header_stamp_ns, fast.frame_id) == (ref.header_stamp_ns, ref.frame_id)
        np.testing.assert_array_equal(fast.force, ref.force)
        np.testing.assert_array_equal(fast.torque, ref.torque)
        # anything but the exact layout is left to the generic decoder
        assert fast_wrench_stamped(raw[:-1], ros2=ros_version == 2, topic="/w", log_time_ns=5) is None
        assert fast_wrench_stamped(raw + b"\0" * 8, ros2=ros_version == 2, topic="/w", log_time_ns=5) is None


def compressed_depth(png_input: np.ndarray, fmt: str, a: float = 0.0, b: float = 0.0) -> Ns:
    """A CompressedImage as compressed_depth_image_transport publishes it: int32 format, float32 A, B, then PNG."""
    import struct

    import cv2

    ok, png = cv2.imencode(".png", png_input)
    assert ok
    return Ns(header=HDR, format=fmt, data=struct.pack("<iff", 0, a, b) + png.tobytes())


@pytest.mark.parametrize("fmt", ["16UC1; compressedDepth png", "16UC1; compressedDepth"])
def test_compressed_depth_16uc1_is_lossless(fmt: str) -> None:
    rng = np.random.default_rng(0)
    mm = rng.integers(0, 4000, size=(48, 64)).astype(np.uint16)
    mm[:5] = 0  # no depth
    rec = to_records(compressed_depth(mm, fmt), "sensor_msgs/msg/CompressedImage", topic="/d/compressedDepth",
                     log_time_ns=3)[0]
    np.testing.assert_array_equal(rec.pixels, mm)
    assert rec.depth_scale_m == 0.001
    assert rec.encoding == "16UC1"
    assert not rec.pixels.flags.writeable
    assert (rec.frame_id, rec.header_stamp_ns, rec.log_time_ns) == ("cam", 12 * 10**9 + 345, 3)


def test_compressed_depth_32fc1_inverse_depth() -> None:
    """32FC1: the PNG holds q = A / depth + B (truncated), 0 = no depth; decoded depth = A / (q − B)."""
    depth = np.array([[0.35, 0.6], [1.5, np.nan]], dtype=np.float32)
    a = 100.0 * 101.0  # image_transport's defaults: quantisation 100, depth_max 10 m
    b = 1.0 - a / 10.0
    q = np.zeros(depth.shape, dtype=np.uint16)
    ok = np.isfinite(depth)
    q[ok] = (a / depth[ok] + b).astype(np.uint16)
    rec = decode_compressed_depth(compressed_depth(q, "32FC1; compressedDepth png", a, b), topic="/d",
                                  log_time_ns=0)
    assert rec.depth_scale_m == 1.0
    assert rec.pixels.dtype == np.float32
    assert np.isnan(rec.pixels[1, 1])
    # one quantisation step is depth² / A: 0.2 mm at 1.5 m
    np.testing.assert_allclose(rec.pixels[ok], depth[ok], atol=float(np.nanmax(depth) ** 2 / a) + 1e-6)


def test_compressed_depth_that_cannot_be_read_says_why() -> None:
    mm = np.ones((4, 4), dtype=np.uint16)
    with pytest.raises(LogReadError, match=r"topic /d: compressedDepth 'rvl' images are not supported"):
        decode_compressed_depth(compressed_depth(mm, "16UC1; compressedDepth rvl"), topic="/d", log_time_ns=0)
    with pytest.raises(LogReadError, match=r"topic /d: CompressedImage with format 'jpeg' is not a compressedDepth"):
        decode_compressed_depth(Ns(header=HDR, format="jpeg", data=b"\xff\xd8"), topic="/d", log_time_ns=0)
    bad = compressed_depth(mm, "16UC1; compressedDepth png")
    bad.data = bad.data[:20]  # a cut-off PNG
    with pytest.raises(LogReadError, match=r"topic /d: the compressedDepth PNG decodes to nothing"):
        decode_compressed_depth(bad, topic="/d", log_time_ns=0)
    rgb = np.zeros((4, 4, 3), dtype=np.uint8)
    with pytest.raises(LogReadError, match=r"decodes to a uint8 image of shape \(4, 4, 3\)"):
        decode_compressed_depth(compressed_depth(rgb, "16UC1; compressedDepth png"), topic="/d", log_time_ns=0)
