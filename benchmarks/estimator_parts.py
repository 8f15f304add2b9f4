"""Per-call cost of the estimator's pieces, one torch thread: what a replayed frame is made of.

Prints the mean time of one call (warm, median of five batches) of: the 300-point problem's linearisation
(residuals and exact Jacobian, ``VirdoLatentProblem.linearize``), θ_d with its tangents, one residual evaluation;
the deformation MLP over the per-frame mesh's vertices (``hypo_forward``, two or three a frame) and over 300
points; θ_d alone; a cold start's ranking of the object's training codes (one evaluation each, and batched); a
(V×96)·(96×96) product (the MLPs' hidden layers); a tiny torch op (per-call overhead) — and the machine with its
speed probe.

    python benchmarks/estimator_parts.py [--model default] [--object spatula] [--points 300]
"""

from __future__ import annotations

import os as _os

from _machine import cpu_model, speed_probe  # benchmarks/_machine.py

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the package does (virdo_est/__init__.py)

import argparse
import statistics
import time
from collections.abc import Callable


def per_call_ms(fn: Callable[[], object], calls: int) -> float:
    """Median over five batches of ``calls`` calls of the mean time of one call, after one warm-up call."""
    fn()
    batches = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        batches.append((time.perf_counter() - t) / calls * 1e3)
    return statistics.median(batches)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="default")
    ap.add_argument("--object", default="spatula")
    ap.add_argument("--points", type=int, default=300)
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(1)
    from virdo_est.estimator import Estimator
    from virdo_est.infer import VirdoLatentProblem
    from virdo_est.model.hyper import hypo_forward
    from virdo_est.model.io import load_model

    print(f"machine: {cpu_model()}, {_os.cpu_count()} cores, torch threads 1, speed probe {speed_probe()}")
    model = load_model(args.model)
    est = Estimator(model, object=args.object)
    mesh = torch.as_tensor(est.info.to_normalised(est.nominal_m).astype(np.float32))[None]
    rng = np.random.default_rng(0)
    pts = mesh[0, rng.choice(mesh.shape[1], size=min(args.points, mesh.shape[1]), replace=False)].numpy()
    force = np.array([0.0, 0.0, -2.0])
    prob = VirdoLatentProblem(model, obj_idx=est.obj_idx, theta_o=est.theta_o, points=pts, force_N=force,
                              affine=est._affine)  # the estimator's own affine map of Ψ_d's first layers
    c = np.zeros(prob.dim)
    v = torch.zeros(prob.dim)
    n_v = mesh.shape[1]
    codes = est._cold_codes if len(est._cold_codes) else rng.normal(0, 0.1, (20, prob.dim))  # (old files: 20 draws)
    with torch.no_grad():
        theta_d = est._affine.theta(c, force)
        W, A = torch.randn(n_v, 96), torch.randn(96, 96)
        rows = [
            (f"linearize, {len(pts)} points (residuals + Jacobian)", per_call_ms(lambda: prob.linearize(c), 200)),
            ("  of it: theta_d and its tangents", per_call_ms(lambda: prob._theta_with_tangents(v), 400)),
            (f"evaluate, {len(pts)} points (residuals only)", per_call_ms(lambda: prob.evaluate(c), 400)),
            (f"deformation MLP over the {n_v} mesh vertices", per_call_ms(lambda: hypo_forward(mesh, theta_d), 200)),
            (f"deformation MLP over {len(pts)} points",
             per_call_ms(lambda: hypo_forward(mesh[:, : len(pts)], theta_d), 400)),
            ("theta_d alone (for the mesh)", per_call_ms(lambda: est._affine.theta(c, force), 400)),
            (f"cold start's ranking of the {len(codes)} training codes, one evaluate each",
             per_call_ms(lambda: [prob.evaluate(q) for q in codes], 10)),
            ("  the same, batched (evaluate_many, as the estimator does)",
             per_call_ms(lambda: prob.evaluate_many(codes), 10)),
            (f"({n_v}x96)·(96x96) product", per_call_ms(lambda: W @ A, 1000)),
            ("a tiny torch op (per-call overhead)", per_call_ms(lambda: A + 1.0, 5000)),
        ]
    print(f"model {args.model}, object {args.object}")
    for name, ms in rows:
        print(f"  {name:<55} {ms:8.3f} ms")


if __name__ == "__main__":
    main()
