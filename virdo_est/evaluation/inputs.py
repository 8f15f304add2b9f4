"""What evaluation reads: the dataset view it needs (protocols over ``virdo_est.dataset``), a model or
dataset given by path, validated arrays of a dataset file, the ground-truth surface points, the
model's object index and normalisation check, and θ_d of a BC.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from virdo_est.errors import DatasetError
from virdo_est.evaluation.config import EvaluateConfig

if TYPE_CHECKING:
    import torch

    from virdo_est.model import HypoParams, VirdoModel


class ObjectLike(Protocol):
    """What evaluation reads of a dataset object (``virdo_est.dataset.ObjectEntry``)."""

    name: str
    center_m: Any
    scale_m: float

    def nominal(self) -> Mapping[str, np.ndarray]: ...


class BCLike(Protocol):
    """What evaluation reads of a dataset BC (``virdo_est.dataset.BCEntry``)."""

    object: str
    bc: int
    split: str

    def arrays(self) -> Mapping[str, np.ndarray]: ...


class DatasetLike(Protocol):
    """What evaluation reads of a dataset (``virdo_est.dataset.Dataset``)."""

    @property
    def objects(self) -> Sequence[Any]: ...

    @property
    def bcs(self) -> Sequence[Any]: ...


def _load_inputs(model: Any, dataset: Any) -> tuple[VirdoModel, DatasetLike]:
    if isinstance(model, str | os.PathLike):
        from virdo_est.model import load_model

        model = load_model(model)
    if isinstance(dataset, str | os.PathLike):
        from virdo_est.dataset import load_dataset

        dataset = load_dataset(dataset)
    return model, dataset


def _array(
    arrays: Mapping[str, np.ndarray],
    key: str,
    where: str,
    *,
    shape_tail: tuple[int, ...] | None = None,
    ndim: int | None = None,
) -> np.ndarray:
    if key not in arrays:
        raise DatasetError(f"{where}: array {key!r} is missing")
    a = np.asarray(arrays[key])
    if ndim is not None and a.ndim != ndim:
        raise DatasetError(f"{where}: array {key!r} must have {ndim} dimension(s), got shape {a.shape}")
    if shape_tail is not None and tuple(a.shape[-len(shape_tail) :]) != shape_tail:
        raise DatasetError(f"{where}: array {key!r} must end in {shape_tail}, got shape {a.shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise DatasetError(f"{where}: array {key!r} holds NaN or infinite values")
    return a


def _queries(arrays: Mapping[str, np.ndarray], where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = _array(arrays, "query_points", where, ndim=2, shape_tail=(3,))
    s = _array(arrays, "query_sdf", where, ndim=1)
    on = _array(arrays, "query_on_surface", where, ndim=1)
    if not (len(q) == len(s) == len(on)):
        raise DatasetError(
            f"{where}: query_points, query_sdf and query_on_surface differ in length ({len(q)}, {len(s)}, {len(on)})"
        )
    if on.dtype != np.bool_:
        raise DatasetError(f"{where}: query_on_surface must be bool, got {on.dtype}")
    return q.astype(np.float32), s.astype(np.float64), on


def _gt_points(
    arrays: Mapping[str, np.ndarray], where: str, cfg: EvaluateConfig, rng: np.random.Generator
) -> np.ndarray:
    pts: np.ndarray | None = None
    if cfg.gt_source == "on_surface_queries":
        q, _, on = _queries(arrays, where)
        if on.any():
            pts = q[on]
    if pts is None:
        pts = _array(arrays, "surface_nodes", where, ndim=2, shape_tail=(3,))
    if len(pts) == 0:
        raise DatasetError(f"{where}: no ground-truth surface points")
    if cfg.n_gt_points is not None and len(pts) > cfg.n_gt_points:
        pts = pts[np.sort(rng.choice(len(pts), size=cfg.n_gt_points, replace=False))]
    return np.asarray(pts, dtype=np.float64)


def _check_normalisation(model: VirdoModel, obj: Any, idx: int, rtol: float) -> None:
    info = model.objects[idx]
    c_ds = np.asarray(obj.center_m, dtype=np.float64).reshape(-1)
    s_ds = float(obj.scale_m)
    tol = rtol * max(s_ds, 1e-12)
    if c_ds.shape != (3,) or not (abs(info.scale_m - s_ds) <= tol and np.all(np.abs(info.center_m - c_ds) <= tol)):
        raise DatasetError(
            f"object {obj.name!r}: the model's normalisation (center_m {info.center_m.tolist()}, scale_m "
            f"{info.scale_m}) differs from the dataset's (center_m {c_ds.tolist()}, scale_m {s_ds}); "
            "was the model trained on another dataset?"
        )


def _model_index(model: VirdoModel, name: str) -> int:
    if name not in model.object_names:
        raise DatasetError(
            f"dataset object {name!r} is not in the model (the model knows {', '.join(model.object_names)})"
        )
    return model.object_index(name)


def _deform_params(
    model: VirdoModel,
    arrays: Mapping[str, np.ndarray],
    idx: int,
    where: str,
    *,
    z: torch.Tensor | None = None,
    u: torch.Tensor | None = None,
) -> tuple[HypoParams, torch.Tensor, torch.Tensor]:
    """θ_d of a BC from its contact set and reaction force (or from a given force code z (1, m) and force u
    (1, 3) N); also returns z and u."""
    import torch

    with torch.no_grad():
        if z is None or u is None:
            Q = _array(arrays, "contact_points", where, ndim=2, shape_tail=(3,))
            if len(Q) == 0:
                raise DatasetError(f"{where}: contact_points is empty")
            u_np = _array(arrays, "reaction_N", where, shape_tail=(3,)).reshape(3)
            Qt = torch.from_numpy(np.ascontiguousarray(Q, dtype=np.float32)).unsqueeze(0)
            u = torch.from_numpy(u_np.astype(np.float32)).unsqueeze(0)
            z = model.force_code(model.contact_feature(Qt, None), u)
        return model.deform_params(z, torch.tensor([idx]), u), z, u
