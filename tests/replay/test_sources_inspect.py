"""``virdo-est inspect``: per-topic type, count, rate and time range, and the selection with reasons."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from replay.cli import main
from replay.sources.summary import inspect_log
from tests.replay.conftest import DEPTH_TOPIC, INFO_TOPIC, WRENCH_TOPIC

MakeSession = Callable[..., Any]


@pytest.mark.parametrize("kind", ["mcap_ros2", "ros1", "ros2_sqlite3"])
def test_inspect_json(make_session: MakeSession, kind: str) -> None:
    s = make_session(kind, n_frames=7)
    result = CliRunner().invoke(main, ["inspect", str(s.path), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert {"format", "start_ns", "end_ns", "topics", "selected"} <= set(report)
    assert report["format"] == {"mcap_ros2": "mcap", "ros1": "ros1", "ros2_sqlite3": "ros2"}[kind]
    assert report["start_ns"] == min(s.wrench_log_ns[0], s.depth_log_ns[0])
    assert report["end_ns"] == max(s.wrench_log_ns[-1], s.depth_log_ns[-1] + 4)
    counts = {t["name"]: t["count"] for t in report["topics"]}
    assert counts == s.counts
    types = {t["name"]: t["type"] for t in report["topics"]}
    assert types == s.topics
    assert report["selected"] == {
        "depth": DEPTH_TOPIC,
        "camera_info": INFO_TOPIC,
        "wrench": WRENCH_TOPIC,
        "tf": ["/tf_static", "/tf"],
    }
    rates = {t["name"]: t["rate_hz"] for t in report["topics"]}
    assert rates[DEPTH_TOPIC] == pytest.approx(1e9 / 33_333_333, rel=1e-6)
    assert rates[WRENCH_TOPIC] == pytest.approx(1e9 / 3_333_333, rel=1e-6)
    assert rates["/tf_static"] is None
    depth = next(t for t in report["topics"] if t["name"] == DEPTH_TOPIC)
    assert (depth["start_ns"], depth["end_ns"]) == (s.depth_log_ns[0], s.depth_log_ns[-1])
    assert depth["role"] == "depth"


def test_inspect_text_and_overrides(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("ros1", with_color=True)
    result = CliRunner().invoke(main, ["inspect", str(s.path)])
    assert result.exit_code == 0, result.output
    assert "replay would use:" in result.output
    assert "only Image topic named *depth*" in result.output
    cfg = tmp_path / "t.toml"
    cfg.write_text('[topics]\ndepth = "/camera/color/image_raw"\n')
    report = inspect_log(s.path)
    assert report.selected["depth"] == DEPTH_TOPIC
    result = CliRunner().invoke(main, ["inspect", str(s.path), "--json", "--topics-config", str(cfg)])
    assert json.loads(result.output)["selected"]["depth"] == "/camera/color/image_raw"
    result = CliRunner().invoke(main, ["inspect", str(s.path), "--json", "--wrench-topic", "/tf"])
    assert result.exit_code == 1
    assert result.output.startswith("error: ")
    assert "wrench topic /tf has type" in result.output
    assert result.output.count("\n") == 1


def test_inspect_a_log_without_depth_reports_why(make_session: MakeSession) -> None:
    s = make_session("mcap_ros2", with_depth=False)
    report = inspect_log(s.path)
    assert report.error is not None
    assert "no depth topic" in report.error
    assert report.selected["depth"] is None
    assert "nothing: no depth topic" in report.text()


def test_inspect_bad_file_is_one_line_exit_1(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    result = CliRunner().invoke(main, ["inspect", str(bad)])
    assert result.exit_code == 1
    assert result.output.startswith(f"error: {bad}: ")
    assert result.output.count("\n") == 1


def test_inspect_fixtures(shared_fixtures: Path) -> None:
    empty = inspect_log(shared_fixtures / "rosbag_js/no-messages.bag")
    assert empty.message_count == 0
    assert empty.start_ns is None
    tf = inspect_log(shared_fixtures / "evo_gpl3/tf_example.bag")
    assert {t.name: t.count for t in tf.topics} == {"/tf": 517, "/tf_static": 1}
    assert tf.selected["depth"] is None
    qos = inspect_log(shared_fixtures / "rosbag2/talker_mcap")
    assert qos.message_count == 20
    assert "QoS" in qos.note
