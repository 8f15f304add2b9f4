"""Evaluation sequences for the estimator: partial views that move smoothly over time, with ground truth.

Two kinds:

* :func:`dataset_sequence` — from a dataset's (held-out) BCs of one object. The FEM displacement of a BC is
  ``u_b = deformed_b − nominal`` (same vertices, same order); a frame blends two BCs' displacements and
  reaction forces with a smooth weight (``w = ½ − ½ cos(π s)``), so the sequence rests at each BC in turn and
  moves between them without jumps. For linear elasticity that blend is the exact response to the blended
  load (superposition); for the dataset's geometrically nonlinear FEM it is a close approximation at these
  strains. Each frame is rendered from one pinhole camera (``virdo_est.render``, open3d raycasting, with the
  depth sensor's noise, dropout and self-occlusion), back-projected to the object frame.
* :func:`model_sequence` — points on the model's own deformed zero level set for known latent codes (exact
  ground truth for c), with SDF noise of a chosen σ: the oracle for the solver and filter.

Units: metres and newtons, object frame; times are int nanoseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from virdo_est.errors import ConfigError, VirdoError
from virdo_est.model import HypoParams, VirdoModel

__all__ = [
    "SequenceFrame",
    "ViewConfig",
    "blend_weights",
    "dataset_sequence",
    "model_sequence",
    "project_to_level_set",
]


@dataclass(frozen=True)
class SequenceFrame:
    """One frame of an evaluation sequence.

    ``points_m`` (N, 3) float32 metres, object frame (the partial view); ``force_N`` (3,) float64 newtons,
    object frame (the fixture's reaction u); ``t_ns``; ``truth_vertices_m`` (V, 3) float64 metres, the true
    deformed mesh (same topology as ``truth_faces``); ``camera_origin_m`` (3,) the camera centre in the object
    frame; ``truth_latent`` (k,) where known (model sequences), else None; ``source`` says what was blended.
    """

    points_m: np.ndarray
    force_N: np.ndarray  # noqa: N815 (the interface's name)
    t_ns: int
    truth_vertices_m: np.ndarray
    truth_faces: np.ndarray
    camera_origin_m: np.ndarray
    truth_latent: np.ndarray | None = None
    source: str = ""


def blend_weights(n_frames: int, n_keys: int, *, hold: float = 0.3) -> list[tuple[int, int, float]]:
    """Per frame ``(key_a, key_b, w)``: the shape is ``(1 − w)·key_a + w·key_b``.

    The frames visit ``n_keys`` key shapes in order; a fraction ``hold`` of each segment rests at the key,
    the rest moves with the smooth ramp ``w = ½ − ½ cos(π s)`` (zero velocity at both ends).
    """
    if n_frames < 1 or n_keys < 1:
        raise ConfigError(f"blend_weights: n_frames and n_keys must be >= 1, got {n_frames}, {n_keys}")
    if n_keys == 1:
        return [(0, 0, 0.0)] * n_frames
    seg = (n_frames - 1) / (n_keys - 1)
    out = []
    for i in range(n_frames):
        pos = i / seg if seg > 0 else 0.0
        a = min(int(np.floor(pos)), n_keys - 2)
        s = pos - a
        s = 0.0 if s <= hold / 2 else 1.0 if s >= 1 - hold / 2 else (s - hold / 2) / (1 - hold)
        out.append((a, a + 1, float(0.5 - 0.5 * np.cos(np.pi * s))))
    return out


@dataclass(frozen=True)
class ViewConfig:
    """The camera of a dataset sequence: it looks at the object's centre from a fixed direction."""

    direction: tuple[float, float, float] = (0.35, -0.8, 0.5)
    """Direction from the object centre to the camera, object frame (normalised internally)."""
    distance_m: float | None = None
    """Camera distance; None: 1.6 × the object's length (the whole tool in view)."""
    width: int = 320
    """Image width, pixels (a smaller image keeps sequences fast; f scales with it)."""
    height: int = 240
    """Image height, pixels."""
    noise: bool = True
    """Apply the depth sensor's noise and dropout (``render.DepthNoiseConfig``)."""
    noise_scale: float = 1.0
    """Multiply the stereo disparity noise by this (1 = a D435-like sensor)."""
    occluder: bool = True
    """Put a gripper-like block around the handle (x ≤ 3 cm) that hides part of it, as a robot hand does."""


def dataset_sequence(
    dataset: object,
    object_name: str,
    *,
    bcs: Sequence[int] | None = None,
    split: str = "test",
    n_frames: int = 60,
    fps: float = 30.0,
    start_nominal: bool = True,
    view: ViewConfig | None = None,
    rng: np.random.Generator | None = None,
) -> list[SequenceFrame]:
    """A partial-view sequence that moves smoothly between BCs of ``object_name``.

    dataset: a ``virdo_est.dataset.Dataset``; bcs: the BC numbers to visit (default: every BC of ``split``);
    start_nominal: begin at the unloaded shape. Returns ``n_frames`` frames at ``fps``.
    """
    from virdo_est import render

    view = view or ViewConfig()
    rng = rng or np.random.default_rng(0)
    obj = dataset.object(object_name)  # type: ignore[attr-defined]
    entries = [b for b in dataset.bcs if b.object == object_name and (bcs is not None or b.split == split)]  # type: ignore[attr-defined]
    if bcs is not None:
        by_bc = {b.bc: b for b in entries}
        missing = [b for b in bcs if b not in by_bc]
        if missing:
            raise VirdoError(f"dataset_sequence: object {object_name!r} has no BC {missing[0]}")
        entries = [by_bc[b] for b in bcs]
    if not entries:
        raise VirdoError(f"dataset_sequence: object {object_name!r} has no {split!r} BCs")
    nominal = obj.nominal()
    V0 = np.asarray(nominal["mesh_vertices_m"], dtype=np.float64)
    faces = np.asarray(nominal["mesh_faces"], dtype=np.int32)
    disp = [np.zeros_like(V0)] if start_nominal else []
    forces = [np.zeros(3)] if start_nominal else []
    names = ["nominal"] if start_nominal else []
    for b in entries:
        arr = b.arrays()
        Vb = np.asarray(arr["mesh_vertices_m"], dtype=np.float64)
        if Vb.shape != V0.shape:
            raise VirdoError(f"dataset_sequence: BC {b.bc} mesh has {Vb.shape} vertices, nominal {V0.shape}")
        disp.append(Vb - V0)
        forces.append(np.asarray(b.reaction_N, dtype=np.float64))
        names.append(f"bc{b.bc}")
    # camera
    lo, hi = V0.min(0), V0.max(0)
    centre = 0.5 * (lo + hi)
    length = float(np.max(hi - lo))
    d = np.asarray(view.direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    eye = centre + d * (view.distance_m if view.distance_m is not None else 1.6 * length)
    T = render.look_at(eye=eye, target=centre)
    f = 615.0 * view.width / 640.0
    K = render.CameraIntrinsics(width=view.width, height=view.height, fx=f, fy=f, cx=(view.width - 1) / 2,
                                cy=(view.height - 1) / 2)
    noise = None
    if view.noise:
        base = render.DepthNoiseConfig()
        noise = render.DepthNoiseConfig(subpixel_px=base.subpixel_px * view.noise_scale)
    occluders = []
    if view.occluder:
        occluders.append(_grip_block(V0))
    frames = []
    for i, (a, b, w) in enumerate(blend_weights(n_frames, len(disp))):
        V = V0 + (1 - w) * disp[a] + w * disp[b]
        u = (1 - w) * forces[a] + w * forces[b]
        pts = render.render_partial_view(V, faces, intrinsics=K, T_mesh_cam=T, noise=noise, rng=rng,
                                         occluders=occluders)
        frames.append(SequenceFrame(
            points_m=np.asarray(pts, dtype=np.float32), force_N=u, t_ns=round(i * 1e9 / fps), truth_vertices_m=V,
            truth_faces=faces, camera_origin_m=eye.copy(), source=f"{names[a]}→{names[b]} w={w:.2f}",
        ))
    return frames


def _grip_block(V0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box around the handle end (x ≤ min x + 3 cm) a bit larger than the tool's cross-section there."""
    import trimesh

    x0 = float(V0[:, 0].min())
    sel = V0[:, 0] <= x0 + 0.03
    lo, hi = V0[sel].min(0), V0[sel].max(0)
    pad = 0.01
    ext = np.array([0.03 + pad, hi[1] - lo[1] + 2 * pad, hi[2] - lo[2] + 2 * pad])
    ctr = np.array([x0 + 0.015 - pad / 2, 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])])
    box = trimesh.creation.box(extents=ext)
    return np.asarray(box.vertices) + ctr, np.asarray(box.faces)


# ----------------------------------------------------------------------------------------------- model-made


def project_to_level_set(
    model: VirdoModel,
    theta_o: HypoParams,
    theta_d: HypoParams,
    x0: np.ndarray,
    levels: np.ndarray,
    *,
    iterations: int = 30,
    tol: float = 1e-7,
) -> tuple[np.ndarray, np.ndarray]:
    """Move points x0 (N, 3) (normalised) onto the level sets s(x) = levels (N,) by Newton steps along ∇s.

    Returns (points (N, 3) float32, converged (N,) bool: |s − level| ≤ tol), in float64 internally.
    """
    to64 = theta_o.to(torch.float64)
    td64 = theta_d.to(torch.float64)
    x = torch.as_tensor(np.asarray(x0, dtype=np.float64))[None]
    lv = torch.as_tensor(np.asarray(levels, dtype=np.float64))
    for _ in range(iterations):
        x = x.detach().requires_grad_(True)
        s = model.sdf_deformed(x, to64, td64)[0]
        (g,) = torch.autograd.grad(s.sum(), x)
        g = g[0]
        with torch.no_grad():
            x = x - ((s - lv) / (g * g).sum(1).clamp_min(1e-12))[None, :, None] * g[None]
    with torch.no_grad():
        s = model.sdf_deformed(x, to64, td64)[0]
    ok = ((s - lv).abs() <= tol).numpy()
    return x[0].detach().numpy().astype(np.float32), ok


def model_sequence(
    model: VirdoModel,
    object_name: str,
    codes: np.ndarray,
    forces_N: np.ndarray,
    *,
    n_points: int = 400,
    noise_sigma: float = 1e-3,
    view_dir: Sequence[float] = (0.0, 0.0, 1.0),
    fps: float = 30.0,
    rng: np.random.Generator | None = None,
) -> list[SequenceFrame]:
    """Frames whose points lie on the model's own deformed shape for known codes (the solver's oracle).

    codes (T, k) latent c per frame; forces_N (T, 3) newtons. Points start on the nominal mesh (vertices and
    random points of its faces) on the side facing ``view_dir`` (object frame; a partial view) and are
    projected onto s(x; c_t) = ε with ε ~ N(0, noise_sigma²) (normalised units). ``truth_vertices_m`` is the
    model's own deformed mesh (``deformed_positions``); points that fail to converge are dropped.
    """
    rng = rng or np.random.default_rng(0)
    idx = model.object_index(object_name)
    info = model.objects[idx]
    codes = np.asarray(codes, dtype=np.float64)
    forces_N = np.asarray(forces_N, dtype=np.float64)
    if codes.ndim != 2 or codes.shape[1] != model.config.contact_dim or forces_N.shape != (len(codes), 3):
        raise VirdoError(f"model_sequence: codes must be (T, k) and forces (T, 3), got {codes.shape}, "
                         f"{forces_N.shape}")
    V = np.asarray(info.mesh_vertices, dtype=np.float64)
    F = np.asarray(info.mesh_faces)
    vd = np.asarray(view_dir, dtype=np.float64)
    vd = vd / np.linalg.norm(vd)
    with torch.no_grad():
        theta_o = model.object_params([idx])
    centre = 0.5 * (V.min(0) + V.max(0))
    frames = []
    for t, (c, u) in enumerate(zip(codes, forces_N, strict=True)):
        bary = rng.dirichlet(np.ones(3), size=3 * n_points)
        tri = F[rng.integers(0, len(F), size=3 * n_points)]
        cand = np.einsum("nj,njk->nk", bary, V[tri]) if len(F) else V
        cand = cand[(cand - centre) @ vd > 0][:n_points]
        with torch.no_grad():
            theta_d = model.deform_params_from_contact(
                torch.as_tensor(c, dtype=torch.float32)[None], torch.as_tensor(u, dtype=torch.float32)[None], [idx]
            )
        eps = rng.normal(0.0, noise_sigma, len(cand))
        x, ok = project_to_level_set(model, theta_o, theta_d, cand, eps)
        with torch.no_grad():
            xv, _ = model.deformed_positions(torch.as_tensor(V, dtype=torch.float32)[None], theta_d)
        frames.append(SequenceFrame(
            points_m=info.to_metres(x[ok]).astype(np.float32), force_N=u.copy(), t_ns=round(t * 1e9 / fps),
            truth_vertices_m=info.to_metres(xv[0].numpy()), truth_faces=F.astype(np.int32),
            camera_origin_m=info.to_metres(centre + 3.0 * vd), truth_latent=c.copy(), source="model",
        ))
    return frames
