"""The model's floor on a simulated session: the latent code fitted to each frame's whole true surface.

For every loaded frame of a session's ground-truth sidecar (``virdo-est simulate``), the estimator is run cold,
to a tight tolerance, with the filter off, on ``--points`` noise-free points of the frame's *whole* true
deformed surface and the *true* fixture reaction u: no partial view, no depth noise, no F/T error, no gripper.
What remains of the error is the model's (its deformation field cannot take that shape at that load) — the
floor under any replay of that session. Printed beside it: the same figures for the nominal shape (no
deformation). Figures, as ``benchmarks/user_tools.py`` defines them: the surface error (RMS distance of the
estimated surface's vertices to the true surface, mm), the tip-deflection error at the model vertex nearest the
true +x tip and at each frame's most deflected true vertex ("peak"), mean over the loaded frames, and as a
percentage of the mean true deflection there.

    python benchmarks/session_oracle.py --model OUT/fork/model.safetensors --truth OUT/fork/session.truth.npz
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_model  # benchmarks/_machine.py
from user_tools import _distance_to  # open3d's raycasting distance, as the user-tool figures use


def oracle(model_path: Path, truth_path: Path, *, points: int, every: int, seed: int) -> dict[str, Any]:
    import torch

    from virdo_est.estimator import Estimator, EstimatorConfig, PointsConfig
    from virdo_est.model.io import load_model

    torch.set_num_threads(1)
    model = load_model(model_path)
    with np.load(truth_path, allow_pickle=False) as z:
        name = str(z["object"])
        loaded = np.nonzero(z["frame_loaded"])[0][::every]
        V = z["vertices_m"][loaded].astype(np.float64)
        D = z["deflection_m"][loaded].astype(np.float64)
        P = z["surface_points_m"][loaded].astype(np.float64)
        u = z["reaction_N"][loaded].astype(np.float64)
        faces = z["faces"].astype(np.int64)
        tip = int(z["tip_vertex"])
        nominal_true = z["nominal_vertices_m"].astype(np.float64)
    base = EstimatorConfig()
    lm = replace(base.solver.lm, max_iterations=40, step_tolerance=0.1, cost_tolerance=0.05)
    cfg = replace(base, points=PointsConfig(max_points=points),
                  solver=replace(base.solver, lm=lm, warm_start="cold"), filter=replace(base.filter, enabled=False))
    est = Estimator(model, object=name, config=cfg)
    rng = np.random.default_rng(seed)
    nominal = np.asarray(est.nominal_m, dtype=np.float64)
    nn_tip = int(np.argmin(np.linalg.norm(nominal - nominal_true[tip], axis=1)))
    surf, surf0, tip_err, tip_ref, peak_err, peak_ref, flagged = [], [], [], [], [], [], 0
    for i in range(len(loaded)):
        pts = P[i][rng.choice(len(P[i]), size=min(points, len(P[i])), replace=False)]
        e = est.step(pts, u[i], int(i * 33_333_333))
        flagged += int(e.flagged)
        ev = np.asarray(e.vertices_m, dtype=np.float64)
        surf.append(float(np.sqrt(np.mean(_distance_to(V[i], faces, ev) ** 2))))
        surf0.append(float(np.sqrt(np.mean(_distance_to(V[i], faces, nominal) ** 2))))
        dxyz = ev - nominal
        tip_err.append(float(np.linalg.norm(dxyz[nn_tip] - D[i][tip])))
        tip_ref.append(float(np.linalg.norm(D[i][tip])))
        pk = int(np.argmax(np.linalg.norm(D[i], axis=1)))
        nn_pk = int(np.argmin(np.linalg.norm(nominal - nominal_true[pk], axis=1)))
        peak_err.append(float(np.linalg.norm(dxyz[nn_pk] - D[i][pk])))
        peak_ref.append(float(np.linalg.norm(D[i][pk])))
    return {
        "object": name, "frames": len(loaded), "flagged": flagged,
        "surface_rms_mm": 1e3 * float(np.sqrt(np.mean(np.square(surf)))),
        "undeformed_model_rms_mm": 1e3 * float(np.sqrt(np.mean(np.square(surf0)))),
        "tip_err_mm": 1e3 * float(np.mean(tip_err)), "tip_true_mm": 1e3 * float(np.mean(tip_ref)),
        "tip_err_pct": 100.0 * float(np.mean(tip_err) / np.mean(tip_ref)),
        "peak_err_mm": 1e3 * float(np.mean(peak_err)), "peak_true_mm": 1e3 * float(np.mean(peak_ref)),
        "peak_err_pct": 100.0 * float(np.mean(peak_err) / np.mean(peak_ref)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--truth", type=Path, required=True, help="A session's .truth.npz sidecar.")
    ap.add_argument("--points", type=int, default=1500, help="Noise-free surface points per frame.")
    ap.add_argument("--every", type=int, default=2, help="Every this many loaded frames.")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="Also write the figures here.")
    args = ap.parse_args()
    res = oracle(args.model, args.truth, points=args.points, every=args.every, seed=args.seed)
    res["machine"] = cpu_model()
    print(f"machine: {res['machine']}; {res['object']}: {res['frames']} loaded frames ({res['flagged']} flagged)")
    print(f"surface {res['surface_rms_mm']:.3f} mm RMS (nominal shape {res['undeformed_model_rms_mm']:.3f}); "
          f"tip err {res['tip_err_mm']:.2f} of {res['tip_true_mm']:.2f} mm ({res['tip_err_pct']:.0f} %); "
          f"peak err {res['peak_err_mm']:.2f} of {res['peak_true_mm']:.2f} mm ({res['peak_err_pct']:.0f} %)")
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
