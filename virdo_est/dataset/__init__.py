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

import lazy_loader

# The public names are those of __init__.pyi (editors and type checkers read it), each imported on first use.
__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)
