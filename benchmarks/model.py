"""Benchmark of the VIRDO networks per profile: forward and forward+backward time per 1k query points.

Prints, per profile (and optional custom widths): parameter count; the deformed-SDF forward s = O(x + D(x))
per 1k points; forward+backward with the normal (double-backward) term as in training; the exact Jacobian
∂s/∂c used by a Gauss–Newton step over c (k forward-mode passes) on 1000 points; and the hyper-network
cost (θ_o, θ_d generation) per scene. Medians of repeated runs; the machine is printed first.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/model.py [--threads 2] [--repeat 15] [--points 1000]
        [--sweep] [--train]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from _machine import cpu_model  # benchmarks/_machine.py

from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, VirdoModel
from virdo_est.model.losses import spatial_gradient
from virdo_est.train import Scene, TrainConfig, _make_batch, deform_loss, nominal_loss


def machine() -> str:
    cpu = cpu_model()
    return (
        f"{cpu}; {os.cpu_count()} cores visible; torch {torch.__version__}, {torch.get_num_threads()} "
        f"threads; python {platform.python_version()}"
    )


def timed(fn: Callable[[], object], repeat: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(name: str, cfg: ModelConfig, *, points: int, repeat: int) -> None:
    torch.manual_seed(0)
    obj = ObjectInfo("o", np.zeros(3), 1.0, np.zeros((3, 3)), np.array([[0, 1, 2]]))
    model = VirdoModel(cfg, [obj])
    n_params = sum(p.numel() for p in model.parameters())
    idx = torch.tensor([0])
    x = torch.rand(1, points, 3) * 2 - 1
    c = torch.rand(1, cfg.contact_dim)
    u = torch.randn(1, 3)

    def hyper() -> None:
        with torch.no_grad():
            model.object_params(idx)
            model.deform_params_from_contact(c, u, idx)

    with torch.no_grad():
        theta_o = model.object_params(idx)
        theta_d = model.deform_params_from_contact(c, u, idx)

    def forward() -> None:
        with torch.no_grad():
            model.sdf_deformed(x, theta_o, theta_d)

    def fwd_bwd() -> None:
        to = model.object_params(idx)
        td = model.deform_params_from_contact(c, u, idx)
        xx = x.clone().requires_grad_(True)
        s = model.sdf_deformed(xx, to, td)
        g = spatial_gradient(s, xx)
        (s.abs().mean() + g.pow(2).mean()).backward()
        model.zero_grad(set_to_none=True)

    def gn_step() -> None:
        with torch.no_grad():
            s, J = model.sdf_deformed_jacobian(x, theta_o, c, u, idx)
            r = s[0]
            Jm = J[0]
            H = Jm.T @ Jm + 1e-3 * torch.eye(cfg.contact_dim)
            torch.linalg.solve(H, Jm.T @ r)

    per_k = 1000.0 / points
    t_f = timed(forward, repeat) * per_k
    t_fb = timed(fwd_bwd, max(3, repeat // 3)) * per_k
    t_gn = timed(gn_step, repeat)
    t_h = timed(hyper, repeat)
    print(
        f"{name:>14s}  params {n_params:>11,d}  fwd {1e3 * t_f:7.2f} ms/1k  fwd+bwd(+normals, +hyper) "
        f"{1e3 * t_fb:8.2f} ms/1k  GN step ({points} pts, exact J) {1e3 * t_gn:7.2f} ms  hyper {1e3 * t_h:6.2f} ms"
    )


def _sphere_scene(rng: np.random.Generator, obj: int, *, deformed: bool, n: int = 6000) -> Scene:
    surf = rng.normal(size=(n // 3, 3))
    surf = 0.6 * surf / np.linalg.norm(surf, axis=1, keepdims=True)
    off = rng.uniform(-1, 1, size=(n - len(surf), 3))
    pts = np.concatenate([surf, off]).astype(np.float32)
    sdf = (np.linalg.norm(pts, axis=1) - 0.6).astype(np.float32)
    on = np.zeros(n, bool)
    on[: len(surf)] = True
    sdf[on] = 0.0
    normals = np.where(on[:, None], pts / np.linalg.norm(pts, axis=1, keepdims=True), 0).astype(np.float32)
    return Scene(object_index=obj, query_points=pts, query_sdf=sdf, query_on_surface=on, query_normals=normals,
                 surface_nodes=surf.astype(np.float32), contact_points=surf[:8] if deformed else None,
                 reaction_N=rng.normal(size=3) if deformed else None)


def bench_training(profile: str, *, repeat: int) -> None:
    """Time one optimiser step of each stage of the shipped schedule and extrapolate the training time
    for 6 objects × 20 train BCs (validation excluded)."""
    cfg = TrainConfig.for_profile(profile)
    rng = np.random.default_rng(0)
    objs = [ObjectInfo(f"o{i}", np.zeros(3), 1.0, np.zeros((3, 3)), np.array([[0, 1, 2]])) for i in range(6)]
    nominal = [_sphere_scene(rng, i, deformed=False) for i in range(6)]
    deformed = [_sphere_scene(rng, i % 6, deformed=True) for i in range(cfg.deform.scenes_per_step)]
    torch.manual_seed(0)
    model = VirdoModel(cfg.model, objs)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    nodes = [s.surface_nodes for s in nominal]

    def step(stage: str) -> None:
        st = cfg.stage(stage)
        if stage == "nominal":
            batch = _make_batch(nominal[: st.scenes_per_step], st.points_per_scene, rng)
            terms = nominal_loss(model, batch, st.losses)
        else:
            batch = _make_batch(deformed, st.points_per_scene, rng)
            terms = deform_loss(model, batch, st.losses, nominal_nodes=nodes, rng=rng, object_trainable=False)
        loss = torch.stack(list(terms.values())).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t_nom = timed(lambda: step("nominal"), max(3, repeat // 3))
    t_def = timed(lambda: step("deform"), max(3, repeat // 3))
    n_nom_steps = cfg.nominal.epochs * -(-6 // cfg.nominal.scenes_per_step)
    n_def_steps = cfg.deform.epochs * -(-120 // cfg.deform.scenes_per_step)
    est = min(n_nom_steps * t_nom, cfg.nominal.time_budget_s or math.inf) + min(
        n_def_steps * t_def, cfg.deform.time_budget_s or math.inf)
    print(f"{profile:>14s}  train step: nominal {cfg.nominal.scenes_per_step}×{cfg.nominal.points_per_scene} pts "
          f"{1e3 * t_nom:7.1f} ms, deform {cfg.deform.scenes_per_step}×{cfg.deform.points_per_scene} pts "
          f"{1e3 * t_def:7.1f} ms; schedule ({cfg.nominal.epochs} + {cfg.deform.epochs} epochs, 6 objects × 20 BCs, "
          f"budget-capped) ≈ {est / 60:.1f} min")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--sweep", action="store_true", help="also try other cpu widths (hypo H, hyper hidden)")
    ap.add_argument("--train", action="store_true", help="also time training steps of the shipped schedules")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine())
    for prof in ("cpu", "paper"):
        bench(prof, ModelConfig.profile(prof), points=args.points, repeat=args.repeat)
    if args.sweep:
        for H, hh in ((64, 64), (96, 64), (128, 64), (128, 128)):
            cfg = ModelConfig(
                object_net=HypoNetConfig(hidden=H),
                deform_net=HypoNetConfig(hidden=H),
                object_hyper=HyperNetConfig(hidden=hh),
                deform_hyper=HyperNetConfig(hidden=hh),
            )
            bench(f"H{H}/hyper{hh}", cfg, points=args.points, repeat=args.repeat)
    if args.train:
        bench_training("cpu", repeat=args.repeat)


if __name__ == "__main__":
    main()
