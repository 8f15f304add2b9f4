"""Benchmark of ``virdo-est evaluate``: wall time of the Table I evaluation and what the narrow band saves.

Usage::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/evaluate.py --model default --dataset /work/data/builtin \
        [--split test] [--resolution 256] [--compare-full 1] [--json OUT.json]

Prints the machine, the evaluation's total and per-shape wall time, the SDF evaluations spent on the grids
against the full ``R³`` per shape, and — the baseline in the same run — the same shape(s) evaluated on the
full grid (``--compare-full N`` shapes: time ratio and the CD difference, which should be 0).
The issue's target: the test split (6 objects × 4 BCs) at resolution 256 in ≤ 5 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path


def machine() -> dict[str, object]:
    import torch

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores_visible": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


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
    from virdo_est.evaluate import EvaluateConfig, evaluate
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
        # The baseline, same run: the first N deformed shapes on the full grid.
        keep = res.per_bc[: args.compare_full]
        names = sorted({r.object for r in keep})
        full_cfg = EvaluateConfig()
        full_cfg = replace(full_cfg, grid=replace(full_cfg.grid, narrow_band=False))
        t1 = time.perf_counter()
        full = evaluate(
            model,
            ds,
            args.split,
            args.resolution,
            config=full_cfg,
            objects=names,
            bcs=[(r.object, int(r.bc or 0)) for r in keep],
        )
        full_s = sum(r.seconds for r in full.per_bc)
        band_s = sum(r.seconds for r in keep)
        d_cd = [abs((a.metrics.cd or 0.0) - (b.metrics.cd or 0.0)) for a, b in zip(keep, full.per_bc, strict=False)]
        print(
            f"full-grid baseline on {len(full.per_bc)} deformed shape(s): {full_s:.1f} s vs narrow band "
            f"{band_s:.1f} s = {full_s / max(band_s, 1e-9):.1f}× faster; |ΔCD| max {max(d_cd):.3e} "
            f"(wall {time.perf_counter() - t1:.1f} s incl. nominal shapes)"
        )
        figures["full_grid_baseline"] = {
            "shapes": len(full.per_bc),
            "full_s": round(full_s, 2),
            "narrow_band_s": round(band_s, 2),
            "speedup": round(full_s / max(band_s, 1e-9), 2),
            "max_abs_cd_difference": max(d_cd),
        }
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
