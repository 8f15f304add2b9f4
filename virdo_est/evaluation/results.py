"""What :func:`~virdo_est.evaluation.table.evaluate` returns and how it is reported: per-shape and overall
results, their JSON layout and plain-text Table I, and the atomic JSON writer.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from virdo_est.evaluation.config import EvaluateConfig
from virdo_est.evaluation.deflection import TipDeflection, summarise_deflections
from virdo_est.files import atomic_write
from virdo_est.metrics import ShapeMetrics


@dataclass(frozen=True)
class ShapeResult:
    """The metrics of one reconstructed shape."""

    object: str
    """Object name."""
    bc: int | None
    """BC number; None for the nominal shape."""
    metrics: ShapeMetrics
    """Its Table I metrics (``cd*`` None when the reconstruction had no surface)."""
    n_recon_vertices: int
    """Vertices of the marching-cubes mesh (0: no surface)."""
    n_gt_points: int
    """Ground-truth surface points compared against."""
    n_grid_evaluations: int
    """SDF evaluations spent on the grid (``resolution³`` without narrow band)."""
    correspondence_failed: int | None
    """Nominal nodes for which ``deformed_positions`` did not converge (None for nominal shapes)."""
    seconds: float
    """Wall time for this shape."""

    def to_dict(self) -> dict[str, Any]:
        """``{"object", "bc", <metric>: value, …}`` (the issue's ``per_bc`` entry) plus diagnostics."""
        out: dict[str, Any] = {"object": self.object, "bc": self.bc}
        out.update(self.metrics.to_dict(with_correspondence=self.bc is not None))
        out["surface_found"] = self.n_recon_vertices > 0
        out["n_recon_vertices"] = self.n_recon_vertices
        out["n_gt_points"] = self.n_gt_points
        if self.correspondence_failed is not None:
            out["correspondence_failed"] = self.correspondence_failed
        return out


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate` returns; :meth:`to_json_dict` gives the issue's JSON layout."""

    split: str
    resolution: int
    nominal: ShapeMetrics
    """Mean over the objects' nominal shapes (no ``correspondence_err_m``)."""
    deformed: ShapeMetrics
    """Mean over the split's BCs (with ``correspondence_err_m``)."""
    per_bc: tuple[ShapeResult, ...]
    per_object: tuple[ShapeResult, ...]
    """The nominal shape of each object."""
    seconds: float
    """Total wall time."""
    config: EvaluateConfig
    deflections: tuple[TipDeflection, ...] = ()
    """Tip deflection of each BC of the split: the model's against the FEM's, and the model's bend at zero load."""
    notes: tuple[str, ...] = ()
    """Problems of the model itself (degenerate force normalisation or contact-feature statistics)."""

    def deflection_summary(self) -> dict[str, Any]:
        """``{"overall": {...}, "per_object": {name: {...}}}`` of :func:`summarise_deflections`."""
        per: dict[str, list[TipDeflection]] = {}
        for d in self.deflections:
            per.setdefault(d.object, []).append(d)
        return {"overall": summarise_deflections(self.deflections),
                "per_object": {k: summarise_deflections(v) for k, v in per.items()}}

    @property
    def n_no_surface(self) -> int:
        """Shapes whose SDF grid had no zero crossing (left out of the Chamfer means)."""
        return sum(r.n_recon_vertices == 0 for r in (*self.per_bc, *self.per_object))

    def to_json_dict(self) -> dict[str, Any]:
        """``{"split", "resolution", "nominal": {…}, "deformed": {…}, "per_bc": […], …}`` (JSON-ready)."""
        return {
            "split": self.split,
            "resolution": self.resolution,
            "nominal": self.nominal.to_dict(with_correspondence=False),
            "deformed": self.deformed.to_dict(with_correspondence=True),
            "per_bc": [r.to_dict() for r in self.per_bc],
            "per_object": [r.to_dict() for r in self.per_object],
            "counts": {
                "objects": len(self.per_object),
                "bcs": len(self.per_bc),
                "no_surface": self.n_no_surface,
            },
            "seconds": round(self.seconds, 3),
            "config": _config_dict(self.config),
            "deflection": self.deflection_summary(),
            "model_notes": list(self.notes),
        }

    def table(self) -> str:
        """A plain-text Table I (values ×10³, as the paper prints them; correspondence in mm)."""
        cols = ["cd", "cd_one_sided", "cd_m2", "l1_surface", "l1_off", "l1_surface_m", "l1_off_m"]
        head = f"{'(x1e3)':<16}" + "".join(f"{c:>14}" for c in cols) + f"{'corr_mm':>10}"
        lines = [
            f"split {self.split}, resolution {self.resolution}, {len(self.per_object)} objects, "
            f"{len(self.per_bc)} BCs, {self.seconds:.1f} s"
            + (f", {self.n_no_surface} shape(s) without surface" if self.n_no_surface else ""),
            head,
        ]
        for name, m in (("nominal", self.nominal), ("deformed", self.deformed)):
            d = m.to_dict(with_correspondence=True)
            row = f"{name:<16}" + "".join(_fmt(d[c], 1e3, 14) for c in cols)
            row += _fmt(d.get("correspondence_err_m"), 1e3, 10)
            lines.append(row)
        summ = self.deflection_summary()
        if summ["overall"]:
            lines.append(f"{'tip deflection':<16}{'error mm':>10}{'true mm':>10}{'error %':>10}{'rest mm':>10}"
                         f"{'rest max':>10}")
            for name, d in (("all", summ["overall"]), *sorted(summ["per_object"].items())):
                lines.append(f"{name:<16}{d['tip_error_mm']:>10.3f}{d['tip_true_mm']:>10.3f}"
                             f"{100 * d['tip_error_frac']:>10.1f}{d['bend_at_rest_mm']:>10.3f}"
                             f"{d['bend_at_rest_max_mm']:>10.3f}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _fmt(v: float | None, scale: float, width: int) -> str:
    return f"{'—':>{width}}" if v is None else f"{v * scale:>{width}.4f}"


def _config_dict(cfg: EvaluateConfig) -> dict[str, Any]:
    return asdict(cfg)


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically (temp file in the same folder + ``os.replace``)."""
    return atomic_write(path, json.dumps(data, indent=2, allow_nan=False) + "\n")
