"""virdo_est: VIRDO, an implicit signed-distance model of elastically deformable objects, and its estimator.

The notebook API (names are imported lazily, so ``import virdo_est`` stays cheap)::

    import virdo_est
    model = virdo_est.load_model()            # the default model shipped in the package
    est = virdo_est.Estimator(model, object="spatula")
    shape = est.step(points, wrench, t_ns)    # points (N, 3) metres, object frame; wrench (6,) N, N·m
"""

from __future__ import annotations

import importlib
import os
from typing import Any

# torch and open3d each bring an OpenMP runtime whose idle threads spin for a while after every parallel region;
# alternating the two per frame (crop, then solve) made the first torch call after each crop 10-40x slower here
# (linearisation 2-3 ms -> 80-100 ms; replay 9 -> 18 frames/s with this). Passive waiting removes it. Set before
# torch loads; a value the user exported is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    "load_model": "virdo_est.model.io",
    "save_model": "virdo_est.model.io",
    "VirdoModel": "virdo_est.model",
    "ModelConfig": "virdo_est.model",
    "load_dataset": "virdo_est.dataset",
    "Estimator": "virdo_est.estimator",
    "EstimatorConfig": "virdo_est.estimator",
    "ShapeEstimate": "virdo_est.estimator",
    "latent_prior_from_dataset": "virdo_est.estimator",
}

__all__ = [  # noqa: RUF022 (the lazy names, in the order above)
    "__version__",
    "load_model",
    "save_model",
    "VirdoModel",
    "ModelConfig",
    "load_dataset",
    "Estimator",
    "EstimatorConfig",
    "ShapeEstimate",
    "latent_prior_from_dataset",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'virdo_est' has no attribute {name!r}")
