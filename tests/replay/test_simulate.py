"""The session simulator: logs in three formats read back by independent readers, a consistent truth sidecar,
geometry that agrees between depth, TF, CameraInfo and the truth surface, determinism, robustness options."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from replay.simulate import (
    RobustnessConfig,
    SessionConfig,
    SessionInfo,
    SimulationError,
    find_truth,
    simulate_session,
    truth_path_for,
)
from virdo_est.errors import ConfigError, VirdoError

MESH = 0.006  # coarse FEM mesh: fast, same physics
FRAMES = 20
DEPTH = "/camera/depth/image_rect_raw"
INFO = "/camera/depth/camera_info"
WRENCH = "/ft_sensor/wrench"


def _cfg(**kw: Any) -> SessionConfig:
    return replace(SessionConfig(frames=FRAMES, mesh_size_m=MESH), **kw)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SessionInfo]:
    root = tmp_path_factory.mktemp("sessions")
    return {fmt: simulate_session(root / f"run_{fmt}", config=_cfg(format=fmt)) for fmt in ("mcap", "ros1", "ros2")}


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _read(path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    return out


def _types(path: Path) -> dict[str, str]:
    with AnyReader([path]) as r:
        return {t: i.msgtype for t, i in r.topics.items()}


def _pose(tr: Any) -> np.ndarray:
    T = np.eye(4)
    q = tr.transform.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    t = tr.transform.translation
    T[:3, 3] = [t.x, t.y, t.z]
    return T


def _tf_tree(msgs: dict[str, list[tuple[int, Any]]]) -> dict[tuple[str, str], np.ndarray]:
    edges: dict[tuple[str, str], np.ndarray] = {}
    for topic in ("/tf_static", "/tf"):
        for _, m in msgs.get(topic, []):
            for tr in m.transforms:
                edges[(tr.header.frame_id, tr.child_frame_id)] = _pose(tr)
    return edges


def _chain(edges: dict[tuple[str, str], np.ndarray], *frames: str) -> np.ndarray:
    T = np.eye(4)
    for a, b in itertools.pairwise(frames):
        T = T @ edges[(a, b)]
    return T


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_each_format_reads_back_with_counts_and_types(sessions: dict[str, SessionInfo], fmt: str) -> None:
    info = sessions[fmt]
    assert info.log_path.exists()
    assert info.log_path.is_dir() == (fmt == "ros2")
    assert info.log_path.suffix == {"mcap": ".mcap", "ros1": ".bag", "ros2": ""}[fmt]
    types = _types(info.log_path)
    assert types == {
        DEPTH: "sensor_msgs/msg/Image",
        INFO: "sensor_msgs/msg/CameraInfo",
        WRENCH: "geometry_msgs/msg/WrenchStamped",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    msgs = _read(info.log_path)
    duration_s = FRAMES / 30.0
    assert len(msgs[DEPTH]) == FRAMES
    assert len(msgs[INFO]) == FRAMES
    assert len(msgs[WRENCH]) == int(np.ceil(duration_s * 500))
    assert len(msgs["/tf"]) == int(np.ceil(duration_s * 50))
    assert len(msgs["/tf_static"]) == 1
    assert {t: len(v) for t, v in msgs.items()} == info.message_counts
    img = msgs[DEPTH][0][1]
    assert (img.height, img.width, img.encoding, img.step) == (480, 640, "16UC1", 1280)
    ci = msgs[INFO][0][1]
    K = np.asarray(ci.K if fmt == "ros1" else ci.k).reshape(3, 3)
    truth = np.load(info.truth_path, allow_pickle=False)
    np.testing.assert_allclose(K, truth["camera_K"])
    assert ci.distortion_model == "plumb_bob"
    assert not np.any(ci.D if fmt == "ros1" else ci.d)
    # log times sorted per topic, header stamps of depth equal the truth's
    for series in msgs.values():
        ts = [t for t, _ in series]
        assert ts == sorted(ts)
    np.testing.assert_array_equal([_stamp_ns(m.header) for _, m in msgs[DEPTH]], truth["frame_stamp_ns"])
    np.testing.assert_array_equal([t for t, _ in msgs[DEPTH]], truth["frame_log_time_ns"])
    assert find_truth(info.log_path) == info.truth_path


def test_mcap_reads_back_with_the_independent_mcap_reader(sessions: dict[str, SessionInfo]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    info = sessions["mcap"]
    counts: dict[str, int] = {}
    with open(info.log_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, _, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == DEPTH and counts[DEPTH] == 1:
                assert schema.name == "sensor_msgs/msg/Image"
                depth = np.frombuffer(msg.data, np.uint16).reshape(msg.height, msg.width)
                assert 0.5 < np.mean(depth > 0) < 1.0
    assert counts == info.message_counts


def test_truth_sidecar_is_consistent(sessions: dict[str, SessionInfo]) -> None:
    info = sessions["mcap"]
    assert truth_path_for(info.log_path) == info.truth_path == info.log_path.with_name("run_mcap.truth.npz")
    t = np.load(info.truth_path, allow_pickle=False)
    assert str(t["format"]) == "virdo-est-session-truth"
    assert str(t["object"]) == "spatula"
    V0, V = t["nominal_vertices_m"], t["vertices_m"]
    n, S = V.shape[:2]
    assert n == FRAMES
    assert t["faces"].dtype == np.int32
    assert t["faces"].max() == S - 1
    np.testing.assert_allclose(t["deflection_m"], V - V0[None].astype(np.float32), atol=1e-7)
    # static frames at the start: no load, no deflection; at least one loaded frame deflects
    static = t["frame_static"]
    assert static[:3].all()
    assert not static[-1]
    np.testing.assert_array_equal(t["contact_force_N"][static], 0.0)
    assert np.abs(t["deflection_m"][static]).max() == 0.0
    assert t["frame_loaded"].sum() >= FRAMES // 2
    length = V0[:, 0].max() - V0[:, 0].min()
    assert 0.5 * 0.06 * length < t["max_deflection_m"].max() <= 0.06 * length * 1.001
    # force equilibrium: the model input u is the fixture reaction, the FEM's own reaction agrees
    f = t["contact_force_N"]
    np.testing.assert_allclose(t["reaction_N"], -f)
    np.testing.assert_allclose(t["fem_reaction_N"], -f, atol=1e-6 * np.abs(f).max())
    # moment equilibrium about the sensor origin (tool axes, nominal configuration): M_fix + (p - s) × f = 0
    T_st = t["T_sensor_tool"]
    s = np.linalg.inv(T_st)[:3, 3]
    applied = np.cross(t["contact_point_nominal_m"] - s, f)
    np.testing.assert_allclose(t["fem_reaction_moment_sensor_Nm"] + applied, 0.0, atol=1e-6)
    # the contact wrench in the sensor frame is the applied load rotated into it, torque about its origin
    R_st = T_st[:3, :3]
    cw = t["contact_wrench_sensor"]
    np.testing.assert_allclose(cw[:, :3], f @ R_st.T, atol=1e-12)
    p_s = t["contact_point_m"] @ R_st.T + T_st[:3, 3]
    np.testing.assert_allclose(cw[:, 3:], np.cross(p_s, cw[:, :3]), atol=1e-12)
    # u = -R_tool_sensor @ f_contact (docs/interfaces.md F/T convention)
    np.testing.assert_allclose(-(cw[:, :3] @ R_st), t["reaction_N"], atol=1e-12)
    # the dense truth points lie on each frame's deformed surface and cover it by area
    import open3d as o3d

    P = t["surface_points_m"]
    assert P.shape == (n, 4000, 3)
    i = int(np.argmax(t["max_deflection_m"]))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V[i]), o3d.core.Tensor(t["faces"].astype(np.uint32)))
    assert scene.compute_distance(o3d.core.Tensor(P[i])).numpy().max() < 1e-6
    tri = V0[t["faces"]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    blade = tri[:, :, 0].min(axis=1) > 0.15
    assert abs(np.mean(blade[t["sample_face"]]) - area[blade].sum() / area.sum()) < 0.03
    # the tip deflection is that of the vertex farthest along +x
    tip = int(t["tip_vertex"])
    assert V0[tip, 0] == V0[:, 0].max()
    np.testing.assert_allclose(t["tip_deflection_m"], t["deflection_m"][:, tip], atol=1e-7)


def test_static_wrench_is_bias_plus_weight_in_the_sensor_frame(sessions: dict[str, SessionInfo]) -> None:
    info = sessions["ros2"]
    msgs = _read(info.log_path)
    t = np.load(info.truth_path, allow_pickle=False)
    edges = _tf_tree(msgs)
    T_world_sensor = _chain(edges, "world", "base", "flange", "ft_sensor")
    end_static = t["frame_time_ns"][np.argmin(t["frame_static"])]  # first loaded frame
    w = np.array(
        [
            [
                m.wrench.force.x,
                m.wrench.force.y,
                m.wrench.force.z,
                m.wrench.torque.x,
                m.wrench.torque.y,
                m.wrench.torque.z,
            ]
            for _, m in msgs[WRENCH]
            if _stamp_ns(m.header) < end_static
        ]
    )
    assert len(w) > 50
    assert all(m.header.frame_id == "ft_sensor" for _, m in msgs[WRENCH])
    mass = float(t["mass_kg"])
    # the spatula's mass from its geometry (nylon, 1140 kg/m³): tens of grams
    assert 0.02 < mass < 0.1
    weight_s = T_world_sensor[:3, :3].T @ np.array([0.0, 0.0, -9.80665 * mass])
    T_st = _chain(edges, "ft_sensor", "tool")
    com_s = T_st[:3, :3] @ t["com_m"] + T_st[:3, 3]
    expected = np.concatenate([t["ft_bias_force_N"] + weight_s, t["ft_bias_torque_Nm"] + np.cross(com_s, weight_s)])
    sem = np.array([0.05] * 3 + [0.002] * 3) / np.sqrt(len(w))
    assert np.all(np.abs(w.mean(axis=0) - expected) < 5 * sem)
    assert abs(np.std(w[:, 0] - w[:, 0].mean()) / 0.05 - 1) < 0.25


def test_depth_tf_camera_info_and_truth_surface_agree(sessions: dict[str, SessionInfo]) -> None:
    """Back-projected depth (K from CameraInfo, pose from TF) lands on the table and the truth surface."""
    import open3d as o3d

    info = sessions["ros1"]
    msgs = _read(info.log_path)
    t = np.load(info.truth_path, allow_pickle=False)
    edges = _tf_tree(msgs)
    ci = msgs[INFO][0][1]
    K = np.asarray(ci.K).reshape(3, 3)
    i_frame = int(np.argmax(t["max_deflection_m"]))  # the most deflected frame
    img = msgs[DEPTH][i_frame][1]
    assert img.header.frame_id == "camera_depth_optical_frame"
    depth = np.frombuffer(img.data, np.uint16).reshape(img.height, img.width).astype(np.float64) / 1000.0
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    pts_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    T_wc = _chain(edges, "world", "camera_link", "camera_depth_optical_frame")
    pts_w = pts_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    # the table top is the plane z = 0 in the world
    table = pts_w[pts_w[:, 2] < 0.05]
    assert len(table) > 50_000
    assert abs(np.median(table[:, 2])) < 1e-3
    assert np.percentile(np.abs(table[:, 2]), 95) < 4e-3
    # points near the tool lie on the truth's deformed surface of that frame (tool frame from the TF chain)
    T_wt = _chain(edges, "world", "base", "flange", "ft_sensor", "tool")
    np.testing.assert_allclose(T_wt, t["T_world_tool"], atol=1e-9)
    pts_t = (pts_w - T_wt[:3, 3]) @ T_wt[:3, :3]
    near_blade = pts_t[(pts_t[:, 0] > 0.16) & (np.abs(pts_t[:, 1]) < 0.04) & (np.abs(pts_t[:, 2]) < 0.05)]
    assert len(near_blade) > 2000
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(t["vertices_m"][i_frame].astype(np.float32)), o3d.core.Tensor(t["faces"].astype(np.uint32))
    )
    dist = scene.compute_distance(o3d.core.Tensor(near_blade.astype(np.float32))).numpy()
    assert np.median(dist) < 1.5e-3
    assert np.percentile(dist, 90) < 4e-3
    # and not on the undeformed one: the deflection is visible in the depth
    scene0 = o3d.t.geometry.RaycastingScene()
    scene0.add_triangles(
        o3d.core.Tensor(t["nominal_vertices_m"].astype(np.float32)), o3d.core.Tensor(t["faces"].astype(np.uint32))
    )
    tip_pts = near_blade[near_blade[:, 0] > 0.22]
    d0 = scene0.compute_distance(o3d.core.Tensor(tip_pts.astype(np.float32))).numpy()
    d1 = scene.compute_distance(o3d.core.Tensor(tip_pts.astype(np.float32))).numpy()
    assert np.median(d0) > 3 * np.median(d1)


def test_determinism_by_seed(tmp_path: Path, sessions: dict[str, SessionInfo]) -> None:
    again = simulate_session(tmp_path / "again", config=_cfg(format="mcap"))
    assert again.log_path.read_bytes() == sessions["mcap"].log_path.read_bytes()
    a = np.load(again.truth_path, allow_pickle=False)
    b = np.load(sessions["mcap"].truth_path, allow_pickle=False)
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    other = simulate_session(tmp_path / "other", config=_cfg(format="mcap", seed=1))
    d1 = _read(other.log_path)[DEPTH][5][1].data
    d0 = _read(again.log_path)[DEPTH][5][1].data
    assert not np.array_equal(d0, d1)
    c = np.load(other.truth_path, allow_pickle=False)
    np.testing.assert_array_equal(c["vertices_m"], b["vertices_m"])  # the physics does not depend on the seed


def test_robustness_options(tmp_path: Path) -> None:
    base = _cfg(format="ros2", frames=20)
    cfg = replace(
        base,
        ros2_storage="mcap",
        camera=replace(base.camera, encoding="32FC1", width=160, height=120, focal_px=154.0),
        topics=replace(base.topics, depth="/rig/depth", wrench="/wrist/ft"),
        robustness=RobustnessConfig(drop_depth_fraction=0.25, jitter_ms=2.0, extra_topics=True),
    )
    info = simulate_session(tmp_path / "robust", config=cfg)
    assert sorted(q.suffix for q in info.log_path.iterdir()) == [".mcap", ".yaml"]  # rosbag2, MCAP storage
    types = _types(info.log_path)
    assert types["/rig/depth"] == "sensor_msgs/msg/Image"
    assert types["/wrist/ft"] == "geometry_msgs/msg/WrenchStamped"
    assert {"/joint_states", "/camera/color/image_raw", "/robot/status"} <= set(types)
    assert DEPTH not in types
    msgs = _read(info.log_path)
    assert len(msgs["/rig/depth"]) == 15 == info.depth_frames_written
    assert len(msgs[INFO]) == 15
    img = msgs["/rig/depth"][0][1]
    assert img.encoding == "32FC1"
    assert img.step == 4 * 160
    d = np.frombuffer(img.data, np.float32).reshape(120, 160)
    assert np.isnan(d).any()
    assert np.nanmin(d) > 0.1
    assert np.nanmax(d) < 6.0
    t = np.load(info.truth_path, allow_pickle=False)
    assert t["frame_written"].sum() == 15
    stamps = np.array([_stamp_ns(m.header) for _, m in msgs["/rig/depth"]])
    true_t = t["frame_time_ns"][t["frame_written"]]
    assert np.abs(stamps - true_t).max() <= 2_000_000
    assert np.abs(stamps - true_t).max() > 0
    ft = np.array([_stamp_ns(m.header) for _, m in msgs["/wrist/ft"]])
    assert np.all(np.diff(ft) >= 0)
    assert np.abs(ft - t["ft_time_ns"]).max() <= 2_000_000


def test_bad_input_is_a_one_line_error(tmp_path: Path, sessions: dict[str, SessionInfo]) -> None:
    with pytest.raises(SimulationError, match="already exists"):
        simulate_session(sessions["ros1"].log_path, config=_cfg(format="ros1"))
    with pytest.raises(ConfigError, match="format must be one of"):
        simulate_session(tmp_path / "x", config=_cfg(format="zip"))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="drop_depth_fraction"):
        simulate_session(tmp_path / "x", config=_cfg(robustness=RobustnessConfig(drop_depth_fraction=1.0)))
    with pytest.raises(VirdoError, match="unknown built-in tool 'banana'"):
        simulate_session(tmp_path / "x", config=_cfg(object="banana"))
    with pytest.raises(SimulationError, match="does not exist"):
        simulate_session(tmp_path / "no" / "x", config=_cfg())
    assert list(tmp_path.iterdir()) == []  # nothing half-written
    (tmp_path / "taken.bag").mkdir()  # --overwrite replaces a log file, not a folder of the log's name
    with pytest.raises(SimulationError, match="is a folder"):
        simulate_session(tmp_path / "taken.bag", config=_cfg(format="ros1", overwrite=True))
    assert [p.name for p in tmp_path.iterdir()] == ["taken.bag"]


def test_ft_calibration_prelude_turns_the_wrist_unloaded(tmp_path: Path) -> None:
    base = _cfg(format="ros1", frames=12)
    cfg = replace(
        base,
        camera=replace(base.camera, width=160, height=120, focal_px=154.0),
        rig=replace(base.rig, ft_calibration_poses=6),
    )
    info = simulate_session(tmp_path / "cal", config=cfg)
    t = np.load(info.truth_path, allow_pickle=False)
    holds = t["ft_calibration_holds_ns"]
    assert holds.shape == (6, 2)
    assert holds[-1, 1] < t["frame_time_ns"][0]
    msgs = _read(info.log_path)
    assert min(tt for tt, _ in msgs[WRENCH]) < holds[0, 0]
    edges_static = _tf_tree({"/tf_static": msgs["/tf_static"]})
    tf_dyn = [(_stamp_ns(m.transforms[0].header), _pose(m.transforms[0])) for _, m in msgs["/tf"]]
    mass = float(t["mass_kg"])
    gravity_dirs = []
    for a, b in holds:
        mid = (a + b) // 2
        T_bf = min(tf_dyn, key=lambda e: abs(e[0] - mid))[1]
        T_ws = edges_static[("world", "base")] @ T_bf @ edges_static[("flange", "ft_sensor")]
        g_s = T_ws[:3, :3].T @ np.array([0.0, 0.0, -9.80665])
        gravity_dirs.append(g_s)
        # hold the middle half of the hold: the wrist is still there
        f = np.array(
            [
                [m.wrench.force.x, m.wrench.force.y, m.wrench.force.z]
                for _, m in msgs[WRENCH]
                if a + (b - a) // 4 <= _stamp_ns(m.header) < b - (b - a) // 4
            ]
        )
        expected = t["ft_bias_force_N"] + mass * g_s
        assert np.all(np.abs(f.mean(axis=0) - expected) < 5 * 0.05 / np.sqrt(len(f)))
    # the orientations span gravity directions well enough to separate bias from payload
    assert np.linalg.matrix_rank(np.array(gravity_dirs), tol=1.0) == 3


def test_interrupted_simulation_leaves_nothing(tmp_path: Path) -> None:
    def interrupt(done: int, total: int) -> None:
        if done == 5:
            raise KeyboardInterrupt

    for fmt in ("mcap", "ros2"):
        with pytest.raises(KeyboardInterrupt):
            simulate_session(tmp_path / "cut", config=_cfg(format=fmt), progress=interrupt)
        assert list(tmp_path.iterdir()) == []


def test_cli_simulate(tmp_path: Path) -> None:
    from replay.cli import main

    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(
        main,
        [
            "simulate",
            str(out),
            "--format",
            "ros1",
            "--frames",
            "10",
            "--mesh-size",
            str(MESH),
            "--depth-encoding",
            "32FC1",
            "--topic",
            "wrench=/ft/wrench",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output
    assert (tmp_path / "cli.bag").is_file()
    assert (tmp_path / "cli.truth.npz").is_file()
    assert _types(tmp_path / "cli.bag")["/ft/wrench"] == "geometry_msgs/msg/WrenchStamped"
    again = runner.invoke(main, ["simulate", str(out), "--format", "ros1", "--frames", "10"])
    assert again.exit_code == 1
    assert "already exists" in again.output
    bad = runner.invoke(main, ["simulate", str(tmp_path / "b"), "--topic", "nope=/x"])
    assert bad.exit_code == 1
    assert "ROLE=NAME" in bad.output


def test_read_truth_checks_the_format(tmp_path: Path, sessions: dict[str, SessionInfo]) -> None:
    from replay.simulate import read_truth

    info = sessions["mcap"]
    arrays = read_truth(info.truth_path)
    with np.load(info.truth_path, allow_pickle=False) as z:
        assert list(arrays) == z.files
        np.testing.assert_array_equal(arrays["vertices_m"], z["vertices_m"])
    other = tmp_path / "other.npz"
    np.savez(other, format=np.array("something-else"), version=np.array(1))
    with pytest.raises(SimulationError, match=r"other\.npz: not a virdo-est-session-truth version 1 sidecar"):
        read_truth(other)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(SimulationError, match=r"junk\.npz: not a readable truth sidecar"):
        read_truth(junk)
