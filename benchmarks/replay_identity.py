"""Digests of the replay's outputs on a fixed simulated session: run it before and after a refactor, compare.

Simulates one session (``virdo-est simulate``, spatula, MCAP and ROS 1 bag, ``--seed 0``) and replays it through
the command line in fresh processes (the CLI's own thread settings), then prints the sha256 of

- the simulated logs and truth sidecar,
- the annotated MCAP of ``--smooth none`` and of ``--smooth rts`` (no truth),
- the annotated ROS 1 bag of the ``.bag`` session,
- the annotated MCAP and the JSON report of a replay with ``--truth`` (the accuracy figures),
- each JSON report without its wall-time fields (``wall_s``, ``fps``, ``realtime_factor*``, ``stage_s``,
  ``evaluation_s``) and with the output folder written as ``OUT``.

The Rerun recording is not digested: an ``.rrd`` embeds the recording's start time and store ids, so two runs of
the same code differ (``--rrd-check`` writes one in each of two runs and says whether they match).

    python benchmarks/replay_identity.py [--frames 150] [--root CHECKOUT] [--out DIR]

``--root``: the checkout whose ``replay`` / ``virdo_est`` run (default: the one holding this script), so one copy
of the script can digest another checkout (a base commit's worktree).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

WALL_FIELDS = ("wall_s", "fps", "realtime_factor", "realtime_factor_after_start", "stage_s", "evaluation_s")


def sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def report_digest(path: Path, out: Path) -> str:
    """sha256 of the JSON report without its wall-time fields, the output folder written as ``OUT``."""
    d = json.loads(path.read_text())
    for k in WALL_FIELDS:
        d.pop(k, None)
    text = json.dumps(d, sort_keys=True).replace(str(out), "OUT")
    return hashlib.sha256(text.encode()).hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp dir)")
    ap.add_argument("--rrd-check", action="store_true", help="also write an .rrd twice and compare them")
    args = ap.parse_args()
    out = (args.out or Path(tempfile.mkdtemp(prefix="virdo-identity-"))).resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(args.root.resolve())}

    def cli(*argv: str) -> None:
        cmd = [sys.executable, "-m", "replay.cli", *argv]
        done = subprocess.run(cmd, env=env, cwd=out, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(argv[:2])} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")

    sim = ("--frames", str(args.frames), "--seed", "0", "--object", "spatula")
    cli("simulate", str(out / "s"), *sim, "--format", "mcap", "--overwrite")
    cli("simulate", str(out / "b"), *sim, "--format", "ros1", "--overwrite")
    rows: list[tuple[str, str]] = [("sim s.mcap", sha(out / "s.mcap")), ("sim s.truth.npz", sha(out / "s.truth.npz")),
                                   ("sim b.bag", sha(out / "b.bag"))]
    runs = {
        "none": ("s.mcap", "a_none.mcap", ["--smooth", "none", "--no-truth"]),
        "rts": ("s.mcap", "a_rts.mcap", ["--smooth", "rts", "--no-truth"]),
        "ros1": ("b.bag", "a_ros1.bag", ["--smooth", "none", "--no-truth"]),
        "truth": ("s.mcap", "a_truth.mcap", ["--smooth", "none", "--truth", str(out / "s.truth.npz")]),
    }
    for name, (log, ann, extra) in runs.items():
        cli("replay", str(out / log), "--object", "spatula", "--mcap", str(out / ann), "--json",
            str(out / f"r_{name}.json"), "--quiet",
            *extra)
        rows.append((f"{name}: {ann}", sha(out / ann)))
        rows.append((f"{name}: report (no wall times)", report_digest(out / f"r_{name}.json", out)))
    for label, digest in rows:
        print(f"{digest}  {label}")
    if args.rrd_check:
        for i in (1, 2):
            cli("replay", str(out / "s.mcap"), "--object", "spatula", "--rrd", str(out / f"v{i}.rrd"), "--no-truth",
                "--quiet", "--max-frames", "10")
        same = sha(out / "v1.rrd") == sha(out / "v2.rrd")
        print(f"rrd: two runs of the same code {'match' if same else 'differ'} (not digested)")
    print(f"(outputs in {out})")


if __name__ == "__main__":
    main()
