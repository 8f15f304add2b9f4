"""Every external fixture (written by ROS tooling, not by us) reads with the right counts or fails cleanly.

Expected counts come from ``shared/fixtures/README.md`` (the files' own provenance), not from our readers.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from replay.errors import LogReadError, ReplayError
from replay.records import TransformStamped
from replay.sources import open_log
from replay.sources.decode import SUPPORTED_TYPES

# path -> per-topic message counts (all must decode), from the fixture README
READS: dict[str, dict[str, int]] = {
    "rosbag2/talker_mcap": {"/topic": 10, "/rosout": 10},
    "rosbag2/talker_mcap/talker.mcap": {"/topic": 10, "/rosout": 10},
    "rosbag2/cdr_test_mcap": {"/test_topic": 3, "/array_topic": 4},
    "rosbag2/cdr_test_mcap/cdr_test_0.mcap": {"/test_topic": 3, "/array_topic": 4},
    "rosbag2/cdr_test_sqlite3": {"/test_topic": 3, "/array_topic": 4},
    "rosbag2/cdr_test_sqlite3/cdr_test_0.db3": {"/test_topic": 3, "/array_topic": 4},
    "rosbag2/only_topics.mcap": {"/rosout": 0, "/events/write_split": 0},
    "rosbag2/wbag_split_mcap": {},
    "rosbag_js/example.bag": {"/tf": 2688, "/tf_static": 1},
    "rosbag_js/example-lz4.bag": {"/tf": 2688, "/tf_static": 1},
    "rosbag_js/example-bz2.bag": {"/tf": 2688, "/tf_static": 1},
    "rosbag_js/example-unsorted-chunks.bag": {"foo": 3},
    "rosbag_js/no-messages.bag": {},
    "evo_gpl3/nav2_turtlebot.mcap": {"/tf": 5422, "/tf_static": 1},
    "evo_gpl3/tf_example.bag": {"/tf": 517, "/tf_static": 1},
}
TOTALS = {
    "rosbag2/talker_mcap": 20,
    "rosbag2/talker_mcap/talker.mcap": 20,
    "rosbag2/cdr_test_mcap": 7,
    "rosbag2/cdr_test_mcap/cdr_test_0.mcap": 7,
    "rosbag2/cdr_test_sqlite3": 7,
    "rosbag2/cdr_test_sqlite3/cdr_test_0.db3": 7,
    "rosbag2/only_topics.mcap": 7,
    "rosbag2/wbag_split_mcap": 6074,
    "rosbag_js/example.bag": 8647,
    "rosbag_js/example-lz4.bag": 8647,
    "rosbag_js/example-bz2.bag": 8647,
    "rosbag_js/example-unsorted-chunks.bag": 3,
    "rosbag_js/no-messages.bag": 0,
    "evo_gpl3/nav2_turtlebot.mcap": 8197,
    "evo_gpl3/tf_example.bag": 518,
}
# path -> (regex the one-line error must match, topics that still read)
FAILS: dict[str, tuple[str, dict[str, int]]] = {
    "rosbag2/talker_sqlite3": (r"topic /rosout: cannot decode rcl_interfaces/msg/Log.*CDR message size", {}),
    "rosbag2/talker_sqlite3/talker.db3": (r"topic /rosout: cannot decode rcl_interfaces/msg/Log.*CDR", {}),
    "rosbag2/topics_and_services.mcap": (
        r"topic /add_two_ints/_service_event: cannot parse schema 'example_interfaces/srv/AddTwoInts_Event'",
        {"/parameter_events": 7},
    ),
}


def digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")) if path.is_dir() else [path]:
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def decode_all(path: Path) -> dict[str, int]:
    """Per-topic counts of messages that were read and decoded."""
    counts: dict[str, int] = {}
    with open_log(path) as log:
        for t in log.topics:
            counts.setdefault(t.name, 0)
        for raw in log.raw_messages():
            log.decode(raw)
            counts[raw.topic] = counts.get(raw.topic, 0) + 1
    return counts


def test_every_fixture_is_listed(shared_fixtures: Path) -> None:
    found = {
        str(p.relative_to(shared_fixtures)) for p in shared_fixtures.rglob("*") if p.suffix in (".mcap", ".db3", ".bag")
    }
    found |= {str(p.parent.relative_to(shared_fixtures)) for p in shared_fixtures.rglob("metadata.yaml")}
    split = {f"rosbag2/wbag_split_mcap/wbag_{i}.mcap" for i in range(5)}
    assert found - split == set(READS) | set(FAILS)


@pytest.mark.parametrize("name", sorted(READS))
def test_fixture_reads_with_the_right_counts(shared_fixtures: Path, name: str) -> None:
    path = shared_fixtures / name
    before = digest(path)
    counts = decode_all(path)
    assert sum(counts.values()) == TOTALS[name]
    for topic, n in READS[name].items():
        assert counts[topic] == n, topic
    with open_log(path) as log:
        # the index's counts agree with what iteration yields (rosbags can silently yield nothing)
        assert {t.name: t.count for t in log.topics} == counts
        tf_topics = [t.name for t in log.topics if t.type in SUPPORTED_TYPES and "tf" in t.name]
        if tf_topics:
            recs = list(log.messages(tf_topics))
            assert recs
            assert all(isinstance(r, TransformStamped) for r in recs)
            assert {r.static for r in recs} <= {True, False}
            assert all(r.static == r.topic.endswith("tf_static") for r in recs)
    assert digest(path) == before


def test_split_bag_parts_add_up(shared_fixtures: Path) -> None:
    parts = [decode_all(shared_fixtures / f"rosbag2/wbag_split_mcap/wbag_{i}.mcap") for i in range(5)]
    assert sum(sum(p.values()) for p in parts) == TOTALS["rosbag2/wbag_split_mcap"]


def test_unsorted_chunks_come_in_time_order(shared_fixtures: Path) -> None:
    with open_log(shared_fixtures / "rosbag_js/example-unsorted-chunks.bag") as log:
        times = [r.log_time_ns for r in log.raw_messages()]
    assert times == sorted(times)
    assert len(times) == 3


@pytest.mark.parametrize("name", sorted(FAILS))
def test_fixture_fails_with_one_line_error(shared_fixtures: Path, name: str) -> None:
    path = shared_fixtures / name
    pattern, readable = FAILS[name]
    before = digest(path)
    with pytest.raises(LogReadError, match=pattern) as info:
        decode_all(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    with open_log(path) as log:
        for topic, n in readable.items():
            assert sum(1 for r in log.raw_messages([topic]) if log.decode(r) is not None) == n
    assert digest(path) == before


def test_replay_error_on_fixture_without_depth(shared_fixtures: Path) -> None:
    from replay.topics import select_topics

    with (
        open_log(shared_fixtures / "rosbag_js/example.bag") as log,
        pytest.raises(ReplayError, match="no depth topic"),
    ):
        select_topics(log)
