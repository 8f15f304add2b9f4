"""``virdo-est calibrate ...`` end to end on tiny logs written here (rosbag2 + MCAP storage via rosbags)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from calibration import CalibrationFile, RigidTransform
from calibration.handeye import POSE_PAIR_COLUMNS
from replay.cli import main
from replay.sinks.rosmsg import header_dict, serialize, typestore

G = 9.80665
MASS, COM = 0.6, np.array([0.01, 0.0, 0.08])
F0, T0 = np.array([0.4, -1.1, 2.0]), np.array([0.02, 0.01, -0.03])
T_START = 1_700_000_000_000_000_000


def _vec(v: Any) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _tf(stamp: int, parent: str, child: str, T: RigidTransform) -> dict[str, Any]:
    q = T.quaternion_xyzw
    return {
        "header": header_dict(stamp, parent),
        "child_frame_id": child,
        "transform": {"translation": _vec(T.translation), "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}},
    }


def write_ft_log(path: Path, rots: Rotation, *, seed: int = 0) -> Path:
    """world -> flange (dynamic TF) -> ft_sensor (static), wrench at 100 Hz: hold each orientation 1.5 s."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    rng = np.random.default_rng(seed)
    ts = typestore(2)
    msgs: list[tuple[str, str, int, dict[str, Any]]] = []
    flange_ft = RigidTransform(Rotation.identity(), np.array([0.0, 0.0, 0.04]))
    msgs.append(
        (
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            T_START,
            {"transforms": [_tf(T_START, "flange", "ft_sensor", flange_ft)]},
        )
    )
    t = T_START
    for i in range(len(rots)):
        path_rots = [rots[i]] * 150
        if i + 1 < len(rots):
            rel = (rots[i].inv() * rots[i + 1]).as_rotvec()
            path_rots += [rots[i] * Rotation.from_rotvec(rel * k / 80) for k in range(1, 81)]
        for k, r in enumerate(path_rots):
            t += 10_000_000
            moving = k >= 150
            g_s = r.inv().apply([0.0, 0.0, -G])
            f = F0 + MASS * g_s + rng.normal(0, 0.5 if moving else 0.04, 3)
            tq = T0 + np.cross(COM, MASS * g_s) + rng.normal(0, 0.002, 3)
            if k % 2 == 0:
                pose = RigidTransform(r, np.array([0.4, 0, 0.6]))
                msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t, {"transforms": [_tf(t, "world", "flange", pose)]}))
            wrench = {"header": header_dict(t, "ft_sensor"), "wrench": {"force": _vec(f), "torque": _vec(tq)}}
            msgs.append(("/ft/wrench", "geometry_msgs/msg/WrenchStamped", t + 1000, wrench))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict[str, Any] = {}
        for topic, typ, t_ns, data in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t_ns, serialize(ts, typ, data, ros_version=2))
    return path


ROTS = Rotation.from_euler(
    "xyz", [[0, 0, 0], [180, 0, 0], [90, 0, 0], [-90, 0, 0], [0, 90, 0], [0, -90, 0], [40, 30, 0]], degrees=True
)


def test_calibrate_ft_writes_the_ft_table(tmp_path: Path) -> None:
    log = write_ft_log(tmp_path / "ft_log", ROTS)
    out = tmp_path / "calib.toml"
    # an existing table survives
    out.write_text('[crop]\nframe = "gripper"\ncenter_m = [0, 0, 0]\nhalf_extent_m = [0.1, 0.1, 0.1]\n')
    res = CliRunner().invoke(main, ["calibrate", "ft", str(log), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "7 static segments" in res.output
    doc = tomllib.loads(out.read_text())
    ft = doc["ft"]
    assert set(ft) >= {"bias_force_N", "bias_torque_Nm", "mass_kg", "com_m", "frame", "n_segments"}
    assert ft["frame"] == "ft_sensor"
    assert ft["gravity_frame"] == "world"
    assert ft["n_segments"] == 7
    assert abs(ft["mass_kg"] - MASS) / MASS < 0.01
    assert np.max(np.abs(np.array(ft["bias_force_N"]) - F0)) < 0.02
    assert np.linalg.norm(np.array(ft["com_m"]) - COM) < 0.003
    assert "crop" in doc
    assert CalibrationFile.load(out).ft is not None


def test_calibrate_ft_with_two_orientations_fails_in_one_line(tmp_path: Path) -> None:
    log = write_ft_log(tmp_path / "ft2", ROTS[:2])
    out = tmp_path / "calib.toml"
    res = CliRunner().invoke(main, ["calibrate", "ft", str(log), "--out", str(out)])
    assert res.exit_code == 1
    assert "found 2: record 4 more" in res.output
    assert "Traceback" not in res.output
    assert not out.exists()
    res = CliRunner().invoke(main, ["calibrate", "ft", str(log), "--wrench-topic", "/nope", "--out", str(out)])
    assert res.exit_code == 1
    assert "/nope" in res.output


def test_calibrate_hand_eye_from_csv(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    X = RigidTransform(Rotation.from_euler("xyz", [170, -20, 95], degrees=True), np.array([0.6, -0.4, 0.9]))
    Y = RigidTransform(Rotation.from_euler("xyz", [10, 5, -30], degrees=True), np.array([0.02, 0.01, 0.12]))
    rows = [",".join(POSE_PAIR_COLUMNS)]
    for _ in range(20):
        A = RigidTransform(
            Rotation.from_rotvec(rng.uniform(-0.6, 0.6, 3)), np.array([0.5, 0, 0.4]) + rng.uniform(-0.1, 0.1, 3)
        )
        B = X.inverse() @ A @ Y
        rows.append(
            ",".join(repr(float(v)) for v in [*A.translation, *A.quaternion_xyzw, *B.translation, *B.quaternion_xyzw])
        )
    csv = tmp_path / "pairs.csv"
    csv.write_text("\n".join(rows) + "\n")
    out = tmp_path / "calib.toml"
    res = CliRunner().invoke(main, ["calibrate", "hand-eye", str(csv), "--base-frame", "base_link",
                                    "--camera-frame", "cam", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    ex = CalibrationFile.load(out).extrinsics
    assert ex is not None
    assert (ex.parent, ex.child, ex.setup, ex.n_pairs) == ("base_link", "cam", "eye_to_hand", 20)
    assert ex.transform.distance_to(X) < 1e-6
    assert ex.transform.angle_to(X) < 1e-6


def _write_bag(path: Path, msgs: list[tuple[str, str, int, dict[str, Any]]]) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = typestore(2)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict[str, Any] = {}
        for topic, typ, t_ns, data in sorted(msgs, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t_ns, serialize(ts, typ, data, ros_version=2))
    return path


def test_calibrate_object_refines_the_pose_by_icp(tmp_path: Path, make_scene: Any) -> None:
    import open3d as o3d

    from virdo_est.model import ModelConfig, VirdoModel
    from virdo_est.model.io import save_model
    from virdo_est.model.virdo import ObjectInfo

    scene = make_scene()
    intr = scene.intrinsics
    T_table_camera = scene.T_camera_table.inverse()
    T_table_object = T_table_camera @ scene.T_camera_object
    T_gripper_object = RigidTransform(Rotation.from_euler("y", [[90.0]], degrees=True)[0], np.array([0.0, 0, 0.06]))
    T_table_gripper = T_table_object @ T_gripper_object.inverse()
    # the model's object table: the ellipsoid's nominal mesh, normalised
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=80)
    V = np.asarray(sphere.vertices) * scene.semi_axes_m
    scale = float(np.max(scene.semi_axes_m) * 1.05)
    obj = ObjectInfo("ellipsoid", np.zeros(3), scale, (V / scale).astype(np.float32),
                     np.asarray(sphere.triangles, dtype=np.int32))  # fmt: skip
    model_path = tmp_path / "m.safetensors"
    save_model(VirdoModel(ModelConfig.profile("cpu"), [obj]), model_path)
    # the log: static camera, gripper on /tf, 3 identical frames (32FC1 metres: 16UC1's 1 mm steps alone
    # would tilt this small, coarsely sampled ellipsoid by about 0.5 deg)
    depth = scene.depth_m.astype("<f4")
    K = intr.K
    msgs: list[tuple[str, str, int, dict[str, Any]]] = [
        ("/tf_static", "tf2_msgs/msg/TFMessage", T_START,
         {"transforms": [_tf(T_START, "table", "camera_optical", T_table_camera)]}),
    ]  # fmt: skip
    for i in range(3):
        t = T_START + 10_000_000 + i * 33_000_000
        for dt in (-5_000_000, 5_000_000):
            msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t + dt,
                         {"transforms": [_tf(t + dt, "table", "gripper", T_table_gripper)]}))  # fmt: skip
        msgs.append(("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", t + 6_000_000, {
            "header": header_dict(t, "camera_optical"), "height": intr.height, "width": intr.width,
            "encoding": "32FC1", "is_bigendian": False, "step": intr.width * 4, "data": depth.tobytes(),
        }))  # fmt: skip
        msgs.append(("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo", t + 6_000_001, {
            "header": header_dict(t, "camera_optical"), "height": intr.height, "width": intr.width,
            "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": K.ravel().tolist(),
            "r": np.eye(3).ravel().tolist(), "p": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }))  # fmt: skip
    log = _write_bag(tmp_path / "obj_log", msgs)
    guess = T_gripper_object @ RigidTransform.from_rotvec(np.deg2rad([2.0, -1.5, 2.5]), [0.004, -0.003, 0.003])
    start = tmp_path / "start.toml"
    from calibration import ObjectSection

    CalibrationFile(object=ObjectSection("gripper", guess, name="ellipsoid")).save(start)
    out = tmp_path / "calib.toml"
    res = CliRunner().invoke(main, ["calibrate", "object", str(log), "--model", str(model_path), "--calib",
                                    str(start), "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "from 3 unloaded frames" in res.output
    cal = CalibrationFile.load(out)
    assert cal.object is not None
    assert cal.object.parent == "gripper"
    err_m = cal.object.transform.distance_to(T_gripper_object)
    err_deg = np.rad2deg(cal.object.transform.angle_to(T_gripper_object))
    assert err_m < 1e-3, err_m
    assert err_deg < 0.5, (err_deg, err_m)
    assert err_m < guess.distance_to(T_gripper_object) / 4
    assert cal.crop is not None
    assert cal.crop.box.frame == "gripper"
    # without a starting pose or --gripper-frame: a one-line error
    res = CliRunner().invoke(main, ["calibrate", "object", str(log), "--model", str(model_path), "--out",
                                    str(tmp_path / "other.toml")])  # fmt: skip
    assert res.exit_code == 1
    assert "--gripper-frame" in res.output


def test_calibrate_hand_eye_from_a_log_with_target_detections(tmp_path: Path) -> None:
    """Eye-to-hand: base -> gripper on /tf (robot holds still at each pose, then moves); the detector publishes
    camera -> target on /tf; the camera is not connected to the robot in TF (that is what is calibrated)."""
    rng = np.random.default_rng(3)
    X = RigidTransform(Rotation.from_euler("xyz", [160, -10, 80], degrees=True), np.array([0.7, -0.3, 1.0]))
    Y = RigidTransform(Rotation.from_euler("xyz", [5, 0, -20], degrees=True), np.array([0.0, 0.02, 0.1]))
    msgs: list[tuple[str, str, int, dict[str, Any]]] = []
    t = T_START
    poses = [RigidTransform(Rotation.from_rotvec(rng.uniform(-0.6, 0.6, 3)),
                            np.array([0.5, 0, 0.4]) + rng.uniform(-0.1, 0.1, 3)) for _ in range(12)]  # fmt: skip
    for i, A in enumerate(poses):
        nxt = poses[i + 1] if i + 1 < len(poses) else A
        for k in range(80):  # 0.6 s still, then 0.2 s moving to the next pose
            t += 10_000_000
            pose = A if k < 60 else A.interpolate(nxt, (k - 59) / 20)
            msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t, {"transforms": [_tf(t, "base", "gripper", pose)]}))
            if k % 5 == 2:  # detections at 20 Hz, also while moving (those must be dropped)
                B = X.inverse() @ pose @ Y
                msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t + 1, {"transforms": [_tf(t, "camera", "target", B)]}))
    log = _write_bag(tmp_path / "he_log", msgs)
    out = tmp_path / "calib.toml"
    res = CliRunner().invoke(main, ["calibrate", "hand-eye", str(log), "--out", str(out)])
    assert res.exit_code == 0, res.output
    ex = CalibrationFile.load(out).extrinsics
    assert ex is not None
    assert (ex.parent, ex.child) == ("base", "camera")
    assert ex.n_pairs == 12  # one pair per still pose: repeats and in-motion detections dropped
    assert ex.transform.distance_to(X) < 1e-6
    res = CliRunner().invoke(main, ["calibrate", "hand-eye", str(log), "--target-frame", "tag", "--out", str(out)])
    assert res.exit_code == 1
    assert "camera -> tag" in res.output
