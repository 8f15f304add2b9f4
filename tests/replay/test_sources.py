"""Log sources: round trips through every format and writer, and bad input."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.errors import LogReadError, TopicError
from replay.records import CameraInfo, DepthImage, PointCloud, TransformStamped, WrenchStamped
from replay.sources import open_log
from tests.replay.conftest import (
    CLOUD_TOPIC,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    INFO_TOPIC,
    SESSION_KINDS,
    T0,
    WRENCH_TOPIC,
    K,
    force_at,
    rewrite_mcap,
    torque_at,
)

MakeSession = Callable[..., Any]
Session = Any


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(p.read_bytes())
    return h.hexdigest()


def storage_file(session: Session) -> Path:
    """The one storage file of a rosbag2 directory (or the file itself)."""
    if session.path.is_dir():
        [f] = [p for p in session.path.iterdir() if p.suffix in (".mcap", ".db3")]
        return f
    return session.path


def check_session(path: Path, s: Session, *, backend: str = "auto") -> None:
    """Everything read back from ``path`` equals the truth the writer was given."""
    with open_log(path, backend=backend) as log:
        counts = {t.name: t.count for t in log.topics}
        assert counts == s.counts
        types = {t.name: t.type for t in log.topics}
        assert types == s.topics
        assert log.start_ns == T0
        depth = list(log.messages([DEPTH_TOPIC]))
        assert len(depth) == s.n_frames
        for rec, mm, t_log, t_stamp in zip(depth, s.depth_mm, s.depth_log_ns, s.depth_stamp_ns, strict=True):
            assert isinstance(rec, DepthImage)
            assert rec.log_time_ns == t_log
            assert rec.header_stamp_ns == t_stamp
            assert rec.frame_id == "camera_depth_optical_frame"
            assert rec.depth_m.dtype == np.float32
            assert rec.depth_m.shape == mm.shape
            valid = mm > 0
            np.testing.assert_allclose(rec.depth_m[valid], mm[valid] / 1000.0, rtol=1e-6)
            assert np.all(~(rec.depth_m[~valid] > 0))  # invalid stays invalid: 0 or NaN
            assert (~valid).sum() >= 1
        infos = list(log.messages([INFO_TOPIC]))
        assert len(infos) == s.n_frames
        assert isinstance(infos[0], CameraInfo)
        np.testing.assert_array_equal(infos[0].K, K)
        assert infos[0].distortion_model == "plumb_bob"
        assert infos[0].D.shape == (5,)
        assert infos[0].P.shape == (3, 4)
        wrenches = list(log.messages([WRENCH_TOPIC]))
        assert len(wrenches) == len(s.wrench_stamp_ns)
        stamps = np.array([w.header_stamp_ns for w in wrenches])
        assert all(isinstance(w, WrenchStamped) for w in wrenches)
        np.testing.assert_array_equal(stamps, s.wrench_stamp_ns)
        np.testing.assert_allclose([w.force for w in wrenches], force_at(stamps), atol=1e-12)
        np.testing.assert_allclose([w.torque for w in wrenches], torque_at(stamps), atol=1e-12)
        clouds = list(log.messages([CLOUD_TOPIC]))
        assert all(isinstance(c, PointCloud) for c in clouds)
        for c, pts in zip(clouds, s.cloud, strict=True):
            np.testing.assert_array_equal(c.points, pts)
        tfs = list(log.messages(["/tf", "/tf_static"]))
        assert len(tfs) == s.n_frames + 1
        assert all(isinstance(t, TransformStamped) for t in tfs)
        assert [t.static for t in tfs] == [True] + [False] * s.n_frames
        assert tfs[1].parent == "base"
        assert tfs[1].child == "camera_depth_optical_frame"
        np.testing.assert_array_equal(tfs[-1].translation, [0.1 * (s.n_frames - 1), 0, 0])
        np.testing.assert_array_equal(tfs[-1].quaternion_xyzw, [0, 0, 0, 1])
        # everything together comes in log-time order
        times = [r.log_time_ns for r in log.messages([DEPTH_TOPIC, WRENCH_TOPIC, "/tf"])]
        assert times == sorted(times)


@pytest.mark.parametrize("kind", SESSION_KINDS)
@pytest.mark.parametrize(("encoding", "pad"), [("16UC1", 0), ("32FC1", 6)])
def test_round_trip(make_session: MakeSession, kind: str, encoding: str, pad: int) -> None:
    s = make_session(kind, encoding=encoding, pad=pad)
    before = sha256(s.path)
    check_session(s.path, s)
    assert sha256(s.path) == before


def test_mcap_ros2_file_read_by_rosbags_and_rosbags_file_read_by_mcap(make_session: MakeSession) -> None:
    # the other implementation reads each writer's file
    s1 = make_session("mcap_ros2")
    with open_log(s1.path) as log:
        assert log.backend == "rosbags"
    check_session(s1.path, s1, backend="rosbags")
    s2 = make_session("ros2_mcap")
    f = storage_file(s2)
    with open_log(f, backend="mcap") as log:
        assert log.backend == "mcap"
    check_session(f, s2, backend="mcap")
    # and the mcap stack on its own writer's file
    check_session(s1.path, s1, backend="mcap")


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_ros1_compressed_chunks(make_session: MakeSession, compression: str) -> None:
    s = make_session("ros1", compression=compression)
    check_session(s.path, s)


def test_bare_storage_files(make_session: MakeSession) -> None:
    for kind in ("ros2_mcap", "ros2_sqlite3"):
        s = make_session(kind)
        f = storage_file(s)
        with open_log(f) as log:
            assert log.format == ("mcap" if f.suffix == ".mcap" else "ros2")
        check_session(f, s)


@pytest.mark.parametrize("kind", ["mcap_ros2", "ros1"])
def test_time_window(make_session: MakeSession, kind: str) -> None:
    s = make_session(kind)
    lo, hi = s.depth_log_ns[1], s.depth_log_ns[3]
    with open_log(s.path) as log:
        got = [r.log_time_ns for r in log.messages([DEPTH_TOPIC], lo, hi)]
    assert got == s.depth_log_ns[1:3]  # half-open [lo, hi)


def test_unknown_topic_and_unsupported_type(make_session: MakeSession) -> None:
    s = make_session("mcap_ros2", with_color=True)
    with open_log(s.path) as log:
        with pytest.raises(TopicError, match="no topic '/nope'"):
            log.messages(["/nope"])
        # the colour image is an Image topic whose encoding is not depth: a clear error naming it
        with pytest.raises(LogReadError, match=r"/camera/color/image_raw.*rgb8"):
            list(log.messages([COLOR_TOPIC]))


def test_unknown_message_type(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer as Ros2Writer

    path = tmp_path / "custom.mcap"
    with path.open("wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("my_msgs/msg/Thing", "float64 value\nstring label")
        for i in range(3):
            w.write_message("/thing", schema, {"value": float(i), "label": "x"}, log_time=T0 + i)
        w.finish()
    with open_log(path) as log:
        assert [(t.name, t.type, t.count) for t in log.topics] == [("/thing", "my_msgs/msg/Thing", 3)]
        with pytest.raises(TopicError, match=r"/thing has type my_msgs/msg/Thing, which replay does not"):
            log.messages(["/thing"])
        # raw access still works
        assert len(list(log.raw_messages(["/thing"]))) == 3


def test_missing_path_empty_and_garbage(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match="no such file"):
        open_log(tmp_path / "absent.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogReadError, match=r"empty\.mcap: empty file"):
        open_log(empty)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a log at all" * 10)
    with pytest.raises(LogReadError, match="unknown log format"):
        open_log(junk)
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(LogReadError, match=r"without metadata\.yaml"):
        open_log(folder)


def test_empty_bag(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Writer1

    path = tmp_path / "empty.bag"
    with Writer1(path):
        pass
    with open_log(path) as log:
        assert log.topics == []
        assert log.start_ns is None
        assert list(log.raw_messages()) == []


def _truncation_cases(s: Session, rng: np.random.Generator, tmp_path: Path, n: int) -> list[Path]:
    src = storage_file(s).read_bytes()
    out = []
    for k, cut in enumerate(sorted(rng.integers(1, len(src) - 1, size=n))):
        p = tmp_path / f"cut{k}{storage_file(s).suffix}"
        p.write_bytes(src[:cut])
        out.append(p)
    return out


@pytest.mark.parametrize("kind", ["mcap_ros2", "ros1", "ros2_sqlite3"])
def test_truncated_at_random_offsets(make_session: MakeSession, tmp_path: Path, kind: str) -> None:
    s = make_session(kind)
    total = sum(s.counts.values())
    rng = np.random.default_rng(7)
    outcomes = {"error": 0, "read": 0}
    for p in _truncation_cases(s, rng, tmp_path, 12):
        before = sha256(p)
        try:
            with open_log(p) as log:
                topics = [DEPTH_TOPIC, WRENCH_TOPIC, INFO_TOPIC, CLOUD_TOPIC, "/tf", "/tf_static"]
                n = sum(1 for _ in log.messages(topics))
                assert n <= total + s.n_frames
            outcomes["read"] += 1
        except (LogReadError, TopicError) as exc:
            msg = str(exc)
            assert "\n" not in msg
            assert p.name in msg
            outcomes["error"] += 1
        assert sha256(p) == before
    assert outcomes["error"] > 0  # most cuts must be detected


def _corrupt_chunk_crc(src: Path, dst: Path) -> None:
    from mcap.reader import make_reader

    with src.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert summary.chunk_indexes
    data = bytearray(src.read_bytes())
    off = summary.chunk_indexes[0].chunk_start_offset + 1 + 8 + 24  # opcode, length, 3 x uint64
    data[off] ^= 0xFF
    dst.write_bytes(bytes(data))


@pytest.mark.parametrize("backend", ["auto", "mcap"])
def test_corrupt_chunk_crc(make_session: MakeSession, tmp_path: Path, backend: str) -> None:
    s = make_session("mcap_ros2")
    bad = tmp_path / "badcrc.mcap"
    _corrupt_chunk_crc(s.path, bad)
    before = sha256(bad)
    with (
        pytest.raises(LogReadError, match=r"badcrc\.mcap: .*(checksum|crc|CRC)") as info,
        open_log(bad, backend=backend) as log,
    ):
        list(log.messages([DEPTH_TOPIC]))
    assert "\n" not in str(info.value)
    assert sha256(bad) == before


def test_corrupt_ros1_chunk(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("ros1", compression="lz4")
    data = bytearray(s.path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    before = sha256(bad)
    with (
        pytest.raises(LogReadError, match=r"bad\.bag: cannot read messages: .*LZ4") as info,
        open_log(bad) as log,
    ):
        list(log.messages([DEPTH_TOPIC, WRENCH_TOPIC]))
    assert "\n" not in str(info.value)
    assert sha256(bad) == before


def test_truncated_mcap_message(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(s.path.read_bytes()[:-100])
    with pytest.raises(LogReadError, match=r"cut\.mcap: truncated or unfinished MCAP file"):
        open_log(cut)


def _copy_without_index(src: Path, dst: Path) -> None:
    """Re-write an MCAP with no chunk index, no statistics and no summary (as a crashed recorder's salvage)."""
    from mcap.writer import CompressionType, IndexType

    rewrite_mcap(src, dst, compression=CompressionType.NONE, index_types=IndexType.NONE, use_chunking=False,
                 use_statistics=False, use_summary_offsets=False, repeat_channels=False, repeat_schemas=False)


def test_mcap_without_summary_reads_linearly(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    bare = tmp_path / "noindex.mcap"
    _copy_without_index(s.path, bare)
    with open_log(bare) as log:
        assert {t.name: t.count for t in log.topics} == s.counts
        assert log.start_ns == T0
        depth = list(log.messages([DEPTH_TOPIC]))
    assert [d.header_stamp_ns for d in depth] == s.depth_stamp_ns


def test_annotating_an_mcap_without_summary(make_session: MakeSession, tmp_path: Path) -> None:
    from replay.sinks import McapAnnotator

    s = make_session("mcap_ros2")
    bare = tmp_path / "noindex.mcap"
    _copy_without_index(s.path, bare)
    out = tmp_path / "annotated.mcap"
    with McapAnnotator(bare, out) as ann:
        pass  # no estimates: a pure copy, channels registered as they are met
    assert ann.copied == sum(s.counts.values())
    with open_log(out) as log:
        assert {t.name: t.count for t in log.topics if not t.name.startswith("/virdo_est")} == s.counts
