"""Read + align rate of the log sources against bare rosbags iteration, and peak memory.

Generates a ~1 GB ROS 2 bag (MCAP storage) of 640x480 16UC1 depth at 30 Hz with CameraInfo, plus
WrenchStamped at 500 Hz, once uncompressed and once with zstd chunks, in a temporary folder; then, each in
a fresh subprocess (so peak RSS is per run):

- ``bare``: rosbags ``AnyReader`` iterating the same depth + camera-info + wrench connections, deserialising
  every message and viewing each depth image as a uint16 numpy array (the floor any reader on top of rosbags
  pays);
- ``ours``: ``open_log`` -> ``select_topics`` -> ``align.frames`` (typed records: depth pixels as recorded,
  wrench interpolated at each stamp, camera info attached);
- ``ours+m``: the same, also touching ``frame.depth.depth_m`` (the float32-metres conversion, ~0.5 ms/frame).

Each reader runs ``--repeat`` times, interleaved, and the best run counts. Prints frames/s for both, their
ratio (goal >= 0.8) and the peak RSS of ``ours`` (goal < 1 GB), with the machine. Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/logs.py [--size-gb 1.0] [--keep DIR] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEPTH = "/camera/depth/image_rect_raw"
INFO = "/camera/depth/camera_info"
WRENCH = "/ft/wrench"
W, H = 640, 480
FPS = 30
FT_HZ = 500


def generate(path: Path, *, size_gb: float, zstd: bool, seed: int = 0) -> dict[str, int]:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from replay.sinks.rosmsg import header_dict, serialize, typestore

    ts = typestore(2)
    n_frames = int(size_gb * 1e9 / (W * H * 2))
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    base = 600.0 + 0.3 * xx + 0.2 * yy
    k = [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]
    t0 = 1_700_000_000_000_000_000
    frame_dt = 1_000_000_000 // FPS
    ft_dt = 1_000_000_000 // FT_HZ
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if zstd:
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    n_ft = 0
    with w:
        c_d = w.add_connection(DEPTH, "sensor_msgs/msg/Image", typestore=ts)
        c_i = w.add_connection(INFO, "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_w = w.add_connection(WRENCH, "geometry_msgs/msg/WrenchStamped", typestore=ts)
        t_ft = t0
        for i in range(n_frames):
            t = t0 + 5_000_000 + i * frame_dt
            while t_ft <= t:
                f = rng.normal(size=6)
                msg = {
                    "header": header_dict(t_ft - 500_000, "ft_sensor"),
                    "wrench": {
                        "force": dict(zip("xyz", f[:3].tolist(), strict=True)),
                        "torque": dict(zip("xyz", f[3:].tolist(), strict=True)),
                    },
                }
                w.write(c_w, t_ft, serialize(ts, "geometry_msgs/msg/WrenchStamped", msg, ros_version=2))
                t_ft += ft_dt
                n_ft += 1
            depth = (base + rng.normal(0.0, 4.0, size=(H, W))).astype("<u2")
            depth[rng.random((H, W)) < 0.02] = 0
            img = {
                "header": header_dict(t - 3_000_000, "camera_depth_optical_frame"),
                "height": H,
                "width": W,
                "encoding": "16UC1",
                "is_bigendian": False,
                "step": 2 * W,
                "data": depth.tobytes(),
            }
            w.write(c_d, t, serialize(ts, "sensor_msgs/msg/Image", img, ros_version=2))
            info = {
                "header": header_dict(t - 3_000_000, "camera_depth_optical_frame"),
                "height": H,
                "width": W,
                "distortion_model": "plumb_bob",
                "d": [0.0] * 5,
                "k": k,
                "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [*k[:3], 0.0, *k[3:6], 0.0, *k[6:], 0.0],
                "binning_x": 0,
                "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write(c_i, t + 1, serialize(ts, "sensor_msgs/msg/CameraInfo", info, ros_version=2))
    return {"frames": n_frames, "wrench": n_ft}


def measure_bare(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic in (DEPTH, INFO, WRENCH)]
        for conn, _t, raw in r.messages(connections=conns):
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == DEPTH:
                np.frombuffer(msg.data, np.uint16).reshape(msg.height, msg.width)  # type: ignore[attr-defined]
                n += 1
    return n


def measure_ours(path: Path, *, metres: bool = False) -> int:
    from replay.align import frames
    from replay.sources import open_log
    from replay.topics import select_topics

    n = 0
    with open_log(path) as log:
        al = frames(log, select_topics(log))
        for f in al:
            assert f.wrench is not None
            if metres:
                assert f.depth.depth_m.dtype == np.float32
            n += 1
        assert al.stats.wrench_missing == 0
    return n


def mesh_encode_figures(n_vertices: int = 10242, repeat: int = 5) -> str:
    """ms per frame to serialise the annotated log's SceneUpdate mesh: numpy writer vs rosbags on objects."""
    from replay.sinks import FrameOutput
    from replay.sinks.mcap_sink import SCENE_UPDATE, _Encoder
    from virdo_est.records import EstimateStatus, ShapeEstimate

    rng = np.random.default_rng(0)
    v = rng.normal(size=(n_vertices, 3)).astype(np.float32)
    est = ShapeEstimate(
        t_ns=0, status=EstimateStatus.OK, flagged=False, reason="", latent=np.zeros(4), latent_cov=np.eye(4),
        force_N=np.zeros(3), vertices_m=v, faces=rng.integers(0, n_vertices, size=(2 * n_vertices, 3)),
        deflection_m=0.01 * v, tip_deflection_m=np.zeros(3), max_deflection_m=0.0, residual=0.0, iterations=0,
    )
    out = FrameOutput(estimate=est, index=0, log_time_ns=0, stamp_ns=0, frame_id="tool")
    enc = _Encoder(2, "/virdo_est", None)
    assert enc.mesh_bytes(out) == enc._ser(SCENE_UPDATE, enc.mesh_dict(out))
    t = time.perf_counter()
    for _ in range(repeat):
        enc.mesh_bytes(out)
    fast = (time.perf_counter() - t) / repeat * 1e3
    t = time.perf_counter()
    enc._ser(SCENE_UPDATE, enc.mesh_dict(out))
    slow = (time.perf_counter() - t) * 1e3
    return f"mesh encode ({n_vertices} vertices): numpy writer {fast:.1f} ms/frame, rosbags objects {slow:.0f} ms/frame"


def child(kind: str, path: Path) -> None:

    import replay.align
    import replay.sources
    import replay.topics  # noqa: F401

    t = time.perf_counter()
    n = measure_bare(path) if kind == "bare" else measure_ours(path, metres=kind == "ours+m")
    dt = time.perf_counter() - t
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"kind": kind, "frames": n, "seconds": dt, "fps": n / dt, "peak_rss_mb": rss_mb}))


def run_child(kind: str, path: Path) -> dict[str, float]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, __file__, "--child", kind, str(path)], capture_output=True, text=True, check=True, env=env
    )
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size-gb", type=float, default=1.0, help="depth payload per log (GB)")
    ap.add_argument("--keep", type=Path, default=None, help="write the logs here and keep them")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each reader (best is reported)")
    ap.add_argument("--mesh-only", action="store_true", help="only the mesh-encoding figure")
    ap.add_argument("--child", nargs=2, metavar=("KIND", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], Path(args.child[1]))
        return
    from importlib.metadata import version

    print(
        f"machine: {platform.node()} {platform.machine()} {platform.processor() or ''} cpus={os.cpu_count()} "
        f"load={os.getloadavg()[0]:.1f} python={platform.python_version()} rosbags={version('rosbags')} "
        f"mcap={version('mcap')}"
    )
    print(mesh_encode_figures())
    if args.mesh_only:
        return
    root = args.keep or Path(tempfile.mkdtemp(prefix="virdo-est-bench-", dir="/tmp"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        for label, zstd in (("uncompressed", False), ("zstd", True)):
            path = root / f"bench_{label}"
            if not path.exists():
                t = time.perf_counter()
                counts = generate(path, size_gb=args.size_gb, zstd=zstd)
                size = sum(p.stat().st_size for p in path.iterdir()) / 1e9
                print(
                    f"{label}: wrote {counts['frames']} depth frames + {counts['wrench']} wrench samples, "
                    f"{size:.2f} GB in {time.perf_counter() - t:.1f} s"
                )
            runs: dict[str, list[dict[str, float]]] = {"bare": [], "ours": [], "ours+m": []}
            for _ in range(args.repeat):  # interleaved, best of N: the machine is shared
                for kind, results in runs.items():
                    results.append(run_child(kind, path))
            bare, ours, ours_m = (min(runs[k], key=lambda r: r["seconds"]) for k in ("bare", "ours", "ours+m"))
            assert bare["frames"] == ours["frames"], (bare, ours)
            print(
                f"{label}: bare rosbags {bare['fps']:.0f} frames/s ({bare['seconds']:.2f} s), "
                f"read+align {ours['fps']:.0f} frames/s ({ours['seconds']:.2f} s), "
                f"ratio {ours['fps'] / bare['fps']:.2f} (goal >= 0.8); peak RSS ours {ours['peak_rss_mb']:.0f} MB, "
                f"bare {bare['peak_rss_mb']:.0f} MB (goal < 1024 MB)"
            )
            print(
                f"{label}: read+align+depth_m {ours_m['fps']:.0f} frames/s, ratio {ours_m['fps'] / bare['fps']:.2f}; "
                f"peak RSS {ours_m['peak_rss_mb']:.0f} MB"
            )
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
