"""Benchmark of the estimator on partial-view sequences that move smoothly between a dataset's held-out BCs.

For each object: one sequence (``virdo_est.sequences.dataset_sequence``: nominal → test BC → test BC …, one
pinhole view with the depth sensor's noise and dropout and a gripper block hiding the handle), then, on the
same frames,

  (a) the paper's baseline: Adam, cold start c ~ N(0, 0.01²), lr 3e-2, 60 steps, no filter;
  (b) the fast solver (robust LM) cold (from the prior mean), no filter;
  (c) LM warm-started from the previous frame's estimate, no filter;
  (d) LM warm-started from the filter's prediction, + the latent Kalman filter;
  (e) (d) + the offline RTS smoother, shapes recomputed from the smoothed codes;
  (o) an oracle: c fitted (cold, tight tolerance) to 1500 noise-free points of each frame's whole true surface,
      with the same force and prior — the CD floor of any estimate of this model's c, smoothed or not.

Per variant: latency of the solve alone and of the whole step (median, p95, ms), frames/s of the solve, CD ×10³
(the paper's bidirectional Chamfer distance, normalised units, 4000 area-uniform samples on the estimated and
on the FEM ground-truth mesh), and the tip-deflection error in mm. The nominal (undeformed) shape is reported as
a reference CD. The ratios the issue asks for are printed at the end.

    .venv/bin/python benchmarks/estimator.py --model default --dataset /work/data/builtin
    .venv/bin/python benchmarks/estimator.py --model M.safetensors --dataset DS --objects spatula --frames 60

Timings: torch threads as ``--threads`` (default 2, the target laptop budget); the machine and the load average
are printed with the figures (a shared box makes latencies noisy: compare ratios from the same run).
"""

from __future__ import annotations

import os as _os

from _estimator_setup import model_dataset_objects  # benchmarks/_estimator_setup.py
from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the package does (virdo_est/__init__.py)

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np


def _sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(F), size=n, p=area / area.sum())
    b = rng.dirichlet(np.ones(3), size=n)
    return np.einsum("nj,njk->nk", b, tri[idx])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="default", help="model file, or 'default' (the shipped model)")
    ap.add_argument("--dataset", required=True, help="dataset directory (virdo-est dataset make)")
    ap.add_argument("--objects", default="all", help="comma-separated object names, or 'all'")
    ap.add_argument("--frames", type=int, default=90, help="frames per object sequence (30 Hz)")
    ap.add_argument("--bcs", type=int, default=3, help="held-out BCs visited per sequence")
    ap.add_argument("--split", choices=["test", "train"], default="test",
                    help="BCs of the sequences: the held-out ones (the figures), or training ones (to tune settings "
                    "without looking at the held-out BCs)")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="depth noise × a D435-like sensor")
    ap.add_argument("--points", type=int, default=None, help="observed points per solve (default: the Estimator's)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--process-noise", type=float, default=None, help="filter q (latent units / sqrt(s))")
    ap.add_argument("--prior", choices=["model", "dataset", "broad"], default="model",
                    help="latent prior of the LM variants: the training codes' statistics recorded in the model file "
                    "(the Estimator's default), the same recomputed from --dataset (latent_prior_from_dataset), or "
                    "N(0, 2²)")
    ap.add_argument("--prior-inflate", type=float, default=None,
                    help="with --prior model: prior std = this × the training codes' std (default: SolverConfig's)")
    ap.add_argument("--reanchor-every", type=int, default=None,
                    help="cold re-solve every N warm frames (default: SolverConfig's; 0: never on a schedule)")
    ap.add_argument("--step-tol", type=float, default=None, help="LM step_tolerance (default: LMConfig's)")
    ap.add_argument("--cost-tol", type=float, default=None, help="LM cost_tolerance (default: LMConfig's)")
    ap.add_argument("--max-iter", type=int, default=None, help="LM max_iterations (default: LMConfig's)")
    ap.add_argument("--warm-max-iter", type=int, default=-1,
                    help="LM iterations of warm-started solves (default: SolverConfig's; 0: no separate cap)")
    ap.add_argument("--noise-adapt", default=None,
                    help="SolverConfig.noise_adapt: a factor, or 'none' for the configured σ throughout")
    ap.add_argument("--skip-adam", action="store_true", help="leave out the (slow) baseline (a)")
    ap.add_argument("--skip-oracle", action="store_true",
                    help="leave out the oracle (o): c fitted to the whole noise-free true surface of each frame")
    ap.add_argument("--json", default=None, help="write the figures here as JSON")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import torch

    from virdo_est.estimator import (
        Estimator,
        EstimatorConfig,
        PointsConfig,
        SolverConfig,
        latent_prior_from_dataset,
    )
    from virdo_est.filter import FilterConfig
    from virdo_est.metrics import chamfer_distance
    from virdo_est.sequences import ViewConfig, dataset_sequence

    torch.set_num_threads(args.threads)
    model, ds, names = model_dataset_objects(args.model, args.dataset, args.objects)
    base = EstimatorConfig() if args.points is None else EstimatorConfig(points=PointsConfig(max_points=args.points))
    if args.process_noise is not None:
        base = replace(base, filter=FilterConfig(process_noise=args.process_noise))

    def variants_for(name: str) -> dict[str, EstimatorConfig]:
        lm = SolverConfig().lm  # the estimator's (Cauchy loss), not LMConfig's own defaults
        lm = replace(lm, step_tolerance=lm.step_tolerance if args.step_tol is None else args.step_tol,
                     cost_tolerance=lm.cost_tolerance if args.cost_tol is None else args.cost_tol,
                     max_iterations=lm.max_iterations if args.max_iter is None else args.max_iter)
        solver = SolverConfig(lm=lm)
        if args.reanchor_every is not None:
            solver = replace(solver, reanchor_every=args.reanchor_every or None)
        if args.noise_adapt is not None:
            solver = replace(solver, noise_adapt=None if args.noise_adapt == "none" else float(args.noise_adapt))
        if args.prior_inflate is not None:
            solver = replace(solver, prior_inflate=args.prior_inflate)
        if args.warm_max_iter >= 0:
            solver = replace(solver, warm_max_iterations=args.warm_max_iter or None)
        if args.prior == "dataset":  # the training codes' distribution (the paper's Adam keeps no prior)
            mean, std = latent_prior_from_dataset(model, ds, name)
            solver = replace(solver, prior_mean=mean, prior_std=std)
        elif args.prior == "broad":
            solver = replace(solver, prior_mean=0.0, prior_std=2.0)
        off = replace(base.filter, enabled=False)
        out = {
            "a_adam_paper": replace(base, solver=replace(solver, method="adam", warm_start="cold"), filter=off),
            "b_lm_cold": replace(base, solver=replace(solver, warm_start="cold"), filter=off),
            "c_lm_warm": replace(base, solver=replace(solver, warm_start="previous"), filter=off),
            "d_lm_filter": replace(base, solver=solver),
        }
        if args.skip_adam:
            del out["a_adam_paper"]
        return out
    rng = np.random.default_rng(args.seed)
    load0 = os.getloadavg()
    per_obj: dict[str, Any] = {}
    agg: dict[str, dict[str, list[float]]] = {}
    for name in names:
        bcs = [b.bc for b in ds.split(args.split, object=name)][: args.bcs]
        t0 = time.perf_counter()
        seq = dataset_sequence(ds, name, bcs=bcs, split=args.split, n_frames=args.frames,
                               view=ViewConfig(noise_scale=args.noise_scale), rng=rng)
        t_seq = time.perf_counter() - t0
        info = model.objects[model.object_index(name)]
        nominal_ds = np.asarray(ds.object(name).nominal()["mesh_vertices_m"], dtype=np.float64)
        # tip: the model mesh's vertex farthest from the grasp origin, and its nearest dataset vertex
        est_probe = Estimator(model, object=name)
        tip_model = est_probe.tip_vertex
        tip_ds = int(np.argmin(np.linalg.norm(nominal_ds - est_probe.nominal_m[tip_model], axis=1)))
        srng = np.random.default_rng(1)
        truth_samples = [info.to_normalised(_sample_surface(f.truth_vertices_m, f.truth_faces, 4000, srng))
                         for f in seq]
        cd_nominal = [chamfer_distance(info.to_normalised(_sample_surface(est_probe.nominal_m, est_probe.faces,
                                                                           4000, srng)), ts) for ts in truth_samples]
        results: dict[str, Any] = {"frames": len(seq), "sequence_s": t_seq,
                                   "mean_points": float(np.mean([len(f.points_m) for f in seq])),
                                   "cd_nominal_x1e3": 1e3 * float(np.mean(cd_nominal))}
        runs: dict[str, list[Any]] = {}
        step_times: dict[str, list[float]] = {}
        variants = variants_for(name)
        results["prior"] = {"source": est_probe.prior_source if args.prior == "model" else args.prior,
                            "mean": est_probe._prior_c.mean.tolist()}
        for vname, cfg in variants.items():
            est = Estimator(model, object=name, config=cfg)
            outs = []
            st = []
            for f in seq:
                t1 = time.perf_counter()
                outs.append(est.step(f.points_m, f.force_N, f.t_ns))
                st.append(time.perf_counter() - t1)
            if vname == "b_lm_cold" and not args.skip_oracle:
                # (o) the floor of any estimate of c with this model: c fitted, cold and to a tight tolerance, to
                # 1500 points of the frame's whole true surface without noise (same force, same prior)
                ocfg = replace(cfg, points=PointsConfig(max_points=1500), solver=replace(
                    cfg.solver, lm=replace(cfg.solver.lm, max_iterations=40, step_tolerance=0.1,
                                           cost_tolerance=0.05)))
                oest = Estimator(model, object=name, config=ocfg)
                orng = np.random.default_rng(5)
                runs["o_oracle_full_surface"] = [
                    oest.step(_sample_surface(f.truth_vertices_m, f.truth_faces, 1500, orng), f.force_N, f.t_ns)
                    for f in seq
                ]
                step_times["o_oracle_full_surface"] = [e.solve_time_s for e in runs["o_oracle_full_surface"]]
            runs[vname] = outs
            step_times[vname] = st
            if vname == "d_lm_filter":
                t1 = time.perf_counter()
                runs["e_lm_filter_rts"] = est.smooth()
                step_times["e_lm_filter_rts"] = [(time.perf_counter() - t1) / len(seq) + s for s in st]
        for vname, outs in runs.items():
            cds = []
            tips = []
            true_tips = []
            rest = []  # estimated tip deflection of the unloaded frames (the sequence starts at the nominal shape)
            for e, f, ts in zip(outs, seq, truth_samples, strict=True):
                es = info.to_normalised(_sample_surface(e.vertices_m, e.faces, 4000, srng))
                cds.append(chamfer_distance(es, ts))
                true_tip = f.truth_vertices_m[tip_ds] - nominal_ds[tip_ds]
                tips.append(1e3 * float(np.linalg.norm(e.tip_deflection_m - true_tip)))
                true_tips.append(1e3 * float(np.linalg.norm(true_tip)))
                if float(np.linalg.norm(np.asarray(f.force_N))) < 1e-9:
                    rest.append(1e3 * float(np.linalg.norm(e.tip_deflection_m)))
            loaded = np.array(true_tips) > 0.0
            solve = np.array([e.solve_time_s for e in outs]) * 1e3
            step = np.array(step_times[vname]) * 1e3
            r = {
                "cd_x1e3": 1e3 * float(np.mean(cds)),
                "tip_err_mm": float(np.mean(tips)),
                "tip_err_mm_p95": float(np.percentile(tips, 95)),
                "tip_true_mm": float(np.mean(true_tips)),
                "tip_err_frac": float(np.mean(np.array(tips)[loaded]) / np.mean(np.array(true_tips)[loaded]))
                if loaded.any() else float("nan"),
                "bend_at_rest_mm": float(np.mean(rest)) if rest else float("nan"),
                "solve_ms_median": float(np.median(solve)),
                "solve_ms_p95": float(np.percentile(solve, 95)),
                "solve_fps": float(1e3 / max(np.median(solve), 1e-9)),
                "step_ms_median": float(np.median(step)),
                "step_ms_p95": float(np.percentile(step, 95)),
                "iterations_mean": float(np.mean([e.iterations for e in outs])),
                "flagged": int(sum(e.flagged for e in outs)),
            }
            results[vname] = r
            for key, val in r.items():
                agg.setdefault(vname, {}).setdefault(key, []).append(float(val))
        per_obj[name] = results
        print(f"\n== {name}: {len(seq)} frames, BCs {bcs}, {results['mean_points']:.0f} points/frame, "
              f"nominal-shape CD×1e3 {results['cd_nominal_x1e3']:.3f}")
        print(f"{'variant':18s} {'CD×1e3':>8s} {'tip mm':>7s} {'tip %':>6s} {'rest mm':>7s} {'solve ms':>9s} "
              f"{'p95':>7s} {'fps':>7s} {'step ms':>8s} {'iters':>6s} {'flag':>5s}")
        for vname in runs:
            r = results[vname]
            print(f"{vname:18s} {r['cd_x1e3']:8.3f} {r['tip_err_mm']:7.2f} {100 * r['tip_err_frac']:6.1f} "
                  f"{r['bend_at_rest_mm']:7.2f} {r['solve_ms_median']:9.2f} "
                  f"{r['solve_ms_p95']:7.2f} {r['solve_fps']:7.1f} {r['step_ms_median']:8.1f} "
                  f"{r['iterations_mean']:6.2f} {r['flagged']:5d}")
    mean = {v: {k: float(np.mean(x)) for k, x in d.items()} for v, d in agg.items()}
    print(f"\n== all objects ({len(names)}), means")
    for vname, r in mean.items():
        print(f"{vname:18s} CD×1e3 {r['cd_x1e3']:.3f}  tip {r['tip_err_mm']:.2f} mm ({100 * r['tip_err_frac']:.1f} % "
              f"of {r['tip_true_mm']:.1f})  rest {r['bend_at_rest_mm']:.2f} mm  "
              f"solve {r['solve_ms_median']:.2f} ms (p95 {r['solve_ms_p95']:.2f})  {r['solve_fps']:.0f} fps  "
              f"step {r['step_ms_median']:.1f} ms")
    ratios: dict[str, float] = {}
    if "a_adam_paper" in mean:
        ratios["speedup_c_vs_a"] = mean["a_adam_paper"]["solve_ms_median"] / mean["c_lm_warm"]["solve_ms_median"]
        ratios["cd_c_over_a"] = mean["c_lm_warm"]["cd_x1e3"] / mean["a_adam_paper"]["cd_x1e3"]
    ratios["solve_fps_c"] = mean["c_lm_warm"]["solve_fps"]
    ratios["cd_e_over_c"] = mean["e_lm_filter_rts"]["cd_x1e3"] / mean["c_lm_warm"]["cd_x1e3"]
    if "o_oracle_full_surface" in mean:  # how far above the model's own floor the warm estimate is
        ratios["cd_oracle_over_c"] = mean["o_oracle_full_surface"]["cd_x1e3"] / mean["c_lm_warm"]["cd_x1e3"]
    ratios["cd_d_over_c"] = mean["d_lm_filter"]["cd_x1e3"] / mean["c_lm_warm"]["cd_x1e3"]
    print("\ntargets: (c) ≥ 20× faster than (a) at no higher CD; (c) ≥ 90 fps solve; (e) CD ≤ 0.8 × (c)")
    print("(o) is c fitted to the whole noise-free true surface: no smoother of this model's codes gets below it")
    for k, v in ratios.items():
        print(f"  {k}: {v:.3f}")
    load1 = os.getloadavg()
    machine = {"cpu": cpu_model(), "cores": os.cpu_count(), "torch_threads": args.threads,
               "torch": torch.__version__, "python": platform.python_version(),
               "loadavg_start": load0, "loadavg_end": load1, "speed_probe": speed_probe()}
    print(f"\nmachine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']} with "
          f"{args.threads} threads; load average {load0[0]:.2f} → {load1[0]:.2f}; speed probe {machine['speed_probe']}")
    if args.json:
        out = {"args": vars(args), "machine": machine, "objects": per_obj, "mean": mean, "ratios": ratios,
               "config": base.to_dict()}
        path = Path(args.json)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
