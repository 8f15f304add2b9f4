"""Table I of the VIRDO paper for a model on a dataset split, and force-code interpolation (paper Fig. 6b).

:func:`evaluate` reconstructs every nominal shape (one per object) and every deformed shape of the split
(one per boundary condition, BC) and computes, per shape, the metrics of :mod:`virdo_est.metrics`:

- ``cd`` (bidirectional mean squared Chamfer distance, the paper's formula) and ``cd_one_sided`` (the public
  notebook's GT → reconstruction variant), normalised frame, between ``n_recon_points`` points sampled on the
  marching-cubes surface of the SDF grid (:mod:`virdo_est.meshing`, ``resolution``³ over ``[-1, 1]³``) and the
  ground-truth surface points; ``cd_m2`` = ``cd × scale_m²``;
- ``l1_surface`` / ``l1_off``: mean ``|s − s*|`` over the file's on-surface / off-surface query points, and
  ``l1_surface_m`` / ``l1_off_m`` = ``× scale_m`` (metres);
- deformed shapes only: ``correspondence_err_m``, the mean ‖``deformed_positions``(nominal surface node) −
  true deformed node‖ in metres, using the dataset's node correspondence (row i of ``surface_nodes`` in
  ``nominal.npz`` and in the BC file is the same FEM node).

The blocks ``nominal`` and ``deformed`` are means over shapes (the paper averages per shape); values are
unscaled (the paper's ×10³ is for tables only, see :meth:`EvaluationResult.table`). The deformed shapes use
the BC's contact set Q (``contact_points``) and fixture reaction u (``reaction_N``) as the model inputs, i.e.
the trained (train split) or unseen (test split) contact formations. The nominal block is the same in both
splits: the dataset has one nominal shape per object, which the model was trained on.

A deviation from the public notebook, stated: its one-sided CD divides the sum by a fixed 5,600; here every CD
is a true mean over the points it sums (see :mod:`virdo_est.metrics`). The notebook's sampling (a random 5,600
marching-cubes vertices, seed 300) is the default; ``sample_mode="area"`` samples the surface uniformly.

:func:`interpolate` decodes force codes ``z(t) = (1 − t)·z_A + t·z_B`` between (and beyond) two BCs A and B
of the same object, writes one mesh per ``t`` (PLY, metres, object frame), a PNG strip (two orthographic views
per ``t``) and a JSON summary with the deflection of each code.

The parts live in :mod:`virdo_est.evaluation`: ``config`` (:class:`EvaluateConfig`), ``inputs`` (the dataset
view, array checks, θ_d of a BC), ``table`` (:func:`evaluate`), ``deflection`` (tip deflections and the bend at
rest), ``results`` (the result types, JSON, the text table), ``interpolation`` (:func:`interpolate`) and
``figures`` (orthographic renders, the strip). This module keeps their public names in one place.
"""

from __future__ import annotations

from virdo_est.evaluation.config import EvaluateConfig, Split
from virdo_est.evaluation.deflection import TipDeflection, summarise_deflections, tip_deflections
from virdo_est.evaluation.figures import render_orthographic
from virdo_est.evaluation.inputs import BCLike, DatasetLike, ObjectLike
from virdo_est.evaluation.interpolation import InterpolationResult, InterpolationStep, interpolate, parse_bc_ref
from virdo_est.evaluation.results import EvaluationResult, ShapeResult, write_json
from virdo_est.evaluation.table import evaluate

__all__ = [
    "BCLike",
    "DatasetLike",
    "EvaluateConfig",
    "EvaluationResult",
    "InterpolationResult",
    "InterpolationStep",
    "ObjectLike",
    "ShapeResult",
    "Split",
    "TipDeflection",
    "evaluate",
    "interpolate",
    "parse_bc_ref",
    "render_orthographic",
    "summarise_deflections",
    "tip_deflections",
    "write_json",
]
