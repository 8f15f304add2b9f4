"""The settings of :func:`~virdo_est.evaluation.table.evaluate` and of the tip deflections
(:class:`EvaluateConfig`), and the split names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from virdo_est.errors import ConfigError
from virdo_est.meshing import GridConfig

Split = Literal["train", "test"]


@dataclass(frozen=True)
class EvaluateConfig:
    """How :func:`evaluate` reconstructs and compares shapes."""

    grid: GridConfig = field(default_factory=GridConfig)
    """The SDF grid (resolution 256 by default, the paper's 400 as an option; narrow-band evaluation)."""
    n_recon_points: int = 5600
    """Points taken on each reconstructed surface for the Chamfer distances (the paper: 5.6k)."""
    n_gt_points: int | None = None
    """Ground-truth surface points per shape (a random subset); None: all of them."""
    gt_source: Literal["on_surface_queries", "surface_nodes"] = "on_surface_queries"
    """Ground-truth surface points: the file's on-surface query points (the paper's gt == 0 set) or its FEM
    ``surface_nodes``; the first falls back to the second when a file has no on-surface query point."""
    sample_mode: Literal["vertices", "area"] = "vertices"
    """How reconstruction points are taken: random marching-cubes vertices (the notebook) or area-uniform."""
    mc_method: Literal["skimage", "open3d"] = "skimage"
    """Marching-cubes implementation (same mesh; Open3D is faster)."""
    seed: int = 300
    """Seed of the point sampling (the notebook uses 300); each shape draws from its own stream."""
    query_chunk: int = 1 << 16
    """Query points per model call for the L1 metrics."""
    correspondence_tol: float = 1e-6
    """Residual tolerance of ``deformed_positions`` (normalised units)."""
    correspondence_max_iter: int = 50
    """Newton iterations of ``deformed_positions``."""
    normalisation_rtol: float = 1e-3
    """Largest difference allowed between the model's and the dataset's center_m / scale_m, as a fraction of
    scale_m (the metrics use the dataset's frame; 1e-3 biases a CD by < 1e-6 normalised units², and admits
    the ~3e-4 the spoon's centre moves between the quick and the full mesh)."""

    def __post_init__(self) -> None:
        if self.n_recon_points < 1:
            raise ConfigError(f"evaluate: n_recon_points must be ≥ 1, got {self.n_recon_points!r}")
        if self.n_gt_points is not None and self.n_gt_points < 1:
            raise ConfigError(f"evaluate: n_gt_points must be ≥ 1 or None, got {self.n_gt_points!r}")
        if self.gt_source not in ("on_surface_queries", "surface_nodes"):
            raise ConfigError(f"evaluate: unknown gt_source {self.gt_source!r}")
        if self.sample_mode not in ("vertices", "area"):
            raise ConfigError(f"evaluate: unknown sample_mode {self.sample_mode!r}")
        if self.mc_method not in ("skimage", "open3d"):
            raise ConfigError(f"evaluate: unknown mc_method {self.mc_method!r}")
