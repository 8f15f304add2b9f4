"""Byte identity of the simulator's and the annotator's outputs: sha256 digests of fixed sessions and their replays.

Runs the CLI of the checkout this script is in (``PYTHONPATH`` = the repository root) in subprocesses:

* ``simulate`` a 150-frame spatula session, seed 150, as a ROS 2 MCAP, a ROS 1 bag and a rosbag2 folder, and a
  40-frame user's tool (``tests/usertools.py``'s wide blade, ``--mesh/--spec``) as MCAP;
* ``replay --mcap`` of the MCAP session (annotated ``mcap-ros2``) and of the ROS 1 bag twice (``.bag``: the ROS 1
  bag route; ``.mcap``: the ``ros1``-profile MCAP), 40 frames each (``--max-frames``).

Every log, truth sidecar and annotated log is digested as its bytes (a rosbag2 folder: each file, by name, with its
``metadata.yaml``); nothing in them depends on the time of writing (numpy's ``savez`` stamps its zip members
1980-01-01), so two runs of the same code give the same digests.

    PYTHONPATH=$PWD python benchmarks/identity.py            # print the digests
    PYTHONPATH=$PWD python benchmarks/identity.py --check    # compare them with EXPECTED below (exit 1 if not)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

EXPECTED: dict[str, str] = {
    "simulate mcap: log": "bb146ea09b3564016c0a49ca9dc503738ab356db6a3fcbf759e3c052d68734a5",
    "simulate mcap: truth": "571c730bdf372dbd2c373a70dca598c56126d27773c5788c1714039e3f1991c3",
    "simulate ros1: log": "dddcfc9026859ed94be956405248558cd324ab39bcd036f42fb90c6966644e41",
    "simulate ros1: truth": "571c730bdf372dbd2c373a70dca598c56126d27773c5788c1714039e3f1991c3",
    "simulate ros2: log": "a862610c7c6dae10d647b79961b763ca8425105b09a0befe8c56bd43467eb654",
    "simulate ros2: truth": "571c730bdf372dbd2c373a70dca598c56126d27773c5788c1714039e3f1991c3",
    "simulate user tool: log": "54cb768fc2e4eeb0ef88a189c6915a95c7be0c36dd8f8c1ac9598484a78b65f3",
    "simulate user tool: truth": "69595a09772cf14ba9fa4fb33c30eac66619d4068ab79b7038c074107de31fe7",
    "replay mcap -> annotated mcap-ros2": "72f6566155be8c0191a2e2546821faf4b3266390858e711ff0a87eede2ff78c4",
    "replay ros1 -> annotated ros1 bag": "40c6e35c5ae4c60bd0c8c1dc157b32defec6cb6d1ad19bf2ee179099b880f2f0",
    "replay ros1 -> annotated mcap-ros1": "39661ace6ea2a65333bcfbb4dcfcdec98d5070d66512b5c696add8701c02ac0c",
}
"""The digests of the code at main e7e90ef (before issue 18's log-writer and simulate split), two runs alike, on this
machine (AMD, 2 cores; rendering and the estimator run on the CPU, so another CPU may give other digests)."""


def _file_digest(path: Path) -> str:
    if path.is_dir():
        h = hashlib.sha256()
        for p in sorted(path.rglob("*")):
            if p.is_file():
                h.update(p.relative_to(path).as_posix().encode() + b"\0")
                h.update(hashlib.sha256(p.read_bytes()).digest())
        return h.hexdigest()
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cli(*args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "replay.cli", *args]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")


def digests(work: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    sim = ("--object", "spatula", "--frames", "150", "--seed", "150")
    for fmt, name in (("mcap", "sim_mcap.mcap"), ("ros1", "sim_ros1.bag"), ("ros2", "sim_ros2")):
        log = work / name
        _cli("simulate", str(log), "--format", fmt, *sim)
        out[f"simulate {fmt}: log"] = _file_digest(log)
        stem = log.with_suffix("") if log.suffix else log
        out[f"simulate {fmt}: truth"] = _file_digest(stem.with_name(stem.name + ".truth.npz"))

    sys.path.insert(0, str(ROOT))
    from tests.usertools import write_blade

    tool = write_blade(work)
    log = work / "blade.mcap"
    _cli("simulate", str(log), "--mesh", str(tool.mesh), "--spec", str(tool.spec), "--frames", "40", "--seed", "7")
    out["simulate user tool: log"] = _file_digest(log)
    out["simulate user tool: truth"] = _file_digest(work / "blade.truth.npz")

    rep = ("--max-frames", "40", "--quiet", "--threads", "1")
    for src, dst, key in (
        ("sim_mcap.mcap", "ann_ros2.mcap", "replay mcap -> annotated mcap-ros2"),
        ("sim_ros1.bag", "ann_ros1.bag", "replay ros1 -> annotated ros1 bag"),
        ("sim_ros1.bag", "ann_ros1.mcap", "replay ros1 -> annotated mcap-ros1"),
    ):
        _cli("replay", str(work / src), "--mcap", str(work / dst), *rep)
        out[key] = _file_digest(work / dst)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="compare with the recorded digests")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="virdo-identity-") as tmp:
        got = digests(Path(tmp))
    print(json.dumps(got, indent=2))
    print(f"# {time.perf_counter() - t0:.0f} s, code at {ROOT}")
    if not args.check:
        return 0
    bad = [k for k in EXPECTED if got.get(k) != EXPECTED[k]] + [k for k in got if k not in EXPECTED]
    for k in bad:
        print(f"DIFFERS: {k}: {got.get(k)} (expected {EXPECTED.get(k)})")
    print("all digests identical" if not bad else f"{len(bad)} of {len(got)} digests differ")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
