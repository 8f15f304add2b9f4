"""Tip deflections: the FEM's, the model's under the BC's load and the model's at zero load (the bend
at rest), one BC at a time or over a split without the SDF reconstructions, and their summary in mm.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from virdo_est.errors import DatasetError
from virdo_est.evaluation.config import EvaluateConfig, Split
from virdo_est.evaluation.inputs import DatasetLike, _array, _load_inputs, _model_index

if TYPE_CHECKING:
    from virdo_est.model import VirdoModel


@dataclass(frozen=True)
class TipDeflection:
    """One BC's tip (the surface node farthest along +x of the nominal shape), metres, object frame.

    ``true_m``: the FEM's tip deflection (3,); ``model_m``: the model's (nominal tip mapped through
    ``deformed_positions`` with the BC's contact set and force); ``rest_m``: the model's with the same
    contact set at zero force (the bend at rest; 0 for an elastic tool)."""

    object: str
    bc: int
    true_m: np.ndarray
    model_m: np.ndarray
    rest_m: np.ndarray

    @property
    def error_m(self) -> float:
        return float(np.linalg.norm(self.model_m - self.true_m))


def summarise_deflections(items: Sequence[TipDeflection]) -> dict[str, float]:
    """Means over ``items`` in mm: ``tip_error_mm``, ``tip_true_mm`` (|true tip deflection|),
    ``tip_error_frac`` (mean error / mean true deflection: a ratio of means, robust to BCs that barely move the
    tip), ``bend_at_rest_mm`` (mean |model tip deflection at zero force|) and ``bend_at_rest_max_mm``."""
    if not items:
        return {}
    err = np.array([d.error_m for d in items]) * 1e3
    true = np.array([float(np.linalg.norm(d.true_m)) for d in items]) * 1e3
    rest = np.array([float(np.linalg.norm(d.rest_m)) for d in items]) * 1e3
    return {
        "bcs": float(len(items)),
        "tip_error_mm": float(err.mean()),
        "tip_true_mm": float(true.mean()),
        "tip_error_frac": float(err.mean() / true.mean()) if true.mean() > 0 else math.nan,
        "bend_at_rest_mm": float(rest.mean()),
        "bend_at_rest_max_mm": float(rest.max()),
    }


def _tip_deflection(
    model: VirdoModel, idx: int, arrays: Mapping[str, np.ndarray], *, nodes_nom: np.ndarray,
    nodes_def: np.ndarray, name: str, bc: int, scale_m: float, where: str, cfg: EvaluateConfig,
    force_scale: float = 1.0,
) -> TipDeflection:
    """The tip (nominal surface node farthest along +x) of one BC: the FEM's deflection (× ``force_scale``),
    the model's with the BC's contact set and ``force_scale`` × its reaction, and the model's at zero force,
    metres."""
    import torch

    Q = _array(arrays, "contact_points", where, ndim=2, shape_tail=(3,))
    if len(Q) == 0:
        raise DatasetError(f"{where}: contact_points is empty")
    u = _array(arrays, "reaction_N", where, shape_tail=(3,)).reshape(1, 3) * force_scale
    tip = int(np.argmax(nodes_nom[:, 0]))
    tip_t = torch.from_numpy(np.ascontiguousarray(nodes_nom[tip : tip + 1], dtype=np.float32))[None]
    moved = []
    with torch.no_grad():
        c = model.contact_feature(torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float32))[None], None)
        for force in (u, np.zeros((1, 3))):
            theta = model.deform_params_from_contact(c, torch.from_numpy(force.astype(np.float32)), [idx])
            x, _ = model.deformed_positions(tip_t, theta, tol=cfg.correspondence_tol,
                                            max_iter=cfg.correspondence_max_iter)
            moved.append((x[0, 0] - tip_t[0, 0]).double().numpy() * scale_m)
    return TipDeflection(
        object=name, bc=bc, true_m=(nodes_def[tip] - nodes_nom[tip]).astype(np.float64) * scale_m * force_scale,
        model_m=moved[0], rest_m=moved[1],
    )


def tip_deflections(
    model: VirdoModel | str | os.PathLike[str],
    dataset: DatasetLike | str | os.PathLike[str],
    split: Split = "test",
    *,
    force_scale: float = 1.0,
    config: EvaluateConfig | None = None,
) -> list[TipDeflection]:
    """The tip deflections of every BC of ``split`` without the SDF reconstructions of :func:`evaluate`
    (seconds, not minutes). ``force_scale``: the model is given that multiple of each BC's reaction and the
    truth is scaled by the same factor — exact for the linear-elastic FEM datasets (``nonlinear = "linear"``),
    so a factor above the largest trained load tests extrapolation against the FEM."""
    cfg = config or EvaluateConfig()
    model, ds = _load_inputs(model, dataset)
    model.eval()
    out = []
    nominal: dict[str, np.ndarray] = {}
    for bc in ds.bcs:
        if bc.split != split:
            continue
        obj = next(o for o in ds.objects if o.name == bc.object)
        idx = _model_index(model, obj.name)
        if obj.name not in nominal:
            nominal[obj.name] = _array(obj.nominal(), "surface_nodes", f"dataset object {obj.name!r} nominal.npz",
                                       ndim=2, shape_tail=(3,))
        where = f"dataset object {obj.name!r} bc {bc.bc}"
        solver = (getattr(bc, "meta", None) or {}).get("solver", "linear")
        if force_scale != 1.0 and solver != "linear":
            raise DatasetError(f"{where}: force_scale {force_scale:g} scales the FEM's deflection, which is exact "
                               f"only for linear elasticity; this BC was solved with {solver!r}")
        arrays = bc.arrays()
        nodes_def = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
        out.append(_tip_deflection(model, idx, arrays, nodes_nom=nominal[obj.name], nodes_def=nodes_def,
                                   name=obj.name, bc=int(bc.bc), scale_m=float(obj.scale_m), where=where, cfg=cfg,
                                   force_scale=force_scale))
    return out
