"""End-to-end replay benchmark: a simulated session replayed with a model, with and without RTS smoothing.

Prints, in one run: end-to-end frames/s and real-time factor, the time split by stage (read, crop, solve, mesh,
smooth, write: the estimator's wait for the writer process; writer_process: that process's own wall time,
writer_process_cpu its CPU time), the accuracy against the simulator's ground truth (``cd_mean`` ×10³ in the
normalised frame, mean and tip deflection errors in mm) for ``--smooth none`` and ``--smooth rts``, the peak RSS,
and the machine.

    python benchmarks/session.py --frames 300 --object spatula --model default [--repeat 3]

The real-time factor counts the whole replay, start-up included (imports, model, tare: a fixed cost that a 10 s
session feels and a 10 min one does not); the line after it gives the rate after the start-up.
"""

from __future__ import annotations

import os as _os

from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the package does (virdo_est/__init__.py)

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--object", default="spatula")
    ap.add_argument("--model", default="default")
    ap.add_argument("--format", default="mcap", choices=["mcap", "ros1", "ros2"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1,
                    help="replays per configuration; the one with the median wall time is reported (a shared "
                         "host's speed drifts by 10-20 %% from one run to the next)")
    ap.add_argument("--out", type=Path, default=None, help="Folder for the session and outputs (default: a temp dir).")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from replay.pipeline import ReplayOptions, replay_log
    from replay.simulate import SessionConfig, simulate_session

    out = args.out or Path(tempfile.mkdtemp(prefix="virdo-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    info = simulate_session(
        out / "session",
        config=SessionConfig(object=args.object, frames=args.frames, seed=args.seed, format=args.format,
                             overwrite=True),
    )  # fmt: skip
    sim_s = time.perf_counter() - t0
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, torch threads "
          f"{args.threads}, load average {os.getloadavg()[0]:.2f}, speed probe {speed_probe()}")
    print(f"session: {info.frames} frames of {info.object} ({info.duration_s:.1f} s), simulated in {sim_s:.1f} s, "
          f"{info.log_path}")
    for smooth, write in (("none", True), ("rts", True), ("none", False)):
        runs = []
        for _ in range(max(1, args.repeat)):
            runs.append(replay_log(
                info.log_path,
                ReplayOptions(model=args.model, object_name=args.object, smooth=smooth,  # type: ignore[arg-type]
                              rrd=out / f"replay_{smooth}.rrd" if write else None,
                              mcap=out / f"replay_{smooth}.annotated.mcap" if write else None,
                              progress=False),
            ))  # fmt: skip
        runs.sort(key=lambda r: r.wall_s)
        rep = runs[len(runs) // 2]
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in rep.stage_s.items())
        what = ".rrd + annotated .mcap" if write else "no outputs (estimation only)"
        print(f"\n--smooth {smooth}, {what}: {rep.frames} frames ({rep.frames_flagged} flagged) in "
              f"{rep.wall_s:.2f} s: {rep.fps:.1f} frames/s, {rep.realtime_factor:.2f}x real time "
              f"(evaluation against the truth {rep.evaluation_s:.1f} s, not counted)")
        print(f"  stages: {stages}")
        steady = rep.wall_s - rep.stage_s.get("start", 0.0)  # (rep.realtime_factor_after_start, for old checkouts too)
        spread = f"; the {len(runs)} runs took {', '.join(f'{r.wall_s:.2f}' for r in runs)} s" if len(runs) > 1 else ""
        print(f"  after the start-up ({rep.stage_s.get('start', 0.0):.2f} s): {rep.frames / steady:.1f} frames/s, "
              f"{rep.duration_s / steady:.2f}x real time{spread}")
        if rep.accuracy is not None:
            a = rep.accuracy
            print(f"  accuracy: cd_mean x1e3 {a['cd_mean'] * 1e3:.3f} (median {a['cd_median'] * 1e3:.3f}), "
                  f"deflection error {a['deflection_err_m_mean'] * 1e3:.2f} mm, tip deflection error "
                  f"{a['tip_deflection_err_m_mean'] * 1e3:.2f} mm (true tip deflection "
                  f"{a['tip_deflection_m_mean'] * 1e3:.1f} mm on average)")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"\npeak RSS {peak_mb:.0f} MB (simulation and the replays in one process), writer process {child_mb:.0f} MB")


if __name__ == "__main__":
    main()
