"""A user's own tool, end to end, with no hand-tuning (issue 14's figures): for two user tools of our own making
(tests/usertools.py: a wide blade whose loads all lie in one plane, a three-tined serving fork loaded in all three
directions) and the built-in spatula, as a new user would run it:

1. ``virdo-est dataset make DIR --mesh TOOL.stl --spec TOOL.toml`` (the spatula: ``--objects spatula``), timed;
2. ``virdo-est train DIR --out MODEL --profile cpu`` (``--minutes`` caps its budget), timed;
3. ``virdo-est simulate`` a session of that tool held by the gripper fingers (``--dataset DIR`` for the user tools:
   their own FEM mesh and load cases; the built-in path for the spatula), unloaded for its first second, then a
   gentle ramp over 1.2 s; the blade as a ROS 2 bag with 16UC1 depth, the fork as a ROS 1 bag with 32FC1 depth and
   the F/T sensor turned 90° about the tool axis, the spatula as MCAP;
4. ``virdo-est replay LOG --model MODEL --object-frame tool`` (``--tare auto``, no calibration file; ``--json`` and
   ``--mcap`` only to read the results back);

and prints one table: frames flagged (all, and after the tare's rest stretch; by reason below the table, from the
JSON report's ``flags``), the surface error (RMS distance of the estimated surface's points, the annotated log's
``/virdo_est/surface``, to the true deformed surface of the sidecar, mm), the same for the undeformed shape (the
model's nominal shape, i.e. assuming no deformation; and the true nominal shape), the tip-deflection error against
the true tip deflection (loaded frames; the estimate at the model vertex nearest the true tip, as replay's accuracy
block does: its own figures are printed beside, as a check), the same at each loaded frame's most deflected true
vertex ("peak": for a tool with several ends, the loaded prong's end rather than the +x tip), the bend estimated at
rest (mean estimated tip deflection over the unloaded frames), the real-time factor, and the wall time of
``dataset make`` and ``train``.

    python benchmarks/user_tools.py --out /tmp/ut            # the full run (the cpu profile's training budget)
    python benchmarks/user_tools.py --quick --out /tmp/ut    # --quick dataset and training: a smoke run
    python benchmarks/user_tools.py --minutes 15 --tools blade,fork

Every step runs the ``virdo-est`` command line in a subprocess (``python -m replay.cli``), as a user would; a step
whose output already exists in ``--out`` is run again unless ``--reuse`` (then its earlier time is not known).
The figures are also written to ``OUT/figures.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

from replay.simulate import truth_path_for

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from usertools import write_blade, write_fork

TOOLS = ("blade", "fork", "spatula")
RIGS: dict[str, list[str]] = {
    "blade": ["--format", "ros2", "--depth-encoding", "16UC1"],
    "fork": ["--format", "ros1", "--depth-encoding", "32FC1", "--sensor-roll", "90"],
    "spatula": ["--format", "mcap"],
}


def _cli(args: list[str], *, log: Path) -> float:
    """Run ``virdo-est ARGS`` (this interpreter, this checkout first on the path); its wall time, s."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t0 = time.perf_counter()
    with log.open("a") as out:
        out.write(f"$ virdo-est {' '.join(args)}\n")
        out.flush()
        r = subprocess.run([sys.executable, "-m", "replay.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                           env=env, check=False)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        tail = log.read_text().splitlines()[-15:]
        raise SystemExit(f"virdo-est {args[0]} failed (exit {r.returncode}); the end of {log}:\n" + "\n".join(tail))
    return wall


def _read_estimates(path: Path) -> dict[int, dict[str, Any]]:
    """Per log time: the estimated surface points (n, 3) and deflections (n, 3), m, and the frame's state."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from replay.sinks.mcap_sink import register_msgdefs

    ts = register_msgdefs(get_typestore(Stores.ROS2_HUMBLE if path.suffix != ".bag" else Stores.ROS1_NOETIC))
    out: dict[int, dict[str, Any]] = {}
    with AnyReader([path], default_typestore=ts) as reader:
        conns = [c for c in reader.connections if c.topic in ("/virdo_est/surface", "/virdo_est/state")]
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            rec = out.setdefault(int(t), {})
            if conn.topic == "/virdo_est/surface":
                dtype = np.dtype({"names": [f.name for f in msg.fields], "formats": ["<f4"] * len(msg.fields),
                                  "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
                pts = np.frombuffer(bytes(msg.data), dtype=dtype)
                rec["xyz"] = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
                rec["dxyz"] = np.stack([pts["dx"], pts["dy"], pts["dz"]], axis=1).astype(np.float64)
            else:
                rec["flagged"] = bool(msg.flagged)
                rec["reason"] = str(msg.reason)
    return out


def _distance_to(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of each point to a triangle mesh (open3d's raycasting scene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    d: np.ndarray = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    return d.astype(np.float64)


def figures(truth_path: Path, annotated: Path, report: dict[str, Any]) -> dict[str, Any]:
    """The table's figures of one replay (see the module docstring)."""
    from scipy.spatial import cKDTree

    est = _read_estimates(annotated)
    with np.load(truth_path, allow_pickle=False) as z:
        log_t = z["frame_log_time_ns"].astype(np.int64)
        written = z["frame_written"]
        verts = z["vertices_m"]
        faces = z["faces"]
        nominal = z["nominal_vertices_m"]
        loaded = z["frame_loaded"]
        tip = int(z["tip_vertex"])
        tip_true = z["tip_deflection_m"]
        defl_true = z["deflection_m"]
        frame_t = z["frame_time_ns"].astype(np.int64)
        ft_t0 = int(z["ft_time_ns"][0])
    # the tare's rest stretch in the truth's clock (its stop is given from the wrench stream's first sample)
    rest = report.get("tare_rest") or {}
    rest_end_ns = ft_t0 + int(1e9 * float(rest.get("stop_s", 0.0)))
    sq_est: list[np.ndarray] = []
    sq_nom: list[np.ndarray] = []
    sq_true_nom: list[np.ndarray] = []
    tip_err: list[float] = []
    tip_ref: list[float] = []
    bend_rest: list[float] = []
    flagged_after = 0
    nn: int | None = None
    nn_all: np.ndarray | None = None
    peak_err: list[float] = []
    peak_ref: list[float] = []
    frames = 0
    for i, t in enumerate(log_t):
        rec = est.get(int(t))
        if not written[i] or rec is None or "xyz" not in rec:
            continue
        frames += 1
        xyz, dxyz = rec["xyz"], rec["dxyz"]
        nom = xyz - dxyz
        sq_est.append(_distance_to(verts[i], faces, xyz) ** 2)
        sq_nom.append(_distance_to(verts[i], faces, nom) ** 2)
        sq_true_nom.append(_distance_to(verts[i], faces, nominal) ** 2)
        if nn is None:
            nn = int(cKDTree(nom).query(nominal[tip])[1])
        e_tip = dxyz[nn]
        if nn_all is None:
            nn_all = cKDTree(nom).query(nominal)[1]
        if loaded[i]:
            tip_err.append(float(np.linalg.norm(e_tip - tip_true[i])))
            tip_ref.append(float(np.linalg.norm(tip_true[i])))
            # the point that bends most (a tool with several ends: the loaded prong's, not the +x tip's)
            peak = int(np.argmax(np.linalg.norm(defl_true[i], axis=1)))
            peak_err.append(float(np.linalg.norm(dxyz[nn_all[peak]] - defl_true[i][peak])))
            peak_ref.append(float(np.linalg.norm(defl_true[i][peak])))
        else:
            bend_rest.append(float(np.linalg.norm(e_tip)))
        if rec.get("flagged") and int(frame_t[i]) > rest_end_ns:
            flagged_after += 1
    if not frames:
        raise SystemExit(f"{annotated}: no estimate matches a frame of {truth_path} by log time")

    def rms_mm(parts: list[np.ndarray]) -> float:
        return float(1e3 * np.sqrt(np.mean(np.concatenate(parts))))

    nan = float("nan")
    tip_err_mm = 1e3 * float(np.mean(tip_err)) if tip_err else nan
    tip_ref_mm = 1e3 * float(np.mean(tip_ref)) if tip_ref else nan
    out = {
        "frames": frames,
        "frames_flagged": int(report["frames_flagged"]),
        "frames_flagged_after_rest": flagged_after,
        "flags": dict(report.get("flags", {})),
        "surface_rms_mm": rms_mm(sq_est),
        "undeformed_model_rms_mm": rms_mm(sq_nom),
        "undeformed_true_rms_mm": rms_mm(sq_true_nom),
        "tip_err_mm": tip_err_mm,
        "tip_true_mm": tip_ref_mm,
        "tip_err_pct": 100.0 * tip_err_mm / tip_ref_mm if tip_ref else nan,
        "peak_err_mm": 1e3 * float(np.mean(peak_err)) if peak_err else nan,
        "peak_true_mm": 1e3 * float(np.mean(peak_ref)) if peak_ref else nan,
        "peak_err_pct": 100.0 * float(np.mean(peak_err)) / float(np.mean(peak_ref)) if peak_ref else nan,
        "bend_at_rest_mm": 1e3 * float(np.mean(bend_rest)) if bend_rest else nan,
        "realtime_factor": float(report["realtime_factor"]),
        "realtime_factor_after_start": float(report["realtime_factor_after_start"]),
        "tare": str(report.get("tare", "")),
        "report_accuracy": report.get("accuracy"),
    }
    # the same figures from replay's own accuracy block (where it has them): they must agree with the annotated
    # log's (the same frames and definitions; open3d's distances in float32)
    acc = report.get("accuracy") or {}
    pairs = {"surface_rms_mm": "surface_err_m_rms", "undeformed_model_rms_mm": "nominal_surface_err_m_rms",
             "tip_err_mm": "tip_deflection_err_m_loaded", "tip_true_mm": "tip_deflection_m_loaded",
             "bend_at_rest_mm": "bend_at_rest_m_mean"}
    out["report_minus_annotated_mm"] = {k: 1e3 * float(acc[v]) - float(out[k]) for k, v in pairs.items() if v in acc}
    return out


def run_tool(name: str, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Dataset → train → simulate → replay for one tool; its figures."""
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    log = d / "commands.log"
    data, model = d / "data", d / "model.safetensors"
    res: dict[str, Any] = {"tool": name}
    if name == "spatula":
        make = ["dataset", "make", str(data), "--objects", "spatula", "--workers", str(args.workers)]
        sim_tool: list[str] = ["--object", "spatula"]
    else:
        tool = (write_blade if name == "blade" else write_fork)(d / "tool")
        res["object"] = tool.name
        make = ["dataset", "make", str(data), "--mesh", str(tool.mesh), "--spec", str(tool.spec), "--workers",
                str(args.workers), *([] if args.blends is None else ["--blends", str(args.blends)])]
        sim_tool = ["--dataset", str(data)]
    if args.quick:
        make.append("--quick")
    if args.reuse and (data / "manifest.json").is_file():
        res["dataset_make_s"] = float("nan")
    else:
        res["dataset_make_s"] = _cli(make, log=log)
    train = ["train", str(data), "--out", str(model), "--profile", "cpu", "--no-progress"]
    if args.quick:
        train.append("--quick")
    if args.minutes is not None:
        train += ["--minutes", str(args.minutes)]
    if args.reuse and model.is_file():
        res["train_s"] = float("nan")
    else:
        res["train_s"] = _cli(train, log=log)
    session = d / "session"
    sim = ["simulate", str(session), *sim_tool, *RIGS[name], "--frames", str(args.frames), "--seed", str(args.seed),
           "--static-s", "1.0", "--ramp-s", "1.2", "--overwrite"]
    _cli(sim, log=log)
    log_path = {"ros2": session, "ros1": session.with_suffix(".bag"), "mcap": session.with_suffix(".mcap")}[
        RIGS[name][1]]
    annotated = d / ("annotated.bag" if RIGS[name][1] == "ros1" else "annotated.mcap")
    report_path = d / "report.json"
    for p in (annotated, report_path):
        p.unlink(missing_ok=True)
    _cli(["replay", str(log_path), "--model", str(model), "--object-frame", "tool", "--json", str(report_path),
          "--mcap", str(annotated), "--quiet"], log=log)
    report = json.loads(report_path.read_text())
    res.update(figures(truth_path_for(log_path), annotated, report))
    return res


def _table(rows: list[dict[str, Any]]) -> str:
    cols = [
        ("tool", "{}", "tool"),
        ("make s", "{:.0f}", "dataset_make_s"),
        ("train s", "{:.0f}", "train_s"),
        ("frames", "{}", "frames"),
        ("flagged", "{}", "frames_flagged"),
        ("after rest", "{}", "frames_flagged_after_rest"),
        ("surface mm", "{:.2f}", "surface_rms_mm"),
        ("undeformed mm", "{:.2f}", "undeformed_model_rms_mm"),
        ("true nominal mm", "{:.2f}", "undeformed_true_rms_mm"),
        ("tip err mm", "{:.2f}", "tip_err_mm"),
        ("true tip mm", "{:.2f}", "tip_true_mm"),
        ("tip err %", "{:.0f}", "tip_err_pct"),
        ("true peak mm", "{:.2f}", "peak_true_mm"),
        ("peak err %", "{:.0f}", "peak_err_pct"),
        ("bend at rest mm", "{:.2f}", "bend_at_rest_mm"),
        ("RTF", "{:.2f}", "realtime_factor"),
    ]
    cells = [[h for h, _, _ in cols]] + [[f.format(r[k]) for _, f, k in cols] for r in rows]
    widths = [max(len(c[j]) for c in cells) for j in range(len(cols))]
    lines = ["  ".join(c[j].rjust(widths[j]) for j in range(len(cols))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in rows:
        flags = ", ".join(f"{k}: {v}" for k, v in sorted(r["flags"].items())) or "none"
        lines.append(f"{r['tool']}: flags by reason: {flags}; tare: {r['tare']}")
        diff = r.get("report_minus_annotated_mm") or {}
        if diff:
            lines.append(f"{r['tool']}: replay's accuracy block minus the annotated log's figures (mm): "
                         + ", ".join(f"{k} {v:+.3f}" for k, v in diff.items()))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="Folder for the datasets, models, sessions and outputs.")
    ap.add_argument("--tools", default=",".join(TOOLS), help=f"Comma-separated, from {', '.join(TOOLS)}.")
    ap.add_argument("--quick", action="store_true", help="dataset make --quick and train --quick (a smoke run).")
    ap.add_argument("--minutes", type=float, default=None, help="train --minutes (default: the cpu profile's).")
    ap.add_argument("--frames", type=int, default=150, help="Depth frames of each session (30 Hz; >= 150).")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="dataset make --workers.")
    ap.add_argument("--blends", type=int, default=None, help="dataset make --blends (default: the command's).")
    ap.add_argument("--reuse", action="store_true", help="Keep a dataset / model already in --out.")
    args = ap.parse_args()
    tools = [t.strip() for t in args.tools.split(",") if t.strip()]
    bad = [t for t in tools if t not in TOOLS]
    if bad:
        raise SystemExit(f"--tools: unknown {', '.join(bad)} (known: {', '.join(TOOLS)})")
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, speed probe {speed_probe()}; "
          f"{'quick' if args.quick else 'full'} run, "
          f"{args.frames} frames per session, training budget "
          f"{'the profile default' if args.minutes is None else f'{args.minutes} min'}", flush=True)
    rows = []
    for t in tools:
        t0 = time.perf_counter()
        rows.append(run_tool(t, args.out, args))
        print(f"{t}: done in {time.perf_counter() - t0:.0f} s", flush=True)
    (args.out / "figures.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    print(_table(rows))
    print(f"figures: {args.out / 'figures.json'}")


if __name__ == "__main__":
    main()
