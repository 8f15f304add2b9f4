"""Where a replay's tip error comes from: the estimator re-run on the replay's own inputs, one thing changed at a time.

Replays LOG with MODEL (``--object-frame tool``, the defaults otherwise), keeping each frame's cropped cloud, the
force the estimator used and the stamp (``ReplayOptions.on_frame``); then runs a fresh :class:`Estimator` over those
inputs with each variant and prints the tip-deflection error against the simulated session's truth sidecar (loaded
frames; the model vertex nearest the true tip, as ``benchmarks/user_tools.py`` and replay's accuracy block define
it), the LM iterations per frame and the estimation time (one torch thread):

- ``default``: the replay's own settings (its figure must equal the replay's);
- ``tol 4/2``, ``tol 1.0/0.5``, ``tol 0.1/0.05``: LM step / cost tolerances (``SolverConfig.lm``; the default is
  0.1 / 0.05 since 2026-12-24, 4 / 2 before);
- ``true force``: the sidecar's fixture reaction instead of the F/T-derived force;
- ``whole surface``: 300 noise-free points of the frame's whole true surface instead of the crop;
- ``both``: the true force and the whole surface;
- ``cold`` (every frame solved cold), ``no filter``, and both with the tight tolerance;
- ``noise_adapt 2`` (floor 0.02, 0.1, 0.25): the points weighed by the stream's fitted residual scale
  (``SolverConfig.noise_adapt``, ``noise_floor_rel``).

    python benchmarks/solve_variants.py --model OUT/fork/model.safetensors --log OUT/fork/session.bag
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

from replay.simulate import truth_path_for


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--log", type=Path, required=True, help="A simulated session (its .truth.npz beside it).")
    args = ap.parse_args()

    import torch

    from replay.options import ReplayOptions
    from replay.session import ReplaySession
    from virdo_est.estimator import Estimator, EstimatorConfig
    from virdo_est.model.io import load_model

    print(f"machine: {cpu_model()}, speed probe {speed_probe()}")
    frames: list[tuple[np.ndarray, np.ndarray | None, int]] = []

    def keep(out: Any) -> None:
        cloud = np.zeros((0, 3)) if out.cloud_m is None else np.asarray(out.cloud_m)
        force = None if out.estimate.force_N is None else np.asarray(out.estimate.force_N, np.float64)
        frames.append((cloud, force, int(out.stamp_ns)))

    rep = ReplaySession(args.log, ReplayOptions(model=str(args.model), object_frame="tool", progress=False,
                                                on_frame=keep)).run()
    torch.set_num_threads(1)
    with np.load(truth_path_for(args.log), allow_pickle=False) as z:
        index = {int(s): i for i, s in enumerate(z["frame_stamp_ns"])}
        name, tip = str(z["object"]), int(z["tip_vertex"])
        nominal_true, defl = z["nominal_vertices_m"], z["deflection_m"]
        loaded, u_true, surface = z["frame_loaded"], z["reaction_N"], z["surface_points_m"]
    model = load_model(args.model)
    base = EstimatorConfig()

    def run(cfg: EstimatorConfig, *, true_force: bool = False, whole: bool = False) -> str:
        rng = np.random.default_rng(0)  # every variant draws the same whole-surface points
        est = Estimator(model, object=name, config=cfg)
        nn = int(np.argmin(np.linalg.norm(est.nominal_m - nominal_true[tip], axis=1)))
        err, ref, iters = [], [], 0
        t0 = time.perf_counter()
        for cloud, force, stamp in frames:
            i = index[stamp]
            pts = surface[i][rng.choice(len(surface[i]), 300, replace=False)] if whole else cloud
            e = est.step(pts, u_true[i] if true_force else force, stamp)
            iters += e.iterations
            if loaded[i]:
                d = np.asarray(e.vertices_m) - est.nominal_m
                err.append(float(np.linalg.norm(d[nn] - defl[i][tip])))
                ref.append(float(np.linalg.norm(defl[i][tip])))
        wall = time.perf_counter() - t0
        return (f"tip error {100 * np.mean(err) / np.mean(ref):5.1f} %   LM iterations/frame {iters / len(frames):.2f}"
                f"   {wall:.2f} s")

    def tol(step: float, cost: float) -> EstimatorConfig:
        return replace(base, solver=replace(base.solver, lm=replace(base.solver.lm, step_tolerance=step,
                                                                      cost_tolerance=cost)))

    def cold(cfg: EstimatorConfig, *, no_filter: bool = False) -> EstimatorConfig:
        cfg = replace(cfg, solver=replace(cfg.solver, warm_start="cold"))
        return replace(cfg, filter=replace(cfg.filter, enabled=False)) if no_filter else cfg

    def adapt(floor: float) -> EstimatorConfig:
        return replace(base, solver=replace(base.solver, noise_adapt=2.0, noise_floor_rel=floor))

    acc = rep.accuracy or {}
    print(f"{args.log}: {len(frames)} frames; the replay's tip error "
          f"{100 * float(acc.get('tip_deflection_err_frac', float('nan'))):.1f} %")
    for label, cfg, kw in [("default", base, {}), ("tol 4/2", tol(4.0, 2.0), {}), ("tol 1.0/0.5", tol(1.0, 0.5), {}),
                           ("tol 0.1/0.05", tol(0.1, 0.05), {}), ("true force", base, {"true_force": True}),
                           ("whole surface", base, {"whole": True}),
                           ("both", base, {"true_force": True, "whole": True}),
                           ("cold", cold(base), {}), ("cold, no filter", cold(base, no_filter=True), {}),
                           ("cold, no filter, tol 0.1/0.05", cold(tol(0.1, 0.05), no_filter=True), {}),
                           ("no filter", replace(base, filter=replace(base.filter, enabled=False)), {}),
                           ("noise_adapt 2", adapt(0.02), {}), ("noise_adapt 2, floor 0.1", adapt(0.1), {}),
                           ("noise_adapt 2, floor 0.25", adapt(0.25), {})]:
        print(f"  {label:<30} {run(cfg, **kw)}")


if __name__ == "__main__":
    main()
