"""Calibration checks against a simulated session's ground truth (``virdo-est simulate`` writes both).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/virdo-est simulate /tmp/s.mcap --frames 12
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bm_calibration_sim.py /tmp/s.mcap [--no-exclude]

Per frame it prints, for the object cloud that :class:`calibration.SessionPreprocessor` cuts out (crop box
around the nominal tool + room to deflect, the clamped handle excluded unless ``--no-exclude``), the distance
of its points to the true deformed surface vertices (median / 95th percentile / max, mm), and the reaction
force ``u`` computed from the raw wrench with the *true* bias and payload against the true ``u``. Then the
median over frames, and the time per frame of the two calls.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from calibration import CalibrationFile, CropBox, CropSection, FTCalibration, PreprocessConfig, SessionPreprocessor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--no-exclude", action="store_true", help="Keep the gripper region in the crop.")
    args = ap.parse_args()
    from replay.align import frames
    from replay.simulate import truth_path_for
    from replay.sources import open_log
    from replay.topics import select_topics

    tr = np.load(truth_path_for(args.log), allow_pickle=False)
    names = [str(n) for n in tr["frame_names"]]
    tool, sensor = names[4], names[3]
    V0 = tr["nominal_vertices_m"]
    lo, hi = V0.min(0), V0.max(0)
    length = float(np.max(hi - lo))
    pad = np.array([0.01, 0.01 + 0.18 * length, 0.01 + 0.18 * length])
    box = CropBox.from_bounds(lo - pad, hi + pad, frame=tool)
    # the clamped handle: the simulator's fingers cover x in [0, fixture end]; the first 30 % is a safe bound
    grip = CropBox.from_bounds([lo[0] - 0.05, -1.0, -1.0], [lo[0] + 0.3 * length, 1.0, 1.0], frame=tool)
    cal = CalibrationFile(crop=CropSection(box, exclude=() if args.no_exclude else (grip,)))
    ft = FTCalibration(
        bias_force_N=tr["ft_bias_force_N"],
        bias_torque_Nm=tr["ft_bias_torque_Nm"],
        mass_kg=float(tr["mass_kg"]),
        com_m=tr["com_sensor_m"],
        frame=sensor,
    )
    pre = SessionPreprocessor(cal, ft=ft, config=PreprocessConfig(object_frame=tool))
    stamp_index = {int(s): i for i, s in enumerate(tr["frame_stamp_ns"])}
    med, p95, uerr, t_cloud, t_force = [], [], [], [], []
    with open_log(args.log) as src:
        for fr in frames(src, select_topics(src, warn=False)):
            pre.add_transforms(fr.transforms)
            i = stamp_index[fr.stamp_ns]
            t0 = time.perf_counter()
            oc = pre.object_cloud(fr.depth, fr.camera_info, stamp_ns=fr.stamp_ns)
            t1 = time.perf_counter()
            u = pre.reaction_force(fr.wrench, stamp_ns=fr.stamp_ns) if fr.wrench is not None else None
            t2 = time.perf_counter()
            if fr.index > 0:  # the first frame also estimates the table plane
                t_cloud.append(t1 - t0)
            t_force.append(t2 - t1)
            d, _ = cKDTree(tr["vertices_m"][i]).query(oc.points_m)
            e = float(np.linalg.norm(u - tr["reaction_N"][i])) if u is not None else float("nan")
            med.append(float(np.median(d)))
            p95.append(float(np.percentile(d, 95)))
            uerr.append(e)
            print(f"frame {i:3d}: {len(oc.points_m):5d} pts, to truth median {med[-1] * 1e3:.2f} mm, p95 "
                  f"{p95[-1] * 1e3:.2f} mm, max {d.max() * 1e3:.1f} mm; |u - u_true| {e:.3f} N "
                  f"(|u_true| {np.linalg.norm(tr['reaction_N'][i]):.2f} N)")  # fmt: skip
    print(f"median over frames: distance median {statistics.median(med) * 1e3:.2f} mm, p95 "
          f"{statistics.median(p95) * 1e3:.2f} mm, |u - u_true| {statistics.median(uerr):.3f} N "
          f"(F/T noise sigma {float(tr['ft_noise_force_N']):.3f} N per sample)")  # fmt: skip
    print(f"time per frame: object_cloud {statistics.median(t_cloud) * 1e3:.1f} ms, reaction_force "
          f"{statistics.median(t_force) * 1e3:.2f} ms; table plane {pre.table}")  # fmt: skip


if __name__ == "__main__":
    main()
