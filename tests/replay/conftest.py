"""Tiny recorded sessions written in ``tmp_path`` by two independent writers.

``make_session(kind, path, ...)`` writes the same synthetic session (depth + camera info + F/T + TF + point
cloud) with one of:

- ``"mcap_ros2"``: mcap-ros2-support's writer (dict messages, a ``.mcap`` file);
- ``"ros2_mcap"`` / ``"ros2_sqlite3"``: rosbags' rosbag2 writer (a bag directory);
- ``"ros1"``: rosbags' ROS 1 writer (a ``.bag``; ``compression="lz4"|"bz2"`` optional).

and returns a :class:`Session` with the ground truth the readers are checked against: the depth pixels in
millimetres, the stamps, K, and the analytic force/torque the F/T samples were drawn from (linear in time,
so interpolation at any stamp has an exact answer).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.sinks.rosmsg import header_dict, serialize, typestore
from virdo_est.records import EstimateStatus, ShapeEstimate

T0 = 1_700_000_000_000_000_000
FRAME_DT = 33_333_333
DEPTH_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/depth/camera_info"
COLOR_TOPIC = "/camera/color/image_raw"
WRENCH_TOPIC = "/ft/wrench"
CLOUD_TOPIC = "/camera/depth/points"
K = np.array([[50.0, 0.0, 3.5], [0.0, 52.0, 2.5], [0.0, 0.0, 1.0]])


def shape_estimate(
    vertices_m: np.ndarray, faces: np.ndarray, deflection_m: np.ndarray, latent: np.ndarray, latent_cov: np.ndarray,
    *, status: EstimateStatus = EstimateStatus.OK, flagged: bool | None = None, reason: str = "",
    residual: float = 0.0, iterations: int = 0, tip_deflection_m: np.ndarray | None = None, t_ns: int = 0,
) -> ShapeEstimate:
    """A synthetic :class:`ShapeEstimate` for the sinks' tests (force, largest deflection filled in; ``flagged``
    None: every status but ok; ``tip_deflection_m`` None: the largest vertex deflection)."""
    d = np.asarray(deflection_m, dtype=np.float64)
    norms = np.linalg.norm(d, axis=1) if len(d) else np.zeros(1)
    tip = d[int(np.argmax(norms))] if tip_deflection_m is None and len(d) else (
        np.zeros(3) if tip_deflection_m is None else tip_deflection_m)
    return ShapeEstimate(
        t_ns=t_ns, status=status, flagged=status is not EstimateStatus.OK if flagged is None else flagged,
        reason=reason, latent=latent, latent_cov=latent_cov, force_N=np.zeros(3), vertices_m=vertices_m, faces=faces,
        deflection_m=deflection_m, tip_deflection_m=np.asarray(tip, dtype=np.float64),
        max_deflection_m=float(norms.max()), residual=residual, iterations=iterations,
    )


def force_at(t_ns: int | np.ndarray) -> np.ndarray:
    """The analytic F/T force (N) at a header stamp: linear in time."""
    tau = (np.asarray(t_ns, dtype=np.int64) - T0) / 1e9  # int first: float64 ns near 1.7e18 is 256 ns coarse
    return np.stack([1.0 + 2.0 * tau, -3.0 * tau, 0.5 + 0.0 * tau], axis=-1)


def torque_at(t_ns: int | np.ndarray) -> np.ndarray:
    tau = (np.asarray(t_ns, dtype=np.int64) - T0) / 1e9  # int first: float64 ns near 1.7e18 is 256 ns coarse
    return np.stack([0.1 * tau, 0.2 + 0.0 * tau, -0.05 * tau], axis=-1)


@dataclass
class Session:
    path: Path
    kind: str
    n_frames: int
    depth_log_ns: list[int]
    depth_stamp_ns: list[int]
    depth_mm: list[np.ndarray]
    encoding: str
    wrench_log_ns: list[int]
    wrench_stamp_ns: list[int]
    cloud: list[np.ndarray]
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def topics(self) -> dict[str, str]:
        return {
            DEPTH_TOPIC: "sensor_msgs/msg/Image",
            INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
            WRENCH_TOPIC: "geometry_msgs/msg/WrenchStamped",
            "/tf": "tf2_msgs/msg/TFMessage",
            "/tf_static": "tf2_msgs/msg/TFMessage",
            CLOUD_TOPIC: "sensor_msgs/msg/PointCloud2",
        }


def _messages(
    *,
    n_frames: int,
    height: int,
    width: int,
    encoding: str,
    pad: int,
    wrench_per_frame: int,
    with_color: bool,
    with_wrench: bool,
    with_depth: bool,
    seed: int,
) -> tuple[list[tuple[str, str, int, dict[str, Any]]], Session]:
    """The session's messages as (topic, type, log_time_ns, ROS 2 dict) in log-time order, plus the truth."""
    rng = np.random.default_rng(seed)
    msgs: list[tuple[str, str, int, dict[str, Any]]] = []
    truth = Session(Path(), "", n_frames, [], [], [], encoding, [], [], [])
    static = {
        "transforms": [
            {
                "header": header_dict(T0, "world"),
                "child_frame_id": "base",
                "transform": {
                    "translation": {"x": 0.0, "y": 0.0, "z": 0.5},
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
        ]
    }
    msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0, static))
    bpp = 2 if encoding == "16UC1" else 4
    for i in range(n_frames):
        t_log = T0 + 10_000_000 + i * FRAME_DT
        t_stamp = t_log - 4_000_000
        mm = rng.integers(300, 1500, size=(height, width)).astype(np.uint16)
        mm[0, 0] = 0  # an invalid pixel
        if encoding == "16UC1":
            rowbytes = mm.astype("<u2").tobytes()
        else:
            rowbytes = (mm.astype(np.float32) / 1000.0).astype("<f4").tobytes()
        rows = [rowbytes[r * width * bpp : (r + 1) * width * bpp] + b"\xab" * pad for r in range(height)]
        if with_depth:
            msgs.append(
                (
                    DEPTH_TOPIC,
                    "sensor_msgs/msg/Image",
                    t_log,
                    {
                        "header": header_dict(t_stamp, "camera_depth_optical_frame"),
                        "height": height,
                        "width": width,
                        "encoding": encoding,
                        "is_bigendian": False,
                        "step": width * bpp + pad,
                        "data": b"".join(rows),
                    },
                )
            )
            truth.depth_log_ns.append(t_log)
            truth.depth_stamp_ns.append(t_stamp)
            truth.depth_mm.append(mm)
        if with_color:
            msgs.append(
                (
                    COLOR_TOPIC,
                    "sensor_msgs/msg/Image",
                    t_log + 1,
                    {
                        "header": header_dict(t_stamp, "camera_color_optical_frame"),
                        "height": 2,
                        "width": 2,
                        "encoding": "rgb8",
                        "is_bigendian": False,
                        "step": 6,
                        "data": bytes(12),
                    },
                )
            )
        msgs.append(
            (
                INFO_TOPIC,
                "sensor_msgs/msg/CameraInfo",
                t_log + 2,
                {
                    "header": header_dict(t_stamp, "camera_depth_optical_frame"),
                    "height": height,
                    "width": width,
                    "distortion_model": "plumb_bob",
                    "d": [0.1, -0.01, 0.0, 0.0, 0.001],
                    "k": K.ravel().tolist(),
                    "r": np.eye(3).ravel().tolist(),
                    "p": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
                    "binning_x": 0,
                    "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                },
            )
        )
        pts = rng.normal(size=(4, 3)).astype(np.float32)
        # fields in z, x, y order with 4 bytes of padding per point: readers must use the offsets
        rec = np.zeros(
            4, dtype={"names": ["z", "x", "y"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16}
        )
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        msgs.append(
            (
                CLOUD_TOPIC,
                "sensor_msgs/msg/PointCloud2",
                t_log + 3,
                {
                    "header": header_dict(t_stamp, "camera_depth_optical_frame"),
                    "height": 1,
                    "width": 4,
                    "fields": [
                        {"name": n, "offset": o, "datatype": 7, "count": 1} for n, o in (("z", 0), ("x", 4), ("y", 8))
                    ],
                    "is_bigendian": False,
                    "point_step": 16,
                    "row_step": 64,
                    "data": rec.tobytes(),
                    "is_dense": True,
                },
            )
        )
        truth.cloud.append(pts)
        msgs.append(
            (
                "/tf",
                "tf2_msgs/msg/TFMessage",
                t_log + 4,
                {
                    "transforms": [
                        {
                            "header": header_dict(t_stamp, "base"),
                            "child_frame_id": "camera_depth_optical_frame",
                            "transform": {
                                "translation": {"x": 0.1 * i, "y": 0.0, "z": 0.0},
                                "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                            },
                        }
                    ]
                },
            )
        )
    if with_wrench:
        dt = FRAME_DT // wrench_per_frame
        n_w = (n_frames + 1) * wrench_per_frame
        for j in range(n_w):
            t_log = T0 + j * dt
            t_stamp = t_log - 1_000_000
            f, tq = force_at(t_stamp), torque_at(t_stamp)
            msgs.append(
                (
                    WRENCH_TOPIC,
                    "geometry_msgs/msg/WrenchStamped",
                    t_log,
                    {
                        "header": header_dict(t_stamp, "ft_sensor"),
                        "wrench": {
                            "force": dict(zip("xyz", f.tolist(), strict=True)),
                            "torque": dict(zip("xyz", tq.tolist(), strict=True)),
                        },
                    },
                )
            )
            truth.wrench_log_ns.append(t_log)
            truth.wrench_stamp_ns.append(t_stamp)
    msgs.sort(key=lambda m: m[2])
    for topic, _typ, _t, _d in msgs:
        truth.counts[topic] = truth.counts.get(topic, 0) + 1
    return msgs, truth


def _plain(value: Any) -> Any:
    """A dict for mcap_ros2's writer: numpy -> lists, uint8 payloads stay bytes."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def write_session(
    kind: str,
    path: Path,
    *,
    n_frames: int = 5,
    height: int = 6,
    width: int = 8,
    encoding: str = "16UC1",
    pad: int = 0,
    wrench_per_frame: int = 10,
    with_color: bool = False,
    with_wrench: bool = True,
    with_depth: bool = True,
    compression: str | None = None,
    seed: int = 0,
) -> Session:
    msgs, truth = _messages(
        n_frames=n_frames,
        height=height,
        width=width,
        encoding=encoding,
        pad=pad,
        wrench_per_frame=wrench_per_frame,
        with_color=with_color,
        with_wrench=with_wrench,
        with_depth=with_depth,
        seed=seed,
    )
    truth.path, truth.kind = path, kind
    types = sorted({m[1] for m in msgs})
    if kind == "mcap_ros2":
        from mcap_ros2.writer import Writer as Ros2Writer

        ts = typestore(2)
        with path.open("wb") as f:
            w = Ros2Writer(f)
            schemas = {t: w.register_msgdef(t, ts.generate_msgdef(t, ros_version=2)[0]) for t in types}
            for topic, typ, t_ns, data in msgs:
                w.write_message(topic, schemas[typ], _plain(data), log_time=t_ns, publish_time=t_ns)
            w.finish()
    elif kind in ("ros2_mcap", "ros2_sqlite3"):
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        ts = typestore(2)
        plugin = StoragePlugin.MCAP if kind == "ros2_mcap" else StoragePlugin.SQLITE3
        with Writer2(path, version=9, storage_plugin=plugin) as w2:
            conns: dict[str, Any] = {}
            for topic, typ, t_ns, data in msgs:
                if topic not in conns:
                    conns[topic] = w2.add_connection(topic, typ, typestore=ts)
                w2.write(conns[topic], t_ns, serialize(ts, typ, data, ros_version=2))
    elif kind == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        ts = typestore(1)
        w1 = Writer1(path)
        if compression is not None:
            w1.set_compression(Writer1.CompressionFormat[compression.upper()])
        with w1:
            conns = {}
            for topic, typ, t_ns, data in msgs:
                if topic not in conns:
                    conns[topic] = w1.add_connection(topic, typ, typestore=ts)
                w1.write(conns[topic], t_ns, serialize(ts, typ, data, ros_version=1))
    else:
        raise ValueError(kind)
    return truth


SESSION_KINDS = ("mcap_ros2", "ros2_mcap", "ros2_sqlite3", "ros1")
SUFFIX = {"mcap_ros2": ".mcap", "ros2_mcap": "", "ros2_sqlite3": "", "ros1": ".bag"}


@pytest.fixture
def make_session(tmp_path: Path) -> Callable[..., Session]:
    """``make_session(kind, name="s", **options) -> Session`` written under ``tmp_path``."""

    def make(kind: str, name: str = "s", **options: Any) -> Session:
        return write_session(kind, tmp_path / f"{name}_{kind}{SUFFIX[kind]}", **options)

    return make


def rewrite_mcap(src: Path, dst: Path, **writer_kw: Any) -> None:
    """The same messages (times, sequence numbers, channel metadata) in an MCAP written with other ``mcap``
    ``Writer`` settings: no indexes, no chunks, small chunks, no summary."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as f, dst.open("wb") as g:
        r = make_reader(f)
        w = Writer(g, **writer_kw)
        w.start(profile=r.get_header().profile, library="test")
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        for schema, ch, m in r.iter_messages():
            if schema is not None and schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in cids:
                cids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sids.get(ch.schema_id, 0),
                                                 dict(ch.metadata))
            w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
