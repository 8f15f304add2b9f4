"""Images of meshes for the evaluation outputs: shaded orthographic views (Open3D ray casting) and the
interpolation strip.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from virdo_est.files import atomic_write_figure
from virdo_est.meshing import SurfaceMesh


def render_orthographic(
    mesh: SurfaceMesh, *, view: Literal["side", "top"], bounds: np.ndarray, pixels: int = 240
) -> np.ndarray:
    """A shaded orthographic image of ``mesh`` (Open3D ray casting, no display needed).

    view: ``"side"`` looks along +y (x right, z up), ``"top"`` along −z (x right, y up); bounds (2, 3) is the
    box to frame, in the mesh's frame. Returns (H, W) float32 in [0, 1] (1 = background).
    """
    import open3d as o3d

    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    size = hi - lo
    a0, a1, ad, sign = (0, 2, 1, 1.0) if view == "side" else (0, 1, 2, -1.0)
    span = max(size[a0], size[a1]) * 1.05
    w = pixels
    h = max(round(0.3 * pixels), round(pixels * size[a1] * 1.05 / span))  # a thin tool still gets a readable panel
    img = np.ones((h, w), np.float32)
    if mesh.is_empty:
        return img
    c = (lo + hi) / 2
    us = c[a0] + (np.arange(w) + 0.5 - w / 2) * span / w
    vs = c[a1] + (h / 2 - np.arange(h) - 0.5) * span / w
    U, V = np.meshgrid(us, vs)
    rays = np.zeros((h, w, 6), np.float32)
    rays[..., a0] = U
    rays[..., a1] = V
    rays[..., ad] = lo[ad] - 1.0 if sign > 0 else hi[ad] + 1.0
    rays[..., 3 + ad] = sign
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.faces, np.uint32)),
    )
    ans = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    n = ans["primitive_normals"].numpy()
    light = np.zeros(3)
    light[ad] = -sign
    light[a1] = 0.6
    light /= np.linalg.norm(light)
    shade = np.abs(n @ light)
    img[hit] = (0.15 + 0.7 * shade[hit]).astype(np.float32)
    return img


def _render_strip(meshes: Sequence[SurfaceMesh], ts: Sequence[float], path: Path, *, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    pts = [m.vertices for m in meshes if not m.is_empty]
    if pts:
        allp = np.concatenate(pts)
        bounds = np.stack([allp.min(axis=0), allp.max(axis=0)])
    else:
        bounds = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    n = len(meshes)
    fig, axes = plt.subplots(2, n, figsize=(2.4 * n, 4.2), squeeze=False)
    for j, (m, t) in enumerate(zip(meshes, ts, strict=True)):
        for i, view in enumerate(("side", "top")):
            ax = axes[i][j]
            ax.imshow(render_orthographic(m, view=view, bounds=bounds), cmap="gray", vmin=0, vmax=1)  # type: ignore[arg-type]
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                label = "A" if abs(t) < 1e-9 else "B" if abs(t - 1) < 1e-9 else ""
                ax.set_title(f"t = {t:+.2f} {label}".strip(), fontsize=9)
            if j == 0:
                ax.set_ylabel("side (x–z)" if view == "side" else "top (x–y)", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return atomic_write_figure(fig, path, dpi=100)
