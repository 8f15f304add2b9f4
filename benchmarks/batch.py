"""Fleet and time-sliced replay: ``virdo-est batch`` serially and on a local Ray, in one run on this machine.

1. Sessions per hour: ``--sessions`` simulated sessions of ``--session-s`` seconds (MCAP, 30 Hz camera) replayed
   by the serial engine, then by Ray with 1 and with 2 workers (a local Ray started once, ``num_cpus=2``; the
   1-worker run lets one task run at a time), each into its own OUT, ``--rrd`` written as ``batch`` does by default.
2. One long session (``--long-min`` minutes) replayed serially and in ``--slices`` time slices on Ray (each slice
   warmed up on ``--warmup-s`` before its start): wall time of each, and how close the slices' estimates are to the
   serial ones (tip deflection and latent code per frame) and to the truth (mean deflection error).

    python benchmarks/batch.py --sessions 6 --session-s 5 --long-min 1 --slices 2 [--work DIR]

The simulated sessions are kept in ``--work`` (default: a temporary folder) and reused by a later run with the
same settings. A 10-minute session is ``--long-min 10`` (18000 frames: ~20 min to simulate and ~20 min to replay
serially on one free core here).
"""

from __future__ import annotations

import os as _os

from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the package does (virdo_est/__init__.py)
_os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _simulate(path: Path, frames: int, seed: int) -> Path:
    from replay.simulate import SessionConfig, simulate_session

    log = path.with_suffix(".mcap")
    if not log.exists():
        simulate_session(path, config=SessionConfig(frames=frames, seed=seed))
    return log


def _states(path: Path) -> dict[int, Any]:
    from mcap_ros2.reader import read_ros2_messages

    return {m.ros_msg.frame_index: m.ros_msg for m in read_ros2_messages(str(path), topics=["/virdo_est/state"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--session-s", type=float, default=5.0, help="seconds per fleet session (30 frames/s)")
    ap.add_argument("--long-min", type=float, default=1.0, help="minutes of the long session (0: skip part 2)")
    ap.add_argument("--slices", type=int, default=2)
    ap.add_argument("--warmup-s", type=float, default=2.0)
    ap.add_argument("--model", default="default")
    ap.add_argument("--work", type=Path, default=None, help="folder for the sessions and outputs")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()

    import ray

    from replay.batch import BatchOptions, replay_logs, replay_sliced
    from replay.pipeline import ReplayOptions, replay_log

    work = args.work or Path(tempfile.mkdtemp(prefix="bm_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; probe {speed_probe()}")
    print(f"load average before: {os.getloadavg()}")
    figures: dict[str, Any] = {"machine": cpu_model(), "cores": os.cpu_count()}

    # ---- 1. sessions per hour ------------------------------------------------------------------------------
    frames = round(args.session_s * 30)
    fleet = work / f"fleet_{args.sessions}x{frames}"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    fleet.mkdir(exist_ok=True)
    t = time.perf_counter()
    logs = [_simulate(fleet / f"s{i:02d}", frames, seed=100 + i) for i in range(args.sessions)]
    print(f"fleet: {len(logs)} sessions of {frames} frames ({args.session_s:g} s), simulated/reused in "
          f"{time.perf_counter() - t:.0f} s")
    runs: dict[str, Any] = {}
    try:
        for label, engine, workers in (("serial", "serial", None), ("ray-1", "ray", 1), ("ray-2", "ray", 2)):
            out = work / f"out_{label}"
            res = replay_logs(logs, out, BatchOptions(model=args.model, engine=engine, workers=workers,  # type: ignore[arg-type]
                                                      progress=False))
            assert res.ok, [s.error for s in res.sessions if s.error]
            per = [s.wall_s for s in res.sessions]
            # the CPU a replay takes beside its estimator: the writer process (annotated MCAP + Rerun recording)
            writer_cpu = [float(s.report["stage_s"].get("writer_process_cpu", 0.0)) for s in res.sessions if s.report]
            runs[label] = {"wall_s": res.wall_s, "sessions_per_hour": res.sessions_per_hour,
                           "session_wall_s_mean": float(np.mean(per)), "writer_cpu_s_mean": float(np.mean(writer_cpu))}
            print(f"  {label:<7} {res.wall_s:6.1f} s  {res.sessions_per_hour:6.0f} sessions/h  "
                  f"(per session: {np.mean(per):.1f} s as its worker saw it, its writer process "
                  f"{np.mean(writer_cpu):.1f} s CPU)")
        figures["fleet"] = {"sessions": len(logs), "frames_per_session": frames, **runs}

        # ---- 2. one long session in time slices -------------------------------------------------------------
        if args.long_min > 0:
            n = round(args.long_min * 60 * 30)
            t = time.perf_counter()
            long_log = _simulate(work / f"long_{n}", n, seed=7)
            print(f"long session: {n} frames ({args.long_min:g} min), simulated/reused in "
                  f"{time.perf_counter() - t:.0f} s")
            serial_mcap = work / "long_serial.annotated.mcap"
            t = time.perf_counter()
            serial = replay_log(long_log, ReplayOptions(model=args.model, mcap=serial_mcap, rrd=work / "long.rrd",
                                                        progress=False))
            serial_wall = time.perf_counter() - t
            out = work / "out_sliced"
            out.mkdir(exist_ok=True)
            t = time.perf_counter()
            rep = replay_sliced(long_log, out, BatchOptions(model=args.model, engine="ray", workers=args.slices,
                                                            progress=False),
                                slices=args.slices, warmup_s=args.warmup_s)
            sliced_wall = time.perf_counter() - t
            a, b = _states(serial_mcap), _states(Path(rep["outputs"]["mcap"]))
            assert sorted(a) == sorted(b)
            first = rep["slices"][0]["frames"]

            def tip(m: Any) -> np.ndarray:
                return np.array([m.tip_deflection.x, m.tip_deflection.y, m.tip_deflection.z])

            later = [i for i in sorted(a) if i >= first]  # the first slice is the serial run's start, exactly
            dtip = np.array([np.linalg.norm(tip(a[i]) - tip(b[i])) for i in later]) * 1e3
            dlat = np.array([np.abs(np.asarray(a[i].latent) - np.asarray(b[i].latent)).max() for i in later])
            acc_s, acc_t = serial.accuracy or {}, rep["accuracy"] or {}
            figures["sliced"] = {
                "frames": n, "slices": args.slices, "warmup_s": args.warmup_s, "serial_wall_s": serial_wall,
                "sliced_wall_s": sliced_wall, "speedup": serial_wall / sliced_wall, "write_s": rep["write_s"],
                "tip_diff_mm_mean": float(dtip.mean()), "tip_diff_mm_p95": float(np.percentile(dtip, 95)),
                "tip_diff_mm_max": float(dtip.max()), "latent_diff_max_mean": float(dlat.mean()),
                "serial_deflection_err_mm": acc_s.get("deflection_err_m_mean", float("nan")) * 1e3,
                "sliced_deflection_err_mm": acc_t.get("deflection_err_m_mean", float("nan")) * 1e3,
                "serial_tip_err_mm": acc_s.get("tip_deflection_err_m_mean", float("nan")) * 1e3,
                "sliced_tip_err_mm": acc_t.get("tip_deflection_err_m_mean", float("nan")) * 1e3,
                "tip_deflection_mm_mean": acc_s.get("tip_deflection_m_mean", float("nan")) * 1e3,
            }
            f = figures["sliced"]
            f["slice_ready_s"] = [s["ready_s"] for s in rep["slices"]]
            f["slice_wall_s"] = [s["wall_s"] for s in rep["slices"]]
            f["serial_stage_s"] = serial.stage_s
            print(f"  serial {serial_wall:6.1f} s, {args.slices} slices on Ray {sliced_wall:6.1f} s "
                  f"({f['speedup']:.2f}x; the stitched write {f['write_s']:.1f} s of it); slices took "
                  f"{', '.join(f'{w:.1f}' for w in f['slice_wall_s'])} s, the driver had them at "
                  f"{', '.join(f'{w:.1f}' for w in f['slice_ready_s'])} s")
            print(f"  after the first slice ({len(later)} frames): tip deflection differs by "
                  f"{f['tip_diff_mm_mean']:.2f} mm on average (95th pct {f['tip_diff_mm_p95']:.2f}, max "
                  f"{f['tip_diff_mm_max']:.2f}); mean true tip deflection {f['tip_deflection_mm_mean']:.1f} mm")
            print(f"  error against the truth: deflection {f['serial_deflection_err_mm']:.3f} mm serial, "
                  f"{f['sliced_deflection_err_mm']:.3f} mm sliced; tip {f['serial_tip_err_mm']:.2f} / "
                  f"{f['sliced_tip_err_mm']:.2f} mm")
    finally:
        ray.shutdown()
    print(f"load average after: {os.getloadavg()}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
