"""The annotated MCAP copies an indexed input's chunks as they are; other inputs message by message."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import IndexType

from replay.errors import LogReadError
from replay.sinks import McapAnnotator
from replay.sources import open_log
from tests.replay.conftest import DEPTH_TOPIC, rewrite_mcap
from tests.replay.test_sinks import PREFIX, MakeSession, annotate, check_estimates, raw_by_topic, synthetic_outputs


def chunk_bytes(path: Path) -> list[bytes]:
    """Each chunk record with the message-index records after it, raw, in file order."""
    data = path.read_bytes()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [
        data[c.chunk_start_offset : c.chunk_start_offset + c.chunk_length + c.message_index_length]
        for c in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ]


def test_indexed_input_chunks_are_copied_as_they_are(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    inp = tmp_path / "small_chunks.mcap"  # chunks of a few frames each, as in a long recording
    rewrite_mcap(s.path, inp, chunk_size=4096)
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.mcap"
    ann = annotate(inp, out, outputs, compression="lz4")
    src_chunks = chunk_bytes(inp)
    assert ann.chunks_copied == len(src_chunks) > 1
    out_chunks = chunk_bytes(out)
    assert [c for c in out_chunks if c in src_chunks] == src_chunks  # byte for byte, in the input's order
    assert len(out_chunks) > len(src_chunks)  # the estimates' own chunks
    # every reader path reads every message: streaming (chunk CRCs checked), seeking in file and in time order
    with out.open("rb") as f:
        streamed = [r for r in StreamReader(f, validate_crcs=True).records if type(r).__name__ == "Message"]
    with out.open("rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        in_time = [(ch.topic, m.log_time) for _s, ch, m in r.iter_messages()]
        in_file = [(ch.topic, m.log_time) for _s, ch, m in r.iter_messages(log_time_order=False)]
    assert summary is not None
    assert len(streamed) == len(in_time) == len(in_file)
    assert [t for _, t in in_time] == sorted(t for _, t in in_file)
    # the statistics count the copied and the new messages
    st = summary.statistics
    assert st is not None
    per_topic: dict[str, int] = {}
    for topic, _ in in_time:
        per_topic[topic] = per_topic.get(topic, 0) + 1
    assert st.message_count == len(in_time) == ann.copied + sum(v for t, v in per_topic.items() if t.startswith(PREFIX))
    assert {summary.channels[c].topic: n for c, n in st.channel_message_counts.items()} == per_topic
    assert (st.message_start_time, st.message_end_time) == (in_time[0][1], in_time[-1][1])
    assert st.chunk_count == len(out_chunks)
    assert st.channel_count == len(summary.channels)
    assert st.schema_count == len(summary.schemas)
    # the same messages as the input's, and the estimates decode with both backends
    assert {t: v for t, v in raw_by_topic(out).items() if not t.startswith(PREFIX)} == raw_by_topic(s.path)
    # each frame's estimates follow the input chunk that holds its depth image, not the end of the file
    with out.open("rb") as f:
        order = [(ch.topic, m.log_time) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    est_at = [i for i, (topic, _) in enumerate(order) if topic == f"{PREFIX}/state"]
    depth_at = [i for i, (topic, _) in enumerate(order) if topic == DEPTH_TOPIC]
    assert [order[i][1] for i in est_at] == [order[i][1] for i in depth_at] == [o.log_time_ns for o in outputs]
    assert all(e > d for e, d in zip(est_at, depth_at, strict=True))
    assert est_at[0] < depth_at[-1]
    for backend in ("rosbags", "mcap"):
        with open_log(out, backend=backend) as log:
            check_estimates(log, outputs)


@pytest.mark.parametrize(
    "writer_kw",
    [{"index_types": IndexType.NONE}, {"index_types": IndexType.CHUNK}, {"use_chunking": False}],
    ids=["no-indexes", "no-message-indexes", "unchunked"],
)
def test_other_inputs_are_copied_message_by_message(
    make_session: MakeSession, tmp_path: Path, writer_kw: dict[str, Any]
) -> None:
    s = make_session("mcap_ros2")
    inp = tmp_path / "rewritten.mcap"
    rewrite_mcap(s.path, inp, **writer_kw)
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.mcap"
    ann = annotate(inp, out, outputs)
    assert ann.chunks_copied == 0
    src = raw_by_topic(s.path)
    assert ann.copied == sum(len(v) for v in src.values())
    assert {t: v for t, v in raw_by_topic(out).items() if not t.startswith(PREFIX)} == src
    with open_log(out, backend="mcap") as log:
        check_estimates(log, outputs)


# MCAP files written by ROS tooling (rosbag2's C++ writer, nav2 via evo), with their message counts from the
# fixtures' README
ROS_MCAP_FIXTURES = {
    "rosbag2/talker_mcap/talker.mcap": 20,
    "rosbag2/cdr_test_mcap/cdr_test_0.mcap": 7,
    "rosbag2/only_topics.mcap": 7,
    "rosbag2/wbag_split_mcap/wbag_0.mcap": None,
    "evo_gpl3/nav2_turtlebot.mcap": 8197,
}


@pytest.mark.parametrize("name", sorted(ROS_MCAP_FIXTURES))
def test_logs_written_by_ros_tooling_are_copied_chunk_for_chunk(
    shared_fixtures: Path, tmp_path: Path, name: str
) -> None:
    src = shared_fixtures / name
    before = src.read_bytes()
    out = tmp_path / "annotated.mcap"
    with McapAnnotator(src, out) as ann:
        pass
    assert src.read_bytes() == before
    assert ann.chunks_copied == len(chunk_bytes(src)) >= 1
    assert chunk_bytes(out) == chunk_bytes(src)

    def dump(path: Path) -> tuple[Any, ...]:
        with path.open("rb") as f:
            r = make_reader(f, validate_crcs=True)
            msgs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data) for _s, ch, m in r.iter_messages()]
            meta = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
            return r.get_header().profile, msgs, meta

    profile, msgs, meta = dump(out)
    assert (profile, msgs, meta) == dump(src)
    if ROS_MCAP_FIXTURES[name] is not None:
        assert len(msgs) == ann.copied == ROS_MCAP_FIXTURES[name]
    with open_log(out, backend="rosbags") as log:  # an independent reader of the copy
        assert sum(1 for _ in log.raw_messages()) == len(msgs)


def test_a_chunk_index_that_points_at_no_chunk_is_a_clear_error(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    inp = tmp_path / "bad_index.mcap"
    rewrite_mcap(s.path, inp, chunk_size=4096)
    with inp.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    second = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    data = bytearray(inp.read_bytes())
    data[second.chunk_start_offset] = 0x05  # that chunk's opcode no longer says "chunk"
    inp.write_bytes(bytes(data))
    out = tmp_path / "annotated.mcap"
    with pytest.raises(LogReadError, match=rf"bad_index.mcap.*offset {second.chunk_start_offset}.*holds no chunk"):
        annotate(inp, out, synthetic_outputs(s))
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([inp.name, s.path.name])  # no partial output


@pytest.mark.parametrize("name", ["rosbag2/talker_mcap", "rosbag2/cdr_test_mcap"])
def test_a_rosbag2_folder_with_one_mcap_file_is_copied_chunk_for_chunk(
    shared_fixtures: Path, tmp_path: Path, name: str
) -> None:
    """Bags recorded by ``ros2 bag record`` (MCAP storage): the folder's file is copied as it is, with the QoS
    profiles that rosbag2 keeps in its channels' metadata."""
    folder = shared_fixtures / name
    [inner] = sorted(folder.glob("*.mcap"))
    out = tmp_path / "annotated.mcap"
    with McapAnnotator(folder, out) as ann:
        pass
    assert ann.output_format == "mcap-ros2"
    assert ann.chunks_copied == len(chunk_bytes(inner)) >= 1
    assert chunk_bytes(out) == chunk_bytes(inner)

    def channels(path: Path) -> dict[str, dict[str, str]]:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        return {c.topic: dict(c.metadata) for c in summary.channels.values() if not c.topic.startswith(PREFIX)}

    assert channels(out) == channels(inner)
    assert any("offered_qos_profiles" in meta for meta in channels(out).values())
    assert raw_by_topic(out) == raw_by_topic(folder)


def test_a_split_rosbag2_folder_is_copied_message_by_message(shared_fixtures: Path, tmp_path: Path) -> None:
    folder = shared_fixtures / "rosbag2/wbag_split_mcap"  # five files, each with its own channel ids
    out = tmp_path / "annotated.mcap"
    with McapAnnotator(folder, out) as ann:
        pass
    assert ann.chunks_copied == 0
    assert ann.copied == 6074  # the fixtures' README
    assert raw_by_topic(out) == raw_by_topic(folder)


def test_a_simulated_rosbag2_session_keeps_its_chunks(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("ros2_mcap")
    [inner] = sorted(s.path.glob("*.mcap"))
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.mcap"
    ann = annotate(s.path, out, outputs)
    assert ann.chunks_copied == len(chunk_bytes(inner)) >= 1
    assert [c for c in chunk_bytes(out) if c in chunk_bytes(inner)] == chunk_bytes(inner)
    assert {t: v for t, v in raw_by_topic(out).items() if not t.startswith(PREFIX)} == raw_by_topic(s.path)
    with open_log(out, backend="rosbags") as log:
        check_estimates(log, outputs)


def test_a_ros1_profile_mcap_is_copied_chunk_for_chunk_with_ros1_estimates(
    make_session: MakeSession, tmp_path: Path
) -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    s = make_session("ros1")
    outputs = synthetic_outputs(s)
    once = tmp_path / "once.mcap"  # a ros1-profile MCAP, as `mcap convert` makes of a bag
    assert annotate(s.path, once, outputs).output_format == "mcap-ros1"
    twice = tmp_path / "twice.mcap"
    ann = annotate(once, twice, outputs, topic_prefix="/again")
    assert ann.output_format == "mcap-ros1"
    assert ann.chunks_copied == len(chunk_bytes(once)) >= 1
    assert [c for c in chunk_bytes(twice) if c in chunk_bytes(once)] == chunk_bytes(once)
    states = []
    with twice.open("rb") as f:
        r = make_reader(f, validate_crcs=True)
        assert r.get_header().profile == "ros1"
        for schema, ch, m in r.iter_messages(topics=["/again/state"]):
            assert (ch.message_encoding, schema.encoding) == ("ros1", "ros1msg")
            ts = get_typestore(Stores.EMPTY)
            ts.register(get_types_from_msg(schema.data.decode(), "virdo_est_msgs/msg/LatentState"))
            states.append(ts.deserialize_ros1(m.data, "virdo_est_msgs/msg/LatentState"))
    assert [st.frame_index for st in states] == [o.index for o in outputs]
