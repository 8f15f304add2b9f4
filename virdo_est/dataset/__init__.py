"""Finite-element datasets of elastic tools (VIRDO-style), and the FEM used to make them.

* Geometry: :func:`build_tool` (built-in procedural tools, ``BUILTIN_TOOLS``), :func:`cantilever_strip`,
  :class:`Tool`, :class:`Box`, :class:`Material` / ``MATERIALS`` (:mod:`.tools`, meshing in :mod:`.mesh`).
* FEM: :class:`ElasticModel` (P2 tetrahedra, factorised once per tool and fixture), :class:`Solution`,
  :class:`Load` (:mod:`.fem`; its docstring documents the API the session simulator uses).
* Dataset: :func:`load_dataset` -> :class:`Dataset` (:mod:`.store`), :func:`make_dataset` (:mod:`.build`),
  the user's mesh + TOML spec (:mod:`.spec`), SDF sampling (:mod:`.sdf`).

Names are imported lazily so ``import virdo_est.dataset`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY: dict[str, str] = {
    "Box": "virdo_est.dataset.tools",
    "Material": "virdo_est.dataset.tools",
    "MATERIALS": "virdo_est.dataset.tools",
    "Tool": "virdo_est.dataset.tools",
    "BUILTIN_TOOLS": "virdo_est.dataset.tools",
    "build_tool": "virdo_est.dataset.tools",
    "cantilever_strip": "virdo_est.dataset.tools",
    "vertex_normals": "virdo_est.dataset.tools",
    "MeshConfig": "virdo_est.dataset.mesh",
    "TetMesh": "virdo_est.dataset.mesh",
    "ElasticModel": "virdo_est.dataset.fem",
    "Solution": "virdo_est.dataset.fem",
    "Load": "virdo_est.dataset.fem",
    "load_dataset": "virdo_est.dataset.store",
    "Dataset": "virdo_est.dataset.store",
    "ObjectEntry": "virdo_est.dataset.store",
    "BCEntry": "virdo_est.dataset.store",
    "make_dataset": "virdo_est.dataset.build",
    "BuildConfig": "virdo_est.dataset.build",
    "load_spec": "virdo_est.dataset.spec",
    "ToolSpec": "virdo_est.dataset.spec",
    "SdfConfig": "virdo_est.dataset.sdf",
    "sample_sdf": "virdo_est.dataset.sdf",
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'virdo_est.dataset' has no attribute {name!r}")
