"""Memory on a long log: a simulated session of at least ``--size-gb`` (default 2 GB) replayed end to end, its
peak resident memory measured by ``/usr/bin/time -v`` (goal: < 1 GB, whatever the log's length).

The session is simulated (``virdo-est simulate``, 640×480 16UC1 depth at 30 Hz, 500 Hz wrench) as an uncompressed
ROS 1 bag by default, so its size is predictable (about 615 kB per frame: 2 GB is ~3300 frames, 110 s); the
number of frames is chosen from the target size and the file's actual size is printed. Then ``virdo-est replay``
runs over it in a fresh process under ``/usr/bin/time -v`` with the outputs asked for (``--outputs``: the annotated
log, a copy-through of every input message, by default; ``rrd`` and ``png`` too if named), and the script prints
the log's size and duration, the replay's wall time and real-time factor, and its peak RSS (and the simulator's),
with the machine. Usage::

    PYTHONPATH=. .venv/bin/python benchmarks/long_log.py [--size-gb 2] [--format ros1|mcap|ros2] \
        [--outputs mcap,json] [--keep DIR] [--model default] [--object spatula] [--tare auto|off]

It writes about 2 × the log's size to a temporary folder (``--keep DIR`` to choose it and keep the files). On a
2-core machine the simulation takes minutes and the replay ~10–20 minutes for 2 GB.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_model  # benchmarks/_machine.py

FRAME_BYTES = 640 * 480 * 2


def timed(cmd: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    """Run ``cmd`` under ``/usr/bin/time -v``: (wall s, peak RSS MB, its stderr tail). Exits on failure."""
    t = time.perf_counter()
    res = subprocess.run(["/usr/bin/time", "-v", *cmd], env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr)
    if res.returncode != 0 or m is None:
        sys.exit(f"{' '.join(cmd[:4])} failed (exit {res.returncode}):\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return wall, int(m.group(1)) / 1024.0, res.stderr


def size_of(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size-gb", type=float, default=2.0, help="smallest log size, GB (10^9 bytes)")
    ap.add_argument("--format", default="ros1", choices=["ros1", "mcap", "ros2"],
                    help="ros1: uncompressed .bag (predictable size); mcap is zstd-compressed, so it needs more frames")
    ap.add_argument("--outputs", default="mcap,json", help="replay outputs, comma-separated: mcap, rrd, json, png")
    ap.add_argument("--model", default="default")
    ap.add_argument("--object", default="spatula", help="built-in tool simulated and estimated")
    ap.add_argument("--tare", default="auto", choices=["auto", "off"])
    ap.add_argument("--keep", type=Path, help="folder for the session and outputs (kept)")
    args = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    cli = [sys.executable, "-m", "replay.cli"]
    work = args.keep or Path(tempfile.mkdtemp(prefix="long_log_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        per_frame = FRAME_BYTES * (1.0 if args.format != "mcap" else 0.6)  # zstd keeps ~60 % of noisy depth
        frames = max(30, math.ceil(args.size_gb * 1e9 / per_frame * 1.02))
        log = work / {"ros1": "long.bag", "mcap": "long.mcap", "ros2": "long"}[args.format]
        sim_wall, sim_rss, _ = timed([*cli, "simulate", str(log), "--format", args.format, "--frames", str(frames),
                                      "--object", args.object, "--overwrite"], env)
        size = size_of(log)
        print(f"log: {log.name}, {args.format}, {frames} frames ({frames / 30:.0f} s at 30 Hz), {size / 1e9:.2f} GB; "
              f"simulated in {sim_wall:.0f} s, simulator peak RSS {sim_rss:.0f} MB")
        if size < args.size_gb * 1e9:
            print(f"warning: the log is smaller than {args.size_gb} GB (rerun with a larger --size-gb)")
        outs = [o.strip() for o in args.outputs.split(",") if o.strip()]
        opts: list[str] = []
        for o in outs:
            if o not in ("mcap", "rrd", "json", "png"):
                sys.exit(f"unknown output {o!r} (expected mcap, rrd, json, png)")
            opts += [f"--{o}", str(work / f"replayed.{o}")]
        report = work / "replayed.json"
        if "json" not in outs:
            opts += ["--json", str(report)]
        wall, rss, _ = timed([*cli, "replay", str(log), "--model", args.model, "--object", args.object,
                                "--tare", args.tare, "--quiet", "--no-truth", *opts], env)
        rep = json.loads(report.read_text())
        print(f"replay ({', '.join(outs)}): {rep['frames']} frames in {wall:.0f} s "
              f"({rep['frames'] / wall:.1f} frames/s, real-time factor {rep['duration_s'] / wall:.2f}); "
              f"peak RSS {rss:.0f} MB (goal < 1024 MB): {'ok' if rss < 1024 else 'OVER'}")
        for o in outs:
            p = work / f"replayed.{o}"
            print(f"  {p.name}: {size_of(p) / 1e6:.1f} MB")
        print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs; python {sys.version.split()[0]}")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
