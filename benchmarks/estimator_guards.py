"""Benchmark of the estimator's guards (issue 14): accuracy, flags and per-frame cost on partial-view sequences of
a dataset's held-out BCs, clean or with bad frames mixed in, with the guards on (the defaults) and off.

Per object, one sequence (``virdo_est.sequences.dataset_sequence``, as ``benchmarks/estimator.py``); then

  --outliers F      every frame gets outlier points (F of the cloud: half a table plane 1 cm below the tool,
                    half clutter in the model's box), as fingers, table and clutter left in a crop;
  --bad-every N     every N-th frame is a bad one, in turn: 30 % outliers, the next object's cloud, a force 5×
                    the largest training reaction, an empty cloud;
  --record-range    record each object's training reactions in the model (``VirdoModel.record_force_range``
                    from the dataset's training BCs), as a model trained today does: the force check runs (the
                    sequences start unloaded, outside a loaded-only range).

Variants: ``guarded`` (EstimatorConfig()), ``unguarded`` (no trust region, envelope or fit check, Huber loss:
the estimator before issue 14, except the mesh step's caps), ``huber`` (the guards with the Huber loss), and
``noiseX`` (the guards with the residual scale X mm for every tool, ``SolverConfig.noise_m``), ``adaptX``
(``SolverConfig.noise_adapt`` X; ``adaptnone``: the configured scale throughout, the estimator before it).
Per variant: CD ×10³ (normalised, 3000 samples a side, frames not flagged and flagged alike: a flagged frame's
shape is the prediction), tip error (mm), flags by reason, the step's wall time (median / max, ms; max/median),
and the work counters (solver linearisations + mesh Newton iterations: median / max).

    .venv/bin/python benchmarks/estimator_guards.py --dataset /work/runs/builtin
    .venv/bin/python benchmarks/estimator_guards.py --dataset DS --objects spatula,pole --outliers 0.3
    .venv/bin/python benchmarks/estimator_guards.py --dataset DS --bad-every 3 --record-range

Timings: torch threads as ``--threads`` (default 1); a shared machine makes them noisy, the work counters are not.
"""

from __future__ import annotations

import os as _os

from _estimator_setup import model_dataset_objects  # benchmarks/_estimator_setup.py
from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import os
import time
from typing import Any

import numpy as np


def _sample_surface(V: np.ndarray, F: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(F), size=n, p=area / area.sum())
    b = rng.dirichlet(np.ones(3), size=n)
    return np.einsum("nj,njk->nk", b, tri[idx])


def _outliers(info: Any, pts: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    n = round(fraction / (1 - fraction) * len(pts))
    lo, hi = info.to_metres(np.full(3, -1.2)), info.to_metres(np.full(3, 1.2))
    m = n // 2
    z0 = float(pts[:, 2].min()) - 0.01 if len(pts) else 0.0
    table = np.c_[rng.uniform(lo[0], hi[0], m), rng.uniform(lo[1], hi[1], m), np.full(m, z0)]
    return np.r_[pts, table, rng.uniform(lo, hi, (n - m, 3))].astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="default")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--objects", default="all")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--bcs", type=int, default=3)
    ap.add_argument("--outliers", type=float, default=0.0, help="outlier fraction of every frame's cloud")
    ap.add_argument("--bad-every", type=int, default=0, help="every N-th frame a bad one (0: none)")
    ap.add_argument("--record-range", action="store_true", help="record the training reactions in the model")
    ap.add_argument("--variants", default="guarded,unguarded,huber")
    ap.add_argument("--mesh-codes", action="store_true",
                    help="also time the mesh step alone (shape_from_latent, cold) at codes 10–500 σ from the training "
                    "mean, with the default caps and with the former 30 + 30 iterations")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import torch

    from virdo_est.estimator import Estimator, EstimatorConfig, GuardConfig, SolverConfig
    from virdo_est.infer import LMConfig
    from virdo_est.metrics import chamfer_distance
    from virdo_est.sequences import ViewConfig, dataset_sequence

    torch.set_num_threads(args.threads)
    model, ds, names = model_dataset_objects(args.model, args.dataset, args.objects)
    if args.record_range:
        model.record_force_range({model.object_index(n): np.array([b.reaction_N for b in ds.split("train", object=n)])
                                  for n in names})
    off = GuardConfig(trust_radius=None, envelope_sigma=None, min_inlier_fraction=None)
    variants = {
        "guarded": EstimatorConfig(),
        "unguarded": EstimatorConfig(guard=off, solver=SolverConfig(lm=LMConfig())),
        "huber": EstimatorConfig(solver=SolverConfig(lm=LMConfig())),
    }
    for v in args.variants.split(","):  # noiseX: the guarded estimator with SolverConfig.noise_m = X mm
        if v.startswith("noise"):
            variants[v] = EstimatorConfig(solver=SolverConfig(noise_m=float(v[5:]) * 1e-3))
        if v.startswith("adapt"):  # adaptX: SolverConfig.noise_adapt = X ("adaptnone": the configured σ throughout)
            variants[v] = EstimatorConfig(solver=SolverConfig(noise_adapt=None if v == "adaptnone" else float(v[5:])))
    variants = {k: v for k, v in variants.items() if k in args.variants.split(",")}
    rng = np.random.default_rng(args.seed)
    seqs = {}
    for name in names:
        bcs = [b.bc for b in ds.split("test", object=name)][: args.bcs]
        seqs[name] = dataset_sequence(ds, name, bcs=bcs, split="test", n_frames=args.frames, view=ViewConfig(),
                                      rng=rng)
    load0 = os.getloadavg()
    print(f"{'object':15s} {'variant':10s} {'CD×1e3':>7s} {'tip mm':>7s} {'step ms':>8s} {'max':>6s} {'max/med':>7s} "
          f"{'work':>5s} {'max':>4s}  flags")
    worst_ratio: dict[str, list[float]] = {}
    for oi, name in enumerate(names):
        seq = seqs[name]
        info = model.objects[model.object_index(name)]
        other = seqs[names[(oi + 1) % len(names)]] if len(names) > 1 else None
        umax = info.reaction_max_N or float(np.max([np.linalg.norm(f.force_N) for f in seq]))
        frng = np.random.default_rng(1)
        inputs = []
        for i, f in enumerate(seq):
            pts, u = f.points_m, f.force_N
            if args.outliers > 0:
                pts = _outliers(info, pts, args.outliers, frng)
            if args.bad_every and i % args.bad_every == args.bad_every - 1:
                kind = (i // args.bad_every) % 4
                if kind == 0:
                    pts = _outliers(info, f.points_m, 0.3, frng)
                elif kind == 1 and other is not None:
                    pts = other[i % len(other)].points_m
                elif kind == 2:
                    n = np.linalg.norm(u)
                    u = 5 * umax * (u / n if n > 0 else np.array([0.0, 0.0, -1.0]))
                else:
                    pts = np.zeros((0, 3), np.float32)
            inputs.append((pts, u, f.t_ns))
        srng = np.random.default_rng(2)
        truth = [info.to_normalised(_sample_surface(f.truth_vertices_m, f.truth_faces, 3000, srng)) for f in seq]
        for vname, cfg in variants.items():
            est = Estimator(model, object=name, config=cfg)
            # the true tip: the dataset mesh's vertex nearest the estimator's tip vertex on the nominal shape
            nominal_ds = np.asarray(ds.object(name).nominal()["mesh_vertices_m"], dtype=np.float64)
            tip_ds = int(np.argmin(np.linalg.norm(nominal_ds - est.nominal_m[est.tip_vertex], axis=1)))
            tip_true = [f.truth_vertices_m[tip_ds] - nominal_ds[tip_ds] for f in seq]
            outs, times = [], []
            for pts, u, t in inputs:
                t0 = time.perf_counter()
                outs.append(est.step(pts, u, t))
                times.append(time.perf_counter() - t0)
            cds = [chamfer_distance(info.to_normalised(_sample_surface(e.vertices_m, e.faces, 3000, srng)), tr)
                   for e, tr in zip(outs, truth, strict=True)]
            tips = [1e3 * float(np.linalg.norm(e.tip_deflection_m - tt)) for e, tt in zip(outs, tip_true, strict=True)]
            flags: dict[str, int] = {}
            for e in outs:
                if e.flagged:
                    flags[e.status.value] = flags.get(e.status.value, 0) + 1
            work = np.array([e.iterations + e.shape_iterations for e in outs])
            st = 1e3 * np.array(times[1:])  # the first frame includes one-off set-up
            ratio = float(st.max() / np.median(st))
            worst_ratio.setdefault(vname, []).append(ratio)
            print(f"{name:15s} {vname:10s} {1e3 * np.mean(cds):7.3f} {np.mean(tips):7.2f} {np.median(st):8.1f} "
                  f"{st.max():6.0f} {ratio:7.1f} {np.median(work):5.0f} {work.max():4d}  "
                  f"{', '.join(f'{k} {v}' for k, v in sorted(flags.items())) or '-'}", flush=True)
    if args.mesh_codes:
        from virdo_est.estimator import ShapeConfig

        print(f"\nmesh step alone, cold, 6 codes per distance (σ: training-code stds): {'iterations':>10s} / ms max")
        for name in names:
            for label, shape in (("15 + 2 (default)", ShapeConfig()),
                                 ("30 + 30 (before)", ShapeConfig(max_iter=30, fallback_max_iter=30))):
                est = Estimator(model, object=name, config=EstimatorConfig(shape=shape))
                info = est.info
                if info.code_mean is None or info.code_std is None:
                    continue
                crng = np.random.default_rng(0)
                u = np.asarray(seqs[name][-1].force_N)
                cells = []
                for dist in (10, 30, 100, 500):
                    its, dts, conv = [], [], 0
                    for _ in range(6):
                        d = crng.standard_normal(len(info.code_mean))
                        c = info.code_mean + dist * np.maximum(info.code_std, 0.02) * d / np.linalg.norm(d)
                        t0 = time.perf_counter()
                        _, _, ok = est.shape_from_latent(c, u)
                        dts.append(time.perf_counter() - t0)
                        its.append(est.last_shape_iterations)
                        conv += int(ok)
                    cells.append(f"{dist}σ: {max(its)} it / {1e3 * max(dts):.0f} ms ({conv}/6 conv.)")
                print(f"  {name:15s} {label:17s} " + ", ".join(cells), flush=True)
    for vname, r in worst_ratio.items():
        print(f"{vname}: step max/median over the objects: mean {np.mean(r):.1f}, worst {np.max(r):.1f}")
    load1 = os.getloadavg()
    print(f"\nmachine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__} with {args.threads} threads; "
          f"load average {load0[0]:.2f} → {load1[0]:.2f}; speed probe {speed_probe()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
