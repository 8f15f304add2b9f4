"""How well a trained model fits its own dataset's loads, and how much the estimator adds: per BC, the deflection
error at the BC's most displaced FEM surface nodes (``--top``, 5 %), relative to their true displacement —

- ``fit``: with the BC's own contact code and its true reaction (what training saw; the inverse deformation of each
  nominal node, ``VirdoModel.deformed_positions``): the deformation field's own error;
- ``estimate``: with the code the estimator solves from 300 of the BC's deformed surface nodes at its true reaction
  (cold, from the best training code, a tight tolerance: ``train``'s estimator check,
  ``virdo_est.training.validation.estimated_deflection_error``);
- ``along`` / ``across``: the fit's error split into its part along the true displacement (signed: < 0 is a
  deflection that falls short) and the rest (a point sliding along the surface, which the SDF terms cannot see);

for the training BCs and the validation blends, with each BC's figures. Ground truth: the FEM nodes. The BCs'
surface nodes must be their nominal shape's, in order (a dataset made by ``virdo-est dataset make``).

    python benchmarks/model_fit.py --dataset OUT/fork/data --model OUT/fork/model.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _machine import cpu_model  # benchmarks/_machine.py


def main() -> None:
    import torch

    from virdo_est.model.io import load_model
    from virdo_est.training.data import training_data_from_dataset
    from virdo_est.training.validation import _most_displaced, _nominal_nodes, estimated_deflection_error

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--model", type=Path, nargs="+", required=True)
    ap.add_argument("--top", type=float, default=0.05, help="Fraction of the most displaced nodes (at least 10).")
    args = ap.parse_args()
    data = training_data_from_dataset(args.dataset)
    print(f"machine: {cpu_model()}; dataset {args.dataset}: {len(data.train)} training BCs, {len(data.val)} "
          "validation blends")
    for path in args.model:
        model = load_model(path)
        model.eval()
        for split, scenes in (("train", data.train), ("val", data.val)):
            if not scenes:
                continue
            fit, along, across = [], [], []
            for sc in scenes:
                nominal = _nominal_nodes(data, sc, "fit")
                nodes = np.asarray(sc.surface_nodes, np.float64)
                disp = nodes - nominal
                true = np.linalg.norm(disp, axis=1)
                idx = _most_displaced(true, args.top)
                with torch.no_grad():
                    c = model.contact_feature(torch.from_numpy(np.asarray(sc.contact_points, np.float32))[None])
                    u = torch.from_numpy(np.asarray(sc.reaction_N, np.float32))[None]
                    theta = model.deform_params_from_contact(c, u, [sc.object_index])
                    y, _ = model.deformed_positions(torch.from_numpy(nominal[idx].astype(np.float32))[None], theta)
                err = y[0].double().numpy() - nodes[idx]
                ref = float(true[idx].mean())
                unit = disp[idx] / np.maximum(true[idx], 1e-12)[:, None]
                par = (err * unit).sum(axis=1)
                fit.append(float(np.linalg.norm(err, axis=1).mean()) / ref)
                along.append(float(par.mean()) / ref)
                across.append(float(np.linalg.norm(err - par[:, None] * unit, axis=1).mean()) / ref)
            est = estimated_deflection_error(model, data, scenes, points=300, top=args.top, seed=300)
            print(f"{path} {split} ({len(scenes)} BCs): fit {100 * np.mean(fit):.1f} % (along "
                  f"{100 * np.mean(along):+.1f} %, across {100 * np.mean(across):.1f} %), estimate "
                  f"{100 * np.mean(est):.1f} %")
            print("  per BC, fit / estimate %: " + ", ".join(f"{100 * a:.0f}/{100 * b:.0f}" for a, b in zip(fit, est,
                                                                                                    strict=True)))


if __name__ == "__main__":
    main()
