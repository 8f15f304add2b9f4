"""Topic discovery by message type, overrides by option and by config file."""

from __future__ import annotations

from pathlib import Path

import pytest

from replay.errors import TopicError
from replay.sources.base import TopicInfo
from replay.topics import TopicOverrides, discover

IMG = "sensor_msgs/msg/Image"
INFO = "sensor_msgs/msg/CameraInfo"
WS = "geometry_msgs/msg/WrenchStamped"
W = "geometry_msgs/msg/Wrench"
TF = "tf2_msgs/msg/TFMessage"


def topics(*pairs: tuple[str, str]) -> list[TopicInfo]:
    return [TopicInfo(n, t, 10) for n, t in pairs]


REALSENSE = topics(
    ("/camera/color/image_raw", IMG),
    ("/camera/color/camera_info", INFO),
    ("/camera/depth/image_rect_raw", IMG),
    ("/camera/depth/camera_info", INFO),
    ("/ft/wrench", WS),
    ("/ft/raw", W),
    ("/tf", TF),
    ("/tf_static", TF),
    ("/virdo_est/wrench", WS),
)


def test_discovery_on_a_realsense_like_log() -> None:
    sel = discover(REALSENSE)
    assert sel.depth == "/camera/depth/image_rect_raw"
    assert sel.camera_info == "/camera/depth/camera_info"  # same namespace as the depth topic
    assert sel.wrench == "/ft/wrench"  # stamped preferred; /virdo_est/* never discovered
    assert sel.tf == ("/tf_static", "/tf")
    assert set(sel.reasons) == {"depth", "camera_info", "wrench", "tf"}
    assert sel.as_dict()["tf"] == ["/tf_static", "/tf"]
    assert sel.topics()[0] == "/camera/depth/image_rect_raw"


def test_several_candidates_name_them_and_the_override() -> None:
    two_depth = [
        *REALSENSE,
        TopicInfo("/camera/aligned_depth_to_color/image_raw", IMG, 10),
        TopicInfo("/camera/aligned_depth_to_color/camera_info", INFO, 10),
    ]
    with pytest.raises(TopicError, match=r"several depth topics \(.*aligned_depth.*image_rect_raw.*--depth-topic"):
        discover(two_depth, where="run.mcap")
    two_wrench = [*REALSENSE, TopicInfo("/ft/wrench_filtered", WS, 10)]
    with pytest.raises(TopicError, match=r"run\.mcap: several wrench topics .*--wrench-topic"):
        discover(two_wrench, where="run.mcap")
    sel = discover(two_depth, TopicOverrides(depth="/camera/aligned_depth_to_color/image_raw"))
    assert sel.depth == "/camera/aligned_depth_to_color/image_raw"
    assert sel.reasons["depth"] == "given by override"
    assert sel.camera_info == "/camera/aligned_depth_to_color/camera_info"


def test_overrides_are_checked() -> None:
    with pytest.raises(TopicError, match=r"depth topic '/nope' \(given by override\) is not in the log"):
        discover(REALSENSE, TopicOverrides(depth="/nope"))
    with pytest.raises(TopicError, match=r"wrench topic /tf has type tf2_msgs/msg/TFMessage, expected"):
        discover(REALSENSE, TopicOverrides(wrench="/tf"))
    sel = discover(REALSENSE, TopicOverrides(wrench="/ft/raw", tf=("/tf",)))
    assert sel.wrench == "/ft/raw"
    assert sel.tf == ("/tf",)


def test_missing_roles() -> None:
    with pytest.raises(TopicError, match="no depth topic"):
        discover(topics(("/ft/wrench", WS)))
    sel = discover(topics(("/d", IMG)), warn=False)
    assert sel.camera_info is None
    assert sel.wrench is None
    assert sel.tf == ()
    assert len(sel.warnings) == 2
    with pytest.warns(UserWarning, match="no wrench topic"):
        discover(topics(("/d", IMG), ("/i", INFO)))


def test_config_file(tmp_path: Path) -> None:
    cfg = tmp_path / "replay.toml"
    cfg.write_text('[topics]\ndepth = "/camera/depth/image_rect_raw"\ntf = "/tf"\nwrench = "/ft/raw"\n')
    ov = TopicOverrides.from_toml(cfg)
    assert ov == TopicOverrides(depth="/camera/depth/image_rect_raw", tf=("/tf",), wrench="/ft/raw")
    merged = ov.merged(TopicOverrides(wrench="/ft/wrench"))  # options beat the file
    assert merged.wrench == "/ft/wrench"
    assert merged.depth == "/camera/depth/image_rect_raw"
    assert discover(REALSENSE, merged).tf == ("/tf",)
    assert TopicOverrides.from_toml(_write(tmp_path, "other.toml", "[model]\nx = 1\n")) == TopicOverrides()
    with pytest.raises(TopicError, match=r"bad\.toml: \[topics\] has unknown key 'dept'"):
        TopicOverrides.from_toml(_write(tmp_path, "bad.toml", '[topics]\ndept = "/d"\n'))
    with pytest.raises(TopicError, match=r"\[topics\] wrench must be a topic name"):
        TopicOverrides.from_toml(_write(tmp_path, "bad2.toml", "[topics]\nwrench = 3\n"))
    with pytest.raises(TopicError, match=r"\[topics\] tf must be a topic name or a list"):
        TopicOverrides.from_toml(_write(tmp_path, "bad3.toml", "[topics]\ntf = [1]\n"))
    with pytest.raises(TopicError, match="not valid TOML"):
        TopicOverrides.from_toml(_write(tmp_path, "bad4.toml", "[topics\n"))
    with pytest.raises(TopicError, match="no such config file"):
        TopicOverrides.from_toml(tmp_path / "absent.toml")


def _write(d: Path, name: str, text: str) -> Path:
    p = d / name
    p.write_text(text)
    return p


CI = "sensor_msgs/msg/CompressedImage"


def test_compressed_depth_topics() -> None:
    """image_transport's ``…/compressedDepth`` is a depth topic unless its raw image was recorded beside it;
    colour ``…/compressed`` images never are; the CameraInfo is found in the raw image's namespace."""
    only_compressed = topics(
        ("/camera/color/image_raw/compressed", CI),
        ("/camera/color/camera_info", INFO),
        ("/camera/depth/image_rect_raw/compressedDepth", CI),
        ("/camera/depth/camera_info", INFO),
        ("/ft/wrench", WS),
    )
    sel = discover(only_compressed)
    assert sel.depth == "/camera/depth/image_rect_raw/compressedDepth"
    assert sel.reasons["depth"] == "the only compressedDepth image topic"
    assert sel.camera_info == "/camera/depth/camera_info"
    both = [*REALSENSE, *topics(("/camera/depth/image_rect_raw/compressedDepth", CI))]
    assert discover(both).depth == "/camera/depth/image_rect_raw"  # the raw image: nothing to decompress
    with pytest.raises(TopicError, match="no depth topic"):
        discover(topics(("/camera/color/image_raw/compressed", CI), ("/ft/wrench", WS)))
