"""Sinks: the annotated log (copy-through + estimate topics) and the Rerun recording, fed synthetic estimates."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from replay.errors import ReplayError
from replay.sinks import FrameOutput, McapAnnotator, RerunSink
from replay.sources import open_log
from replay.sources.decode import decode_point_cloud
from tests.replay.conftest import K, shape_estimate
from virdo_est.records import EstimateStatus

MakeSession = Callable[..., Any]
PREFIX = "/virdo_est"
EST_TOPICS = {
    f"{PREFIX}/surface": "sensor_msgs/msg/PointCloud2",
    f"{PREFIX}/mesh": "foxglove_msgs/msg/SceneUpdate",
    f"{PREFIX}/wrench": "geometry_msgs/msg/WrenchStamped",
    f"{PREFIX}/state": "virdo_est_msgs/msg/LatentState",
}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")) if path.is_dir() else [path]:
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def synthetic_outputs(s: Any, *, n_vertices: int = 30, k: int = 4, seed: int = 1) -> list[FrameOutput]:
    """One estimate per depth frame of the session: a random mesh bending further each frame."""
    rng = np.random.default_rng(seed)
    nominal = rng.uniform(-0.05, 0.05, size=(n_vertices, 3)).astype(np.float32)
    faces = rng.integers(0, n_vertices, size=(2 * n_vertices, 3)).astype(np.int32)
    outs = []
    for i, (t_log, t_stamp) in enumerate(zip(s.depth_log_ns, s.depth_stamp_ns, strict=True)):
        defl = (0.002 * (i + 1) * rng.normal(size=(n_vertices, 3))).astype(np.float32)
        a = rng.normal(size=(k, k))
        outs.append(
            FrameOutput(
                estimate=shape_estimate(
                    nominal + defl, faces, defl, rng.normal(size=k), a @ a.T + np.eye(k),
                    status=EstimateStatus.OK if i % 2 == 0 else EstimateStatus.SHAPE_NOT_CONVERGED,
                    flagged=i == 3, residual=1e-3 * (i + 1), iterations=3 + i,
                    tip_deflection_m=defl[0].astype(np.float64), reason="residual high" if i == 3 else "",
                ),
                index=i,
                log_time_ns=t_log,
                stamp_ns=t_stamp,
                frame_id="tool",
                wrench_force_N=None if i == 1 else rng.normal(size=3),
                wrench_torque_Nm=None if i == 1 else rng.normal(size=3),
                wrench_frame_id="tool",
                cloud_m=nominal[:10],
                depth_m=np.full((6, 8), 0.5, np.float32),
                K=K,
                camera_frame_id="camera_depth_optical_frame",
                T_world_object=np.eye(4),
                T_world_camera=np.eye(4),
            )
        )
    return outs


def annotate(inp: Path, out: Path, outputs: list[FrameOutput], **kw: Any) -> McapAnnotator:
    with McapAnnotator(inp, out, **kw) as ann:
        for o in outputs:
            ann.write(o)
    return ann


def raw_by_topic(path: Path, *, backend: str = "auto") -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open_log(path, backend=backend) as log:
        for r in log.raw_messages():
            out.setdefault(r.topic, []).append((r.log_time_ns, bytes(r.data)))
    return out


def check_estimates(log: Any, outputs: list[FrameOutput]) -> dict[str, Any]:
    """Decode the estimate topics with ``log``'s own stack and compare with what was written."""
    by_topic: dict[str, list[Any]] = {t: [] for t in EST_TOPICS}
    times: dict[str, list[int]] = {t: [] for t in EST_TOPICS}
    for r in log.raw_messages(list(EST_TOPICS)):
        by_topic[r.topic].append(log.decode(r))
        times[r.topic].append(r.log_time_ns)
    with_wrench = [o for o in outputs if o.wrench_force_N is not None]
    assert times[f"{PREFIX}/surface"] == [o.log_time_ns for o in outputs]
    assert times[f"{PREFIX}/mesh"] == [o.log_time_ns for o in outputs]
    assert times[f"{PREFIX}/state"] == [o.log_time_ns for o in outputs]
    assert times[f"{PREFIX}/wrench"] == [o.log_time_ns for o in with_wrench]
    for msg, o in zip(by_topic[f"{PREFIX}/surface"], outputs, strict=True):
        cloud = decode_point_cloud(msg, topic="s", log_time_ns=0)
        np.testing.assert_array_equal(cloud.points, o.vertices_m)
        assert cloud.frame_id == "tool"
        names = [f.name for f in msg.fields]
        assert "deflection" in names
        raw = np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(-1, len(names))
        np.testing.assert_allclose(raw[:, names.index("deflection")], np.linalg.norm(o.deflection_m, axis=1), rtol=1e-6)
    for msg, o in zip(by_topic[f"{PREFIX}/mesh"], outputs, strict=True):
        [entity] = msg.entities
        assert entity.frame_id == "tool"
        [tri] = entity.triangles
        np.testing.assert_array_equal(np.asarray(tri.indices).reshape(-1, 3), o.faces)
        pts = np.array([[p.x, p.y, p.z] for p in tri.points])
        np.testing.assert_allclose(pts, o.vertices_m, rtol=1e-6)
        assert len(tri.colors) == len(tri.points)
    for msg, o in zip(by_topic[f"{PREFIX}/wrench"], with_wrench, strict=True):
        f = msg.wrench.force
        np.testing.assert_allclose([f.x, f.y, f.z], o.wrench_force_N)
    for msg, o in zip(by_topic[f"{PREFIX}/state"], outputs, strict=True):
        np.testing.assert_allclose(np.asarray(msg.latent), o.latent)
        np.testing.assert_allclose(np.asarray(msg.latent_covariance).reshape(msg.dim, msg.dim), o.latent_cov)
        assert msg.status == o.status
        assert msg.flagged == o.flagged
        assert msg.iterations == o.iterations
        assert msg.frame_index == o.index
        stamp = msg.header.stamp
        assert stamp.sec * 10**9 + stamp.nanosec == o.stamp_ns
    return by_topic


@pytest.mark.parametrize("kind", ["mcap_ros2", "ros2_mcap", "ros2_sqlite3"])
def test_annotated_mcap_from_ros2_inputs(make_session: MakeSession, tmp_path: Path, kind: str) -> None:
    s = make_session(kind)
    before = sha256(s.path)
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.mcap"
    ann = annotate(s.path, out, outputs)
    assert ann.output_format == "mcap-ros2"
    assert sha256(s.path) == before
    assert ann.estimates == len(outputs)
    # every input message is in the output, byte for byte, at the same log time
    src = raw_by_topic(s.path)
    dst = raw_by_topic(out)
    assert {t: v for t, v in dst.items() if not t.startswith(PREFIX)} == src
    assert ann.copied == sum(len(v) for v in src.values())
    # two independent readers decode the estimates and agree with what was written
    with open_log(out, backend="rosbags") as log:
        assert log.backend == "rosbags"
        types = {t.name: t.type for t in log.topics}
        assert {t: types[t] for t in EST_TOPICS} == EST_TOPICS
        a = check_estimates(log, outputs)
    with open_log(out, backend="mcap") as log:
        b = check_estimates(log, outputs)
    assert [m.status for m in a[f"{PREFIX}/state"]] == [m.status for m in b[f"{PREFIX}/state"]]
    # no temporary file is left next to the output
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_mcap_copy_keeps_schemas_channels_and_times(make_session: MakeSession, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    s = make_session("mcap_ros2")
    out = tmp_path / "annotated.mcap"
    annotate(s.path, out, synthetic_outputs(s), compression="lz4")

    def dump(path: Path) -> tuple[Any, ...]:
        with path.open("rb") as f:
            r = make_reader(f)
            summ = r.get_summary()
            assert summ is not None
            chans = {
                c.topic: (c.message_encoding, dict(c.metadata), summ.schemas[c.schema_id].name,
                          summ.schemas[c.schema_id].encoding, summ.schemas[c.schema_id].data)
                for c in summ.channels.values()
            }  # fmt: skip
            msgs = [
                (ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, ch, m in r.iter_messages()
                if not ch.topic.startswith(PREFIX)
            ]
            return r.get_header().profile, chans, msgs

    p_in, ch_in, m_in = dump(s.path)
    p_out, ch_out, m_out = dump(out)
    assert p_out == p_in == "ros2"
    assert {t: v for t, v in ch_out.items() if not t.startswith(PREFIX)} == ch_in
    assert m_out == m_in
    assert ch_out[f"{PREFIX}/mesh"][2] == "foxglove_msgs/msg/SceneUpdate"
    assert ch_out[f"{PREFIX}/mesh"][3] == "ros2msg"
    assert b"MSG: foxglove_msgs/TriangleListPrimitive" in ch_out[f"{PREFIX}/mesh"][4]


def test_ros1_input_gives_ros1_bag(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("ros1")
    before = sha256(s.path)
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.bag"
    ann = annotate(s.path, out, outputs)
    assert ann.output_format == "ros1-bag"
    assert sha256(s.path) == before
    assert out.read_bytes().startswith(b"#ROSBAG V2.0")
    src = raw_by_topic(s.path)
    dst = raw_by_topic(out)
    assert {t: v for t, v in dst.items() if not t.startswith(PREFIX)} == src
    with open_log(out) as log:
        assert log.format == "ros1"
        check_estimates(log, outputs)


def test_ros1_input_to_ros1_profile_mcap(make_session: MakeSession, tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    s = make_session("ros1")
    outputs = synthetic_outputs(s)
    out = tmp_path / "annotated.mcap"
    ann = annotate(s.path, out, outputs)
    assert ann.output_format == "mcap-ros1"
    src = raw_by_topic(s.path)
    copied: dict[str, list[tuple[int, bytes]]] = {}
    states = []
    with out.open("rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros1"
        for schema, ch, m in r.iter_messages():
            assert ch.message_encoding == "ros1"
            assert schema is not None
            assert schema.encoding == "ros1msg"
            if ch.topic == f"{PREFIX}/state":
                # decode with rosbags from the embedded ROS 1 definition alone
                ts = get_typestore(Stores.EMPTY)
                ts.register(get_types_from_msg(schema.data.decode(), "virdo_est_msgs/msg/LatentState"))
                states.append(ts.deserialize_ros1(m.data, "virdo_est_msgs/msg/LatentState"))
            elif not ch.topic.startswith(PREFIX):
                copied.setdefault(ch.topic, []).append((m.log_time, m.data))
    assert copied == src
    assert [st.frame_index for st in states] == [o.index for o in outputs]
    np.testing.assert_allclose([st.residual for st in states], [o.residual for o in outputs])


def test_interrupted_run_leaves_no_output(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    outputs = synthetic_outputs(s)
    out = tmp_path / "out.mcap"
    out.write_bytes(b"previous run")
    with pytest.raises(KeyboardInterrupt), McapAnnotator(s.path, out) as ann:  # noqa: PT012 (the failure is mid-run)
        ann.write(outputs[0])
        raise KeyboardInterrupt
    assert out.read_bytes() == b"previous run"
    rrd = tmp_path / "out.rrd"
    with pytest.raises(RuntimeError, match="boom"), RerunSink(rrd) as sink:  # noqa: PT012 (the failure is mid-run)
        sink.write(outputs[0])
        raise RuntimeError("boom")
    assert not rrd.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap", "s_mcap_ros2.mcap"]


def test_estimates_out_of_order_and_bad_records(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    outputs = synthetic_outputs(s)
    out = tmp_path / "out.mcap"
    with pytest.raises(ReplayError, match="before the previous frame"), McapAnnotator(s.path, out) as ann:  # noqa: PT012 (the failure is mid-run)
        ann.write(outputs[2])
        ann.write(outputs[1])
    assert not out.exists()
    with pytest.raises(ReplayError, match=r"deflection_m has shape \(3, 3\), expected \(30, 3\)"):
        FrameOutput(**{**outputs[0].__dict__,
                       "estimate": replace(outputs[0].estimate, deflection_m=np.zeros((3, 3)))})
    with pytest.raises(ReplayError, match="faces index outside"):
        FrameOutput(**{**outputs[0].__dict__, "estimate": replace(outputs[0].estimate, faces=np.array([[0, 1, 99]]))})
    with pytest.raises(ReplayError, match="overwrite the input"):
        McapAnnotator(s.path, s.path)
    with pytest.raises(ReplayError, match="topic prefix"):
        McapAnnotator(s.path, out, topic_prefix="virdo")


def test_annotating_an_annotated_log_needs_another_prefix(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    outputs = synthetic_outputs(s)
    once = tmp_path / "once.mcap"
    annotate(s.path, once, outputs)
    with pytest.raises(ReplayError, match=r"already has topic /virdo_est/"), McapAnnotator(once, tmp_path / "x.mcap"):
        pass
    twice = tmp_path / "twice.mcap"
    annotate(once, twice, outputs, topic_prefix="/virdo_est2")
    with open_log(twice) as log:
        counts = {t.name: t.count for t in log.topics}
    assert counts[f"{PREFIX}/state"] == counts["/virdo_est2/state"] == len(outputs)


def _rrd_tables(path: Path) -> dict[str, list[Any]]:
    from rerun.chunk import RrdReader

    store = RrdReader(path).stream().collect()
    chunks: dict[str, list[Any]] = {}
    for c in store.stream():
        chunks.setdefault(c.entity_path + (":static" if c.is_static else ""), []).append(c.to_record_batch())
    return chunks


def test_rerun_recording(make_session: MakeSession, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    s = make_session("mcap_ros2")
    outputs = synthetic_outputs(s)
    path = tmp_path / "replay.rrd"
    with RerunSink(path, recording_id="test") as sink:
        for o in outputs:
            sink.write(o)
    reader = RrdReader(path)
    [rec] = reader.recordings()
    assert rec.recording_id == "test"
    entities = set(reader.store().schema().entity_paths())
    expected = {
        "/world",
        "/world/camera",
        "/world/camera/depth",
        "/world/object",
        "/world/object/mesh",
        "/world/object/deflection",
        "/world/object/cloud",
        "/plots/wrench/force",
        "/plots/wrench/torque",
        "/plots/latent",
        "/plots/latent_std",
        "/plots/solver/residual",
        "/plots/solver/iterations",
        "/plots/tip_deflection",
        "/status",
    }
    assert expected <= entities
    chunks = _rrd_tables(path)
    mesh = pa.Table.from_batches(chunks["/world/object/mesh"]).sort_by("frame")
    assert mesh.num_rows == len(outputs)
    assert mesh["frame"].to_pylist() == list(range(len(outputs)))
    # the source clock, not Rerun's wall clock
    assert mesh["ros_time"].cast(pa.int64()).to_pylist() == [o.stamp_ns for o in outputs]
    assert mesh["source_log_time"].cast(pa.int64()).to_pylist() == [o.log_time_ns for o in outputs]
    assert "log_time" not in mesh.column_names
    assert "log_tick" not in mesh.column_names
    v2 = np.asarray(mesh["Mesh3D:vertex_positions"][2].values.flatten()).reshape(-1, 3)
    np.testing.assert_allclose(v2, outputs[2].vertices_m)
    # fixed topology: triangle indices logged once, statically
    static = pa.Table.from_batches(chunks["/world/object/mesh:static"])
    tri = np.asarray(static["Mesh3D:triangle_indices"][0].values.flatten()).reshape(-1, 3)
    np.testing.assert_array_equal(tri, outputs[0].faces)
    assert "Mesh3D:vertex_positions" not in static.column_names
    force = pa.Table.from_batches(chunks["/plots/wrench/force"]).sort_by("frame")
    assert force["frame"].to_pylist() == [o.index for o in outputs if o.wrench_force_N is not None]
    res = pa.Table.from_batches(chunks["/plots/solver/residual"]).sort_by("frame")
    np.testing.assert_allclose([r[0] for r in res["Scalars:scalars"].to_pylist()], [o.residual for o in outputs])
    latent = pa.Table.from_batches(chunks["/plots/latent"]).sort_by("frame")
    np.testing.assert_allclose(latent["Scalars:scalars"].to_pylist(), [o.latent for o in outputs])
    # view coordinates once; the pinhole once (K did not change)
    assert sum(b.num_rows for b in chunks["/world:static"]) == 1
    pinhole = [b for b in chunks["/world/camera/depth"] if "Pinhole:image_from_camera" in b.schema.names]
    assert sum(b.num_rows for b in pinhole) == 1
    k = np.asarray(pinhole[0].column("Pinhole:image_from_camera")[0].values.flatten()).reshape(3, 3, order="F")
    np.testing.assert_allclose(k, K)
    depth = [b for b in chunks["/world/camera/depth"] if "DepthImage:buffer" in b.schema.names]
    assert sum(b.num_rows for b in depth) == len(outputs)


def test_rerun_rejects_changing_topology(make_session: MakeSession, tmp_path: Path) -> None:
    s = make_session("mcap_ros2")
    outputs = synthetic_outputs(s)
    fewer = replace(outputs[1].estimate, faces=outputs[1].faces[:-1])
    other = FrameOutput(**{**outputs[1].__dict__, "estimate": fewer})
    path = tmp_path / "x.rrd"
    with pytest.raises(ReplayError, match="topology changed"), RerunSink(path) as sink:  # noqa: PT012 (the failure is mid-run)
        sink.write(outputs[0])
        sink.write(other)
    assert not path.exists()


@pytest.mark.parametrize("ros_version", [1, 2])
@pytest.mark.parametrize(
    ("n_vertices", "status", "frame_id"), [(1, "ok", "t"), (7, "shape_not_converged", "wérkzeug"), (500, "gated", "")]
)
def test_fast_mesh_encoding_is_byte_identical_to_rosbags(
    ros_version: int, n_vertices: int, status: str, frame_id: str
) -> None:
    from replay.sinks.mcap_sink import SCENE_UPDATE, _Encoder

    rng = np.random.default_rng(n_vertices)
    v = rng.normal(size=(n_vertices, 3)).astype(np.float32)
    out = FrameOutput(
        estimate=shape_estimate(v, rng.integers(0, n_vertices, size=(2 * n_vertices + 1, 3)), 0.01 * v, np.zeros(2),
                                np.eye(2), status=EstimateStatus(status), flagged=False),
        index=n_vertices,
        log_time_ns=5,
        stamp_ns=1_700_000_000_123_456_789,
        frame_id=frame_id,
    )
    enc = _Encoder(ros_version, "/virdo_est", None)
    reference = enc._ser(SCENE_UPDATE, enc.mesh_dict(out))  # rosbags' own serializer on the full message
    assert enc.mesh_bytes(out) == reference
