"""The encodings real robots record, each in a log written here and read back through ``open_log``:

- 16-bit depth as a plain PNG on image_transport's ``…/compressed`` topic (no compressedDepth header): found by
  discovery, decoded losslessly, equal to the raw image of the same frame;
- compressedDepth 16UC1 with meaningless quantisation floats in its header (they only serve 32FC1);
- ``is_bigendian = 1`` images: byte-swapped to the same values;
- TF frame ids with a leading slash;
- TF split over connections of both TF types (``tf/tfMessage`` and ``tf2_msgs/TFMessage``) on one topic.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from calibration.tf import TFBuffer
from replay.errors import LogReadError
from replay.sinks.rosmsg import header_dict, serialize, typestore
from replay.sources import open_log
from replay.sources.summary import inspect_log
from replay.topics import select_topics

T0 = 1_700_000_000_000_000_000
DT = 33_333_333
RAW = "/camera/depth/image_rect_raw"
INFO = "/camera/depth/camera_info"
IDENT = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
Msg = tuple[str, str, int, dict[str, Any]]


def depth_mm(i: int, h: int = 12, w: int = 16) -> np.ndarray:
    mm = np.random.default_rng(i).integers(200, 65535, size=(h, w)).astype(np.uint16)  # the full 16-bit range
    mm[0, 0] = 0
    return mm


def info(t: int, frame: str = "camera_depth_optical_frame") -> Msg:
    K = [20.0, 0.0, 7.5, 0.0, 20.0, 5.5, 0.0, 0.0, 1.0]
    return (INFO, "sensor_msgs/msg/CameraInfo", t + 1, {
        "header": header_dict(t, frame), "height": 12, "width": 16, "distortion_model": "plumb_bob",
        "d": [0.0] * 5, "k": K, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [*K[:3], 0, *K[3:6], 0, *K[6:], 0],
        "binning_x": 0, "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}})


def raw_image(t: int, mm: np.ndarray, *, big: bool = False, enc: str = "16UC1", frame: str = "cam") -> Msg:
    if enc == "16UC1":
        data = mm.astype(">u2" if big else "<u2").tobytes()
    else:
        data = (mm.astype(np.float32) / 1000).astype(">f4" if big else "<f4").tobytes()
    bpp = 2 if enc == "16UC1" else 4
    return (RAW, "sensor_msgs/msg/Image", t, {
        "header": header_dict(t, frame), "height": mm.shape[0], "width": mm.shape[1], "encoding": enc,
        "is_bigendian": big, "step": bpp * mm.shape[1], "data": data})


def compressed(topic: str, t: int, fmt: str, data: bytes, frame: str = "cam") -> Msg:
    return (topic, "sensor_msgs/msg/CompressedImage", t, {"header": header_dict(t, frame), "format": fmt,
                                                          "data": data})


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def tf_msg(topic: str, t: int, parent: str, child: str, x: float, typ: str = "tf2_msgs/msg/TFMessage") -> Msg:
    return (topic, typ, t, {"transforms": [{
        "header": header_dict(t, parent), "child_frame_id": child,
        "transform": {"translation": {"x": x, "y": 0.0, "z": 0.0}, "rotation": IDENT}}]})


def write_mcap(path: Path, msgs: list[Msg]) -> Path:
    """A ROS 2 MCAP (mcap-ros2-support's writer)."""
    from mcap_ros2.writer import Writer

    ts = typestore(2)
    with path.open("wb") as f:
        w = Writer(f)
        sids = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0]) for t in sorted({m[1] for m in msgs})}
        for topic, typ, t_ns, data in sorted(msgs, key=lambda m: m[2]):
            w.write_message(topic, sids[typ], data, log_time=t_ns, publish_time=t_ns)
        w.finish()
    return path


def write_bag(path: Path, msgs: list[Msg]) -> Path:
    """A ROS 1 bag (rosbags); ``tf/msg/tfMessage`` registered with tf2_msgs' definition, as ROS 1 has it."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import get_types_from_msg

    ts = typestore(1)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf/msg/tfMessage"))
    conns: dict[tuple[str, str], Any] = {}
    with Writer(path) as w:
        for topic, typ, t_ns, data in sorted(msgs, key=lambda m: m[2]):
            if (topic, typ) not in conns:
                conns[(topic, typ)] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[(topic, typ)], t_ns, serialize(ts, typ, data, ros_version=1))
    return path


def depth_records(path: Path, topic: str | None = None) -> list[Any]:
    with open_log(path) as log:
        sel = select_topics(log, warn=False)
        return list(log.messages([topic or sel.depth]))


# ------------------------------------------------------------------------------------- PNG on …/compressed
@pytest.mark.parametrize("fmt", ["16UC1; png compressed", "mono16; png compressed mono16", "png"])
def test_png_depth_on_a_compressed_topic_is_found_and_equals_the_raw_image(tmp_path: Path, fmt: str) -> None:
    frames = [(T0 + i * DT, depth_mm(i)) for i in range(3)]
    colour = np.zeros((12, 16, 3), np.uint8)
    ok, jpg = cv2.imencode(".jpg", colour)
    assert ok
    comp = [compressed(RAW + "/compressed", t, fmt, png(mm), "camera_depth_optical_frame") for t, mm in frames]
    comp += [compressed("/camera/color/image_raw/compressed", t + 5, "bgr8; jpeg compressed bgr8", jpg.tobytes())
             for t, _ in frames]
    comp += [info(t) for t, _ in frames]
    raw = [raw_image(t, mm, frame="camera_depth_optical_frame") for t, mm in frames] + [info(t) for t, _ in frames]
    a = write_mcap(tmp_path / "compressed.mcap", comp)
    b = write_bag(tmp_path / "raw.bag", raw)

    with open_log(a) as log:
        sel = select_topics(log, warn=False)
    assert sel.depth == RAW + "/compressed"
    assert sel.reasons["depth"] == "the only compressed (PNG) depth image topic"
    assert sel.camera_info == INFO
    report = inspect_log(a)
    assert report.error is None
    assert {t.name: t.role for t in report.topics}[RAW + "/compressed"] == "depth"

    got, want = depth_records(a), depth_records(b)
    assert len(got) == len(want) == 3
    for g, w, (t, mm) in zip(got, want, frames, strict=True):
        assert g.pixels.dtype == np.uint16
        np.testing.assert_array_equal(g.pixels, mm)  # lossless
        np.testing.assert_array_equal(g.pixels, w.pixels)
        assert (g.header_stamp_ns, g.frame_id, g.encoding, g.depth_scale_m) == (
            w.header_stamp_ns, w.frame_id, w.encoding, w.depth_scale_m) == (t, "camera_depth_optical_frame",
                                                                            "16UC1", 0.001)


def test_a_compressed_topic_beside_its_raw_image_or_in_colour_is_not_depth(tmp_path: Path) -> None:
    mm = depth_mm(0)
    both = write_mcap(tmp_path / "both.mcap", [raw_image(T0, mm), compressed(RAW + "/compressed", T0, "16UC1; png "
                                                                              "compressed", png(mm)), info(T0)])
    with open_log(both) as log:
        assert select_topics(log, warn=False).depth == RAW
    colour = write_mcap(tmp_path / "colour.mcap", [compressed("/camera/color/image_raw/compressed", T0, "bgr8; jpeg "
                                                              "compressed bgr8", b"\xff\xd8"), info(T0)])
    assert "no depth topic" in str(inspect_log(colour).error)


@pytest.mark.parametrize(
    ("fmt", "img", "why"),
    [
        ("bgr8; jpeg compressed bgr8", np.zeros((4, 4, 3), np.uint8), "not a compressedDepth or 16-bit PNG depth"),
        ("rgb8; png compressed rgb8", np.zeros((4, 4, 3), np.uint8), "holds a rgb8 image, not 16-bit depth"),
        ("png", np.zeros((4, 4), np.uint8), r"decodes to a uint8 image of shape \(4, 4\), not a 16-bit depth"),
    ],
)
def test_compressed_images_that_are_not_depth_are_refused_with_the_reason(
    tmp_path: Path, fmt: str, img: np.ndarray, why: str
) -> None:
    topic = RAW + "/compressed"
    path = write_mcap(tmp_path / "x.mcap", [compressed(topic, T0, fmt, png(img)), info(T0)])
    with pytest.raises(LogReadError, match=why) as err:
        depth_records(path, topic)
    assert str(err.value).startswith(f"{path}: topic {topic}: ")


# ------------------------------------------------------------------- compressedDepth with garbage floats
def test_compressed_depth_16uc1_ignores_garbage_quantisation_floats(tmp_path: Path) -> None:
    frames = [(T0 + i * DT, depth_mm(i)) for i in range(3)]
    garbage = [struct.pack("<iff", -7, float("nan"), float("inf")), struct.pack("<iff", 123456, -1e38, 3.5),
               b"\xff" * 12]
    topic = RAW + "/compressedDepth"
    msgs = [compressed(topic, t, "16UC1; compressedDepth png", head + png(mm)) for (t, mm), head in
            zip(frames, garbage, strict=True)]
    path = write_mcap(tmp_path / "cd.mcap", [*msgs, *(info(t) for t, _ in frames)])
    got = depth_records(path)
    assert [r.topic for r in got] == [topic] * 3
    for rec, (_t, mm) in zip(got, frames, strict=True):
        np.testing.assert_array_equal(rec.pixels, mm)
        assert np.isfinite(rec.depth_m).all()


# --------------------------------------------------------------------------------------- is_bigendian = 1
@pytest.mark.parametrize("enc", ["16UC1", "32FC1"])
@pytest.mark.parametrize("writer", [write_mcap, write_bag])
def test_big_endian_images_are_byte_swapped(tmp_path: Path, enc: str, writer: Any) -> None:
    frames = [(T0 + i * DT, depth_mm(i)) for i in range(2)]
    ext = ".mcap" if writer is write_mcap else ".bag"
    big = writer(tmp_path / f"big{ext}", [raw_image(t, mm, big=True, enc=enc) for t, mm in frames])
    little = writer(tmp_path / f"little{ext}", [raw_image(t, mm, enc=enc) for t, mm in frames])
    for b, lt, (_t, mm) in zip(depth_records(big), depth_records(little), frames, strict=True):
        assert b.pixels.dtype.isnative
        np.testing.assert_array_equal(b.pixels, lt.pixels)
        np.testing.assert_allclose(b.depth_m, mm / 1000.0, rtol=1e-6)  # float32 metres of the millimetres


# ------------------------------------------------------------------------------------------------------ TF
def test_tf_frame_ids_with_a_leading_slash(tmp_path: Path) -> None:
    """ROS 1 drivers (tf, not tf2) often wrote ``/base``: the records carry the names without it, and a TF
    lookup from the depth image's slashed frame id succeeds."""
    msgs = [tf_msg("/tf_static", T0, "/world", "/base", 0.5)]
    msgs += [tf_msg("/tf", T0 + i * DT, "/base", "/camera_depth_optical_frame", 0.1 * i) for i in range(4)]
    msgs += [raw_image(T0 + i * DT, depth_mm(i), frame="/camera_depth_optical_frame") for i in range(4)]
    path = write_bag(tmp_path / "slash.bag", msgs)
    with open_log(path) as log:
        sel = select_topics(log, warn=False)
        assert sel.tf == ("/tf_static", "/tf")
        tfs = list(log.messages(sel.tf))
        depth = list(log.messages([sel.depth]))
    assert {(r.parent, r.child) for r in tfs} == {("world", "base"), ("base", "camera_depth_optical_frame")}
    buf = TFBuffer()
    for r in tfs:
        buf.add(r)
    stamp = (T0 + DT) + DT // 2
    T = buf.lookup("/world", depth[1].frame_id, stamp).matrix
    np.testing.assert_allclose(T[:3, 3], [0.5 + 0.15, 0.0, 0.0], atol=1e-9)


def test_tf_over_connections_of_both_types_on_one_topic(tmp_path: Path) -> None:
    """A ROS 1 bag whose /tf was recorded from a tf (``tf/tfMessage``) and a tf2 (``tf2_msgs/TFMessage``)
    publisher: one topic, two connections; every transform of both comes out, in log-time order."""
    msgs = [tf_msg("/tf", T0 + i * DT, "base", f"link{i % 2}", 0.1 * i,
                   "tf/msg/tfMessage" if i % 2 else "tf2_msgs/msg/TFMessage") for i in range(8)]
    msgs += [raw_image(T0, depth_mm(0))]
    path = write_bag(tmp_path / "mixed.bag", msgs)
    with open_log(path) as log:
        assert [t.name for t in log.topics if t.name == "/tf"] == ["/tf"]
        assert log.topic("/tf").count == 8
        sel = select_topics(log, warn=False)
        assert sel.tf == ("/tf",)
        recs = list(log.messages(["/tf"]))
    assert [r.header_stamp_ns for r in recs] == [T0 + i * DT for i in range(8)]
    assert [r.child for r in recs] == [f"link{i % 2}" for i in range(8)]
    np.testing.assert_allclose([r.translation[0] for r in recs], [0.1 * i for i in range(8)])
    report = inspect_log(path)
    assert {t.name: t.count for t in report.topics}["/tf"] == 8
    assert not [w for w in report.warnings if "index says" in w]  # the counts of both connections agree
