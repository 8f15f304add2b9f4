"""The one LogWriter protocol (replay/sinks/logwriter.py): every implementation writes a log that its format's reader
reads back (messages, times, types, per-format metadata), a failure inside the ``with`` block or a killed process
leaves nothing at the output path, and bad requests fail with one line naming the path or topic."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from replay.errors import ReplayError
from replay.sinks.logwriter import (
    ChunkCopySource,
    McapLogWriter,
    open_log_writer,
)
from replay.sinks.mcap_copy import plan_chunk_copy
from virdo_est.files import atomic_path

ROOT = Path(__file__).resolve().parents[2]
T0 = 1_760_000_000_000_000_000
WRENCH, STRING = "geometry_msgs/msg/WrenchStamped", "std_msgs/msg/String"
# (writer format, typestore, file name): the output of each implementation
CASES = [
    ("mcap-ros2", Stores.ROS2_HUMBLE, "log.mcap", {}),
    ("mcap-ros1", Stores.ROS1_NOETIC, "log.mcap", {}),
    ("ros1-bag", Stores.ROS1_NOETIC, "log.bag", {"compression": "lz4"}),
    ("rosbag2", Stores.ROS2_HUMBLE, "bag", {"ros2_storage": "sqlite3"}),
    ("rosbag2", Stores.ROS2_HUMBLE, "bag", {"ros2_storage": "mcap"}),
]


def _messages(ts: Any, ros1: bool) -> list[tuple[str, int, bytes, dict[str, Any]]]:
    """Six messages on two topics: (topic, log time, serialized bytes, the fields to check)."""
    T = ts.types
    out = []
    for k in range(3):
        stamp = T["builtin_interfaces/msg/Time"](sec=1_760_000_000, nanosec=k)
        header = T["std_msgs/msg/Header"](**({"seq": k} if ros1 else {}), stamp=stamp, frame_id="ft_sensor")
        vec = T["geometry_msgs/msg/Vector3"]
        w = T[WRENCH](header=header, wrench=T["geometry_msgs/msg/Wrench"](force=vec(x=1.0 + k, y=-2.0, z=0.5 * k),
                                                                          torque=vec(x=0.0, y=0.01, z=-0.02)))
        s = T[STRING](data=f"state {k}")
        ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
        out.append(("/ft/wrench", T0 + 10 * k, bytes(ser(w, WRENCH)), {"fx": 1.0 + k}))
        out.append(("/status", T0 + 10 * k + 5, bytes(ser(s, STRING)), {"data": f"state {k}"}))
    return out


def _write(path: Path, fmt: Any, ts: Any, kw: dict[str, Any]) -> None:
    msgs = _messages(ts, ros1=fmt in ("mcap-ros1", "ros1-bag"))
    with open_log_writer(path, fmt, **kw) as w:
        conns = {"/ft/wrench": w.add_connection("/ft/wrench", WRENCH, typestore=ts),
                 "/status": w.add_connection("/status", STRING, typestore=ts, latching=1)}
        for seq, (topic, t, data, _) in enumerate(msgs):
            w.write(conns[topic], t, data, sequence=seq)
        assert not path.exists()  # nothing at the output path before close


def _check(fields: dict[str, Any], msg: Any) -> None:
    if "fx" in fields:
        assert msg.wrench.force.x == fields["fx"]
    else:
        assert msg.data == fields["data"]


@pytest.mark.parametrize(("fmt", "store", "name", "kw"), CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES])
def test_each_writer_reads_back_with_its_reader(tmp_path: Path, fmt: str, store: Stores, name: str,
                                                kw: dict[str, Any]) -> None:
    ts = get_typestore(store)
    path = tmp_path / name
    _write(path, fmt, ts, kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary left beside it
    expected = _messages(ts, ros1=fmt in ("mcap-ros1", "ros1-bag"))
    if fmt == "mcap-ros1":  # rosbags reads no ros1-profile MCAP: the mcap reader, ROS 1 deserialisation
        from mcap.reader import make_reader

        with path.open("rb") as f:
            r = make_reader(f)
            assert r.get_header().profile == "ros1"
            got = [(c.topic, m.log_time, m.sequence, s.name, s.encoding, c.message_encoding, dict(c.metadata), m.data)
                   for s, c, m in r.iter_messages()]
        for (topic, t, data, fields), (gtopic, gt, _, sname, senc, menc, meta, gdata) in zip(expected, got,
                                                                                                  strict=True):
            assert (gtopic, gt, gdata) == (topic, t, data)
            typename = WRENCH if topic == "/ft/wrench" else STRING
            assert (sname, senc, menc) == (typename.replace("/msg/", "/"), "ros1msg", "ros1")
            assert meta["md5sum"] == ts.generate_msgdef(typename, ros_version=1)[1]
            assert meta.get("latching") == ("1" if topic == "/status" else None)
            _check(fields, ts.deserialize_ros1(gdata, typename))
        assert [g[2] for g in got] == list(range(6))
        return
    with AnyReader([path], default_typestore=ts) as reader:
        got = [(c.topic, t, c.msgtype, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
        if fmt == "ros1-bag":
            latching = {c.topic: c.ext.latching for c in reader.connections}
            assert latching == {"/ft/wrench": None, "/status": 1}
    assert [(g[0], g[1]) for g in got] == [(e[0], e[1]) for e in expected]
    for (_, _, msgtype, msg), (topic, _, _, fields) in zip(got, expected, strict=True):
        assert msgtype == (WRENCH if topic == "/ft/wrench" else STRING)
        _check(fields, msg)
    if fmt == "mcap-ros2":  # the other implementation of the format, and the MCAP fields rosbags does not show
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with path.open("rb") as f:
            r = make_reader(f, decoder_factories=[DecoderFactory()])
            assert r.get_header().profile == "ros2"
            dec = list(r.iter_decoded_messages())
        assert [d.message.sequence for d in dec] == list(range(6))
        assert {d.schema.encoding for d in dec} == {"ros2msg"}
        assert {d.channel.message_encoding for d in dec} == {"cdr"}
        for d, (_, _, _, fields) in zip(dec, expected, strict=True):
            _check(fields, d.decoded_message)


def test_chunk_copy_keeps_the_input_chunks_and_adds_messages(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    ts = get_typestore(Stores.ROS2_HUMBLE)
    src = tmp_path / "in.mcap"
    _write(src, "mcap-ros2", ts, {"compression": "lz4"})
    out = tmp_path / "out.mcap"
    with src.open("rb") as fin:
        r = make_reader(fin)
        summary = r.get_summary()
        plan = plan_chunk_copy(fin, summary, path=str(src))
        assert plan is not None
        with open_log_writer(out, "mcap-ros2", chunk_copy=ChunkCopySource(fin, plan, str(src))) as w:
            assert isinstance(w, McapLogWriter)
            extra = w.add_connection("/extra", STRING, typestore=ts)
            w.copy_until(T0 + 12)  # type: ignore[attr-defined]
            w.write(extra, T0 + 12, bytes(ts.serialize_cdr(ts.types[STRING](data="added"), STRING)))
            w.copy_until(None)  # type: ignore[attr-defined]
            assert w.copied_messages == 6  # type: ignore[attr-defined]
            assert w.copied_chunks == plan.statistics.chunk_count  # type: ignore[attr-defined]
    with AnyReader([out]) as reader:
        got = [(c.topic, t) for c, t, _ in reader.messages()]
    want = sorted([(e[0], e[1]) for e in _messages(ts, ros1=False)] + [("/extra", T0 + 12)], key=lambda x: x[1])
    assert got == want


@pytest.mark.parametrize(("fmt", "store", "name", "kw"), CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES])
def test_a_failure_mid_write_leaves_nothing(tmp_path: Path, fmt: str, store: Stores, name: str,
                                            kw: dict[str, Any]) -> None:
    ts = get_typestore(store)
    path = tmp_path / name

    def fail_mid_write() -> None:
        with open_log_writer(path, fmt, **kw) as w:  # type: ignore[arg-type]
            conn = w.add_connection("/status", STRING, typestore=ts)
            w.write(conn, T0, b"\x00\x01\x00\x00\x01\x00\x00\x00\x00")
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        fail_mid_write()
    assert list(tmp_path.iterdir()) == []


def test_a_killed_writer_leaves_only_a_hidden_partial(tmp_path: Path) -> None:
    """SIGKILL-like end (``os._exit``) with four logs half written: no output path exists, only hidden folders."""
    script = textwrap.dedent(f"""
        import os
        from pathlib import Path
        from rosbags.typesys import Stores, get_typestore
        from replay.sinks.logwriter import open_log_writer
        folder = Path({str(tmp_path)!r})
        writers = []  # all four open when the process dies
        for fmt, store, name in (("mcap-ros2", Stores.ROS2_HUMBLE, "a.mcap"),
                                 ("mcap-ros1", Stores.ROS1_NOETIC, "b.mcap"),
                                 ("ros1-bag", Stores.ROS1_NOETIC, "c.bag"), ("rosbag2", Stores.ROS2_HUMBLE, "d")):
            ts = get_typestore(store)
            w = open_log_writer(folder / name, fmt)
            writers.append(w)
            c = w.add_connection("/status", "std_msgs/msg/String", typestore=ts)
            for k in range(50):
                msg = ts.types["std_msgs/msg/String"](data="x" * 1000)
                ser = ts.serialize_ros1 if fmt in ("mcap-ros1", "ros1-bag") else ts.serialize_cdr
                w.write(c, {T0} + k, bytes(ser(msg, "std_msgs/msg/String")))
        os._exit(3)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=False)
    assert res.returncode == 3, res.stderr
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len(left) == 4, left
    assert all(n.startswith(".") and n.endswith(".partial") for n in left), left
    for name in ("a.mcap", "b.mcap", "c.bag", "d"):
        assert not (tmp_path / name).exists()


def test_bad_requests_fail_with_one_line(tmp_path: Path) -> None:
    ts = get_typestore(Stores.ROS1_NOETIC)
    with pytest.raises(ReplayError, match=r"x\.log: unknown log format 'mp4'"):
        open_log_writer(tmp_path / "x.log", "mp4")  # type: ignore[arg-type]
    with pytest.raises(ReplayError, match="MCAP compression 'brotli'"):
        open_log_writer(tmp_path / "x.mcap", "mcap-ros2", compression="brotli")
    with pytest.raises(ReplayError, match=r"only an MCAP output can copy"):
        open_log_writer(tmp_path / "x.bag", "ros1-bag", chunk_copy=ChunkCopySource(None, None))  # type: ignore[arg-type]
    with open_log_writer(tmp_path / "x.bag", "ros1-bag") as w:
        with pytest.raises(ReplayError, match=r"topic /a: a ROS 1 bag cannot hold an IDL"):
            w.add_connection("/a", STRING, msgdef="module std_msgs {};", idl=True)
        with pytest.raises(ReplayError, match=r"std_msgs/msg/String: no definition given and no typestore"), \
                open_log_writer(tmp_path / "y.mcap", "mcap-ros1") as w2:
            w2.add_connection("/a", STRING)
        w.add_connection("/a", STRING, typestore=ts)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bag"]


def test_atomic_path_renames_a_file_or_a_folder_and_removes_on_error(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.bin"
    with atomic_path(target) as tmp:
        assert tmp.name == "out.bin"
        assert tmp.parent.parent == target.parent
        assert tmp.parent.name.startswith(".")
        tmp.write_bytes(b"abc")
        assert not target.exists()
    assert target.read_bytes() == b"abc"
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "old.db3").write_bytes(b"old")
    with atomic_path(folder) as tmp:
        tmp.mkdir()
        (tmp / "new.db3").write_bytes(b"new")
    assert sorted(p.name for p in folder.iterdir()) == ["new.db3"]  # a folder replaces the folder

    def fail_half_way() -> None:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise ValueError("boom")

    with pytest.raises(ValueError, match="boom"):
        fail_half_way()
    assert target.read_bytes() == b"abc"  # the old file stays; the half-written one is gone
    with pytest.raises(FileNotFoundError, match="nothing was written"), atomic_path(tmp_path / "none.bin"):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "sub"]
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["out.bin"]
