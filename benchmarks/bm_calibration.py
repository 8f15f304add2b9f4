"""Benchmark of the per-frame calibration work: depth -> points and the object-cloud crop, 640x480.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bm_calibration.py [--repeat 30] [--json OUT.json]

Prints the machine and, for one synthetic 640x480 frame (a tilted table and a held ellipsoid, 1 mm noise),
the median wall time of:

- ``depth_to_points`` on the full frame, without and with plumb_bob distortion (the ray table is cached), and
  the baseline in the same run: Open3D's ``PointCloud.create_from_depth_image`` on the same image (ratio);
- ``crop_object_cloud`` (ROI -> back-project -> box -> table half-space -> 3 mm voxel -> statistical
  outliers), against the naive full-frame order (back-project all -> crop -> voxel -> outliers) as baseline;
- the table-plane RANSAC (once per session) and a hand-eye solve on 30 pose pairs;
- the hand-eye accuracy over ``--handeye-trials`` random problems (median / max error of the transform).

The issue's target: depth -> points at 640x480 in < 10 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_model  # benchmarks/_machine.py
from scipy.spatial.transform import Rotation

from calibration import (
    CropBox,
    CropConfig,
    Intrinsics,
    RigidTransform,
    calibrate_hand_eye,
    crop_object_cloud,
    depth_to_points,
    estimate_table_plane,
)


def machine() -> dict[str, Any]:
    return {
        "cpu": cpu_model(),
        "cores_visible": os.cpu_count(),
        "omp_threads": os.environ.get("OMP_NUM_THREADS", "unset"),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def timeit(fn: Callable[[], Any], repeat: int) -> float:
    fn()  # warm-up (caches, lazy imports)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def scene(intr: Intrinsics, rng: np.random.Generator) -> tuple[np.ndarray, RigidTransform, np.ndarray]:
    """Depth (H, W) float32 m of a table 0.8 m away (tilted 20 deg) and an ellipsoid; T_camera_object; axes."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1).reshape(-1, 3)
    T_table_cam = RigidTransform(Rotation.from_euler("x", [[200.0]], degrees=True)[0], np.array([0, -0.25, 0.8]))
    T_cam_table = T_table_cam.inverse()
    n, p0 = T_cam_table.apply_vectors([0.0, 0.0, 1.0]), T_cam_table.translation
    t_table = (p0 @ n) / (rays @ n)
    t_table[t_table <= 0] = np.inf
    axes = np.array([0.08, 0.04, 0.03])
    T_cam_obj = T_cam_table @ RigidTransform(
        Rotation.from_euler("zyx", [[30.0, 10.0, 5.0]], degrees=True)[0], np.array([0.02, 0.03, 0.25])
    )
    inv = T_cam_obj.inverse()
    o, d = inv.translation / axes, inv.apply_vectors(rays) / axes
    a, b, c = np.sum(d * d, 1), 2 * d @ o, o @ o - 1
    disc = b * b - 4 * a * c
    t_obj = np.full(len(rays), np.inf)
    ok = disc >= 0
    t_obj[ok] = (-b[ok] - np.sqrt(disc[ok])) / (2 * a[ok])
    depth = np.minimum(t_table, t_obj).reshape(intr.height, intr.width)
    depth = depth + rng.normal(0, 0.001, depth.shape)
    depth[rng.random(depth.shape) < 0.02] = np.nan
    return depth.astype(np.float32), T_cam_obj, axes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--handeye-trials", type=int, default=20, help="Monte-Carlo trials of the hand-eye accuracy.")
    args = ap.parse_args()
    import open3d as o3d

    rng = np.random.default_rng(0)
    intr = Intrinsics(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5, frame_id="cam")
    intr_d = Intrinsics(**{**intr.__dict__, "D": (0.1, -0.05, 0.001, -0.001, 0.0)})
    depth, T_cam_obj, axes = scene(intr, rng)
    mm = np.nan_to_num(depth * 1000, nan=0).astype(np.uint16)
    out: dict[str, Any] = {"machine": machine(), "valid_pixels": int(np.isfinite(depth).sum())}

    o3d_intr = o3d.camera.PinholeCameraIntrinsic(640, 480, intr.fx, intr.fy, intr.cx, intr.cy)
    o3d_img = o3d.geometry.Image(mm)
    out["depth_to_points_ms"] = timeit(lambda: depth_to_points(depth, intr), args.repeat)
    out["depth_to_points_uint16_ms"] = timeit(lambda: depth_to_points(mm, intr), args.repeat)
    out["depth_to_points_plumb_bob_ms"] = timeit(lambda: depth_to_points(depth, intr_d), args.repeat)
    out["baseline_open3d_create_from_depth_image_ms"] = timeit(
        lambda: o3d.geometry.PointCloud.create_from_depth_image(o3d_img, o3d_intr, depth_scale=1000.0),
        args.repeat,
    )
    out["ratio_ours_vs_open3d"] = out["depth_to_points_ms"] / out["baseline_open3d_create_from_depth_image_ms"]

    t0 = time.perf_counter()
    table = estimate_table_plane(depth_to_points(depth, intr).points)
    out["table_plane_once_ms"] = (time.perf_counter() - t0) * 1e3
    box = CropBox(np.zeros(3), axes + 0.02, frame="object")
    cfg = CropConfig()
    cloud = crop_object_cloud(depth, intr, T_camera_box=T_cam_obj, box=box, table=table, config=cfg)
    out["crop_points_out"] = len(cloud.points_m)
    out["crop_roi_pixels"] = (cloud.roi.u1 - cloud.roi.u0) * (cloud.roi.v1 - cloud.roi.v0)
    out["crop_object_cloud_ms"] = timeit(
        lambda: crop_object_cloud(depth, intr, T_camera_box=T_cam_obj, box=box, table=table, config=cfg),
        args.repeat,
    )

    def naive() -> None:
        P = depth_to_points(depth, intr).points
        Pb = T_cam_obj.inverse().apply(P)
        keep = box.contains(Pb) & (table.signed_distance(P) > cfg.table_margin_m)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Pb[keep])).voxel_down_sample(cfg.voxel_m)
        pc.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std_ratio)

    out["baseline_full_frame_crop_ms"] = timeit(naive, max(5, args.repeat // 3))
    out["ratio_crop_vs_full_frame"] = out["crop_object_cloud_ms"] / out["baseline_full_frame_crop_ms"]

    A, B = [], []
    X = RigidTransform(Rotation.from_euler("xyz", [170, -20, 95], degrees=True), np.array([0.6, -0.4, 0.9]))
    Y = RigidTransform(Rotation.from_euler("xyz", [10, 5, -30], degrees=True), np.array([0.02, 0.01, 0.12]))
    for _ in range(30):
        a = RigidTransform(
            Rotation.from_rotvec(rng.uniform(-0.6, 0.6, 3)), rng.uniform(-0.1, 0.1, 3) + np.array([0.5, 0, 0.4])
        )
        A.append(a)
        B.append(X.inverse() @ a @ Y)
    out["hand_eye_30_pairs_ms"] = timeit(lambda: calibrate_hand_eye(A, B), 5)

    # hand-eye accuracy: 30 pose pairs, +-35 deg / +-12 cm; FK noise 0.01 deg / 0.05 mm, target 0.05 deg / 0.2 mm
    for setup in ("eye_in_hand", "eye_to_hand"):
        errs = []
        for trial in range(args.handeye_trials):
            r = np.random.default_rng(100 + trial)
            X = RigidTransform(Rotation.random(random_state=r), r.uniform(-0.5, 0.5, 3))
            Y = RigidTransform(Rotation.random(random_state=r), r.uniform(-0.5, 0.5, 3))
            A, B = [], []
            for _ in range(30):
                a = RigidTransform(Rotation.from_rotvec(r.uniform(-1, 1, 3) * np.deg2rad(35)),
                                   np.array([0.5, 0.0, 0.4]) + r.uniform(-0.12, 0.12, 3))  # fmt: skip
                b = X.inverse() @ (a.inverse() if setup == "eye_in_hand" else a) @ Y
                a = RigidTransform(Rotation.from_rotvec(r.normal(0, np.deg2rad(0.01), 3)) * a.rotation,
                                   a.translation + r.normal(0, 0.05e-3, 3))  # fmt: skip
                b = RigidTransform(Rotation.from_rotvec(r.normal(0, np.deg2rad(0.05), 3)) * b.rotation,
                                   b.translation + r.normal(0, 0.2e-3, 3))  # fmt: skip
                A.append(a)
                B.append(b)
            res = calibrate_hand_eye(A, B, setup=setup)
            errs.append((np.rad2deg(res.transform.angle_to(X)), res.transform.distance_to(X) * 1e3))
        e = np.array(errs)
        out[f"hand_eye_{setup}_deg_median_max"] = f"{np.median(e[:, 0]):.4f} / {e[:, 0].max():.4f}"
        out[f"hand_eye_{setup}_mm_median_max"] = f"{np.median(e[:, 1]):.3f} / {e[:, 1].max():.3f}"

    width = max(len(k) for k in out)
    for k, v in out.items():
        click_v = f"{v:.3f}" if isinstance(v, float) else str(v)
        print(f"{k:<{width}}  {click_v}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
