"""virdo_est: VIRDO, an implicit signed-distance model of elastically deformable objects, and its estimator.

The notebook API (names are imported lazily, so ``import virdo_est`` stays cheap)::

    import virdo_est
    model = virdo_est.load_model()            # the default model shipped in the package
    est = virdo_est.Estimator(model, object="spatula")
    shape = est.step(points, wrench, t_ns)    # points (N, 3) metres, object frame; wrench (6,) N, N·m
"""

from __future__ import annotations

import os

import lazy_loader

# torch and open3d each bring an OpenMP runtime whose idle threads spin for a while after every parallel region;
# alternating the two per frame (crop, then solve) made the first torch call after each crop 10-40x slower here
# (linearisation 2-3 ms -> 80-100 ms; replay 9 -> 18 frames/s with this). Passive waiting removes it. Set before
# torch loads; a value the user exported is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

# The public names are those of __init__.pyi (editors and type checkers read it), each imported on first use.
__getattr__, _stub_dir, __all__ = lazy_loader.attach_stub(__name__, __file__)
__all__ += ["__version__"]


def __dir__() -> list[str]:
    return sorted(__all__)
