"""Summaries of a dataset: one record per BC (for ``virdo-est dataset show``) and a PNG of the shapes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from virdo_est.dataset.store import Dataset
from virdo_est.files import atomic_write_figure


def bc_summary(ds: Dataset) -> list[dict[str, Any]]:
    """Per object and BC: ``object``, ``bc``, ``split``, ``load_N`` (3,), ``reaction_N`` (3,),
    ``max_deflection_m``, ``max_deflection_fraction`` (of the tool length), ``n_contact``,
    ``equilibrium_error`` (|reaction + load| / |load|)."""
    lengths = {o.name: float(o.meta.get("length_m", np.nan)) for o in ds.objects}
    rows = []
    for b in ds.bcs:
        load = np.asarray(b.load_N)
        err = float(np.linalg.norm(b.reaction_N + load) / max(float(np.linalg.norm(load)), 1e-300))
        rows.append(
            {
                "object": b.object,
                "bc": b.bc,
                "split": b.split,
                "load_N": [float(v) for v in b.load_N],
                "reaction_N": [float(v) for v in b.reaction_N],
                "max_deflection_m": b.max_deflection_m,
                "max_deflection_fraction": b.max_deflection_m / lengths[b.object],
                "n_contact": int(b.meta.get("n_contact", -1)),
                "equilibrium_error": err,
            }
        )
    return rows


def object_summary(ds: Dataset) -> list[dict[str, Any]]:
    """Per object: name, material, normalisation, mesh statistics, BC counts (all, test, blended: loads shared
    between two of a user spec's patches) and max deflection."""
    out = []
    for o in ds.objects:
        bcs = [b for b in ds.bcs if b.object == o.name]
        out.append(
            {
                "name": o.name,
                "material": o.material.to_dict(),
                "center_m": o.center_m.tolist(),
                "scale_m": o.scale_m,
                "length_m": o.meta.get("length_m"),
                "mesh": o.meta.get("mesh"),
                "bcs": len(bcs),
                "test_bcs": sum(b.split == "test" for b in bcs),
                "blended_bcs": sum("blend_of" in b.meta for b in bcs),
                "val_bcs": sum(b.split == "val" for b in bcs),
                "max_deflection_m": max((b.max_deflection_m for b in bcs), default=0.0),
            }
        )
    return out


def render_png(ds: Dataset, path: str | os.PathLike[str], *, max_bcs: int = 6) -> Path:
    """Draw each object's nominal surface (grey) and up to ``max_bcs`` deformed ones (colour), side view
    (x–z) and top view (x–y), metres, object frame; written atomically to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(path)
    n = len(ds.objects)
    fig, axes = plt.subplots(n, 2, figsize=(12, 2.6 * n), squeeze=False)
    for row, obj in enumerate(ds.objects):
        nom = obj.nominal()["mesh_vertices_m"]
        bcs = sorted((b for b in ds.bcs if b.object == obj.name), key=lambda b: b.max_deflection_m)
        pick = [bcs[i] for i in np.unique(np.linspace(0, len(bcs) - 1, min(max_bcs, len(bcs))).astype(int))]
        for col, (a, b, label) in enumerate([(0, 2, "x-z (side)"), (0, 1, "x-y (top)")]):
            ax = axes[row, col]
            ax.scatter(nom[:, a], nom[:, b], s=0.3, c="0.6", label="nominal")
            cmap = plt.get_cmap("plasma")
            for k, bc in enumerate(pick):
                v = bc.arrays()["mesh_vertices_m"]
                ax.scatter(
                    v[:, a],
                    v[:, b],
                    s=0.3,
                    color=cmap(k / max(1, len(pick))),
                    label=f"bc {bc.bc} ({bc.split}) {1000 * bc.max_deflection_m:.0f} mm",
                )
            ax.set_aspect("equal")
            ax.set_title(f"{obj.name}: {label}", fontsize=9)
            ax.tick_params(labelsize=7)
            if col == 1:
                ax.legend(fontsize=6, markerscale=10, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return atomic_write_figure(fig, out, dpi=110)
