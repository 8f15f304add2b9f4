"""Benchmark of ``virdo-est evaluate``: wall time of the Table I evaluation and what the narrow band saves.

Usage::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/evaluate.py --model default --dataset /work/data/builtin \
        [--split test] [--resolution 256] [--compare-full 1] [--json OUT.json]

Prints the machine, the evaluation's total and per-shape wall time, the SDF evaluations spent on the grids
against the full ``R³`` per shape, and — the baseline in the same run — the same shape(s) evaluated on the
full grid (``--compare-full N`` deformed shapes: the time ratio, and whether the mesh is identical).
The issue's target: the test split (6 objects × 4 BCs) at resolution 256 in ≤ 5 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from _machine import cpu_model  # benchmarks/_machine.py


def machine() -> dict[str, object]:
    import torch

    return {
        "cpu": cpu_model(),
        "cores_visible": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def full_grid_baseline(model: Any, ds: Any, res: Any, args: argparse.Namespace) -> dict[str, object]:
    """The baseline, same run: the first N deformed shapes meshed on the full grid vs the narrow band."""
    import numpy as np
    import torch

    from virdo_est.meshing import GridConfig, evaluate_sdf_grid, marching_cubes, torch_sdf
    from virdo_est.metrics import chamfer_distance

    rows = []
    for r in res.per_bc[: args.compare_full]:
        bc = next(b for b in ds.bcs if b.object == r.object and b.bc == r.bc)
        arrays = bc.arrays()
        idx = model.object_index(r.object)
        with torch.no_grad():
            theta_o = model.object_params(torch.tensor([idx]))
            Q = torch.from_numpy(np.asarray(arrays["contact_points"], np.float32)).unsqueeze(0)
            u = torch.from_numpy(np.asarray(arrays["reaction_N"], np.float32)).unsqueeze(0)
            theta_d = model.deform_params(model.force_code(model.contact_feature(Q, None), u), torch.tensor([idx]), u)

        def deformed(p: torch.Tensor, th_o: Any = theta_o, th_d: Any = theta_d) -> torch.Tensor:
            return model.sdf_deformed(p.unsqueeze(0), th_o, th_d)[0]

        fn = torch_sdf(deformed)
        out = {}
        for name, band in (("narrow_band", True), ("full", False)):
            t = time.perf_counter()
            grid = evaluate_sdf_grid(fn, GridConfig(resolution=args.resolution, narrow_band=band))
            mesh = marching_cubes(grid)
            out[name] = (time.perf_counter() - t, grid.n_evaluated, mesh)
        (tb, nb, mb), (tf, nf, mf) = out["narrow_band"], out["full"]
        same = len(mb.faces) == len(mf.faces) and bool(np.array_equal(mb.faces, mf.faces))
        d_cd = 0.0 if same or mb.is_empty or mf.is_empty else chamfer_distance(mb.vertices, mf.vertices)
        print(
            f"full-grid baseline, {r.object} bc {r.bc}: full {tf:.1f} s ({nf:,} evals) vs narrow band "
            f"{tb:.1f} s ({nb:,}) = {tf / max(tb, 1e-9):.1f}× faster; identical mesh: {same}"
            + ("" if same else f" (CD between the two meshes {d_cd:.2e})")
        )
        rows.append(
            {
                "object": r.object,
                "bc": r.bc,
                "full_s": round(tf, 2),
                "narrow_band_s": round(tb, 2),
                "full_evaluations": nf,
                "narrow_band_evaluations": nb,
                "identical_mesh": same,
                "cd_between_meshes": d_cd,
            }
        )
    return {"shapes": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="default", help="model file or 'default'")
    ap.add_argument("--dataset", required=True, help="dataset directory")
    ap.add_argument("--split", default="test", choices=["train", "test"])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--compare-full", type=int, default=1, help="deformed shapes to re-run on the full grid")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    import torch

    from virdo_est.dataset import load_dataset
    from virdo_est.evaluate import evaluate
    from virdo_est.model import load_model

    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(min(2, os.cpu_count() or 1))
    info = machine()
    print("machine:", json.dumps(info))
    model = load_model(args.model)
    ds = load_dataset(args.dataset)
    n_bcs = sum(b.split == args.split for b in ds.bcs)
    print(
        f"model {args.model} ({model.config.profile_name}), dataset {args.dataset}: {len(ds.objects)} objects, "
        f"{n_bcs} BCs in {args.split}, resolution {args.resolution}"
    )

    t0 = time.perf_counter()
    res = evaluate(model, ds, args.split, args.resolution, progress=True)
    total = time.perf_counter() - t0
    R3 = args.resolution**3
    shapes = [*res.per_object, *res.per_bc]
    evals = [r.n_grid_evaluations for r in shapes]
    print(
        f"evaluate: {total:.1f} s for {len(shapes)} shapes ({total / len(shapes):.2f} s/shape); "
        f"grid evaluations per shape {min(evals):,}..{max(evals):,} (mean {sum(evals) / len(evals):,.0f}) "
        f"vs {R3:,} full = {sum(evals) / len(evals) / R3:.3f}×"
    )
    for r in shapes:
        label = f"{r.object} {'nominal' if r.bc is None else f'bc {r.bc}'}"
        cd = "—" if r.metrics.cd is None else f"{r.metrics.cd * 1e3:.4f}"
        print(f"  {label:<28} {r.seconds:6.2f} s  {r.n_grid_evaluations:>10,} evals  cd×1e3 {cd}")
    print(res.table())

    figures: dict[str, object] = {
        "machine": info,
        "model": args.model,
        "split": args.split,
        "resolution": args.resolution,
        "shapes": len(shapes),
        "total_s": round(total, 2),
        "per_shape_s": round(total / len(shapes), 3),
        "mean_grid_evaluations": sum(evals) / len(evals),
        "full_grid_evaluations": R3,
        "metrics": res.to_json_dict(),
    }
    if args.compare_full > 0:
        figures["full_grid_baseline"] = full_grid_baseline(model, ds, res, args)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
