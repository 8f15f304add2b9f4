"""The VIRDO model: object module O, force module F and deformation module D (Wi et al., ICRA 2022).

Everything here works in the *normalised object frame* (``x_norm = (x_m - center_m) / scale_m``), float32,
batched over B scenes and N points:

* θ_o = Ψ_o(α_i): the object hypo-network O(x) = SDF of the nominal shape (negative inside).
* c = ReLU(fc1(PointNet(Q))): the contact feature (k) (``config.contact_activation``: or a leaky ReLU);
  z = fc2([c ; (u - u_mean) / u_std]): the force code (m).
* θ_d = Ψ_d([z ; α_i]): the deformation hypo-network D(x) ∈ R³; the deformed SDF is s(x) = O(x + D(x)).
* With ``config.deform_head == "linear"``: z = fc2(c) (no force), the hypo-network has 9 outputs J(x) (3×3 per
  point) and D(x) = J(x)·ũ with ũ = u / u_std. For a given ũ that is an ordinary 3-output hypo-network whose
  last layer is the 9-output one contracted with ũ (:func:`fold_load`), so every consumer of θ_d (the SDF, its
  tangents, the inverse deformation) is the same for both heads: θ_d is returned already folded.

Structure for latent inference (the estimator optimises c with α and u known): z is affine in c and Ψ_d's
first layers are affine, so θ_d(c) is piecewise affine. :meth:`VirdoModel.deform_params_from_contact` gives
θ_d as a differentiable function of c, :meth:`VirdoModel.deform_params_jacobian` its exact Jacobian along the
k directions (tangent HypoParams), and :meth:`VirdoModel.sdf_deformed_jacobian` the exact (B, N, k) Jacobian
of s(x) with respect to c in k forward-mode passes (no autograd graph needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor, nn

from virdo_est.errors import ConfigError
from virdo_est.model.config import ModelConfig
from virdo_est.model.hyper import HyperNetwork, HypoParams, hypo_forward, hypo_forward_tangent, layer_shapes
from virdo_est.model.pointnet import PointNet


@dataclass(frozen=True)
class ObjectInfo:
    """One object of the model's object table.

    name: unique name; center_m (3,) float64 metres, object frame; scale_m: float metres (normalised =
    (x_m - center_m) / scale_m); mesh_vertices (V, 3) float32 normalised frame, nominal shape;
    mesh_faces (F, 3) int32; code_mean / code_std (k,) float64 or None: mean and std of the contact features
    c = ReLU(fc1(PointNet(Q))) over the object's training BCs (the estimator's default prior on c; None in
    files written before they were recorded). fixture_box_m (6,) float64 or None: ``[xmin, ymin, zmin, xmax,
    ymax, zmax]`` metres, object frame, the box the fixture (gripper) clamps (from the dataset: the spec's
    ``[fixture]`` or the built-in recipe); replay excludes it from the object cloud. reaction_lo_N /
    reaction_hi_N (3,) float64 or None: per-axis range of the fixture reactions u over the object's training
    scenes, newtons, object frame; reaction_max_N: the largest |u| there (the estimator flags forces outside).
    code_samples (n, k) float64 or None: the contact features c of the object's training BCs themselves (the
    estimator's candidate starts of a cold solve; None in files written before they were recorded).
    reaction_moment_N2 (3, 3) float64 or None: the training reactions' second moment (1/n) Σ u uᵀ, N²: the
    force directions the model was trained on (the estimator drops a measured force's part along the others).
    shape_vertices (V', 3) float32 normalised / shape_faces (F', 3) int32 / shape_params (max_vertices,
    max_edge_m) or None: the estimator's per-frame mesh (:func:`virdo_est.meshing.shape_mesh` of the nominal
    mesh, made by ``train`` with those settings), so that an estimator with the same ``ShapeConfig`` need not
    decimate it (None in files written before they were recorded: it is made on loading).
    """

    name: str
    center_m: np.ndarray
    scale_m: float
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    code_mean: np.ndarray | None = None
    code_std: np.ndarray | None = None
    fixture_box_m: np.ndarray | None = None
    reaction_lo_N: np.ndarray | None = None  # noqa: N815 (unit suffix)
    reaction_hi_N: np.ndarray | None = None  # noqa: N815 (unit suffix)
    reaction_max_N: float | None = None  # noqa: N815 (unit suffix)
    code_samples: np.ndarray | None = None
    reaction_moment_N2: np.ndarray | None = None  # noqa: N815 (unit suffix)
    shape_vertices: np.ndarray | None = None
    shape_faces: np.ndarray | None = None
    shape_params: tuple[int | None, float] | None = None

    def __post_init__(self) -> None:
        center = np.asarray(self.center_m, dtype=np.float64)
        verts = np.asarray(self.mesh_vertices, dtype=np.float32)
        faces = np.asarray(self.mesh_faces)
        if not self.name:
            raise ConfigError("object table: an object has an empty name")
        if center.shape != (3,):
            raise ConfigError(f"object {self.name!r}: center_m must be (3,), got {center.shape}")
        if not (np.isfinite(self.scale_m) and float(self.scale_m) > 0):
            raise ConfigError(f"object {self.name!r}: scale_m must be positive, got {self.scale_m!r}")
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ConfigError(f"object {self.name!r}: mesh_vertices must be (V, 3), got {verts.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise ConfigError(f"object {self.name!r}: mesh_faces must be integer (F, 3), got {faces.dtype} "
                              f"{faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
            raise ConfigError(f"object {self.name!r}: mesh_faces index outside the {len(verts)} vertices")
        object.__setattr__(self, "center_m", center)
        object.__setattr__(self, "scale_m", float(self.scale_m))
        object.__setattr__(self, "mesh_vertices", verts)
        object.__setattr__(self, "mesh_faces", faces.astype(np.int32))
        if (self.code_mean is None) != (self.code_std is None):
            raise ConfigError(f"object {self.name!r}: code_mean and code_std come together or not at all")
        if self.code_mean is not None and self.code_std is not None:
            m = np.asarray(self.code_mean, dtype=np.float64).reshape(-1)
            sd = np.asarray(self.code_std, dtype=np.float64).reshape(-1)
            if m.shape != sd.shape or not (np.all(np.isfinite(m)) and np.all(np.isfinite(sd)) and np.all(sd >= 0)):
                raise ConfigError(f"object {self.name!r}: code_mean/code_std must be finite, of one length, std >= 0")
            object.__setattr__(self, "code_mean", m)
            object.__setattr__(self, "code_std", sd)
        if self.code_samples is not None:
            cs = np.asarray(self.code_samples, dtype=np.float64)
            if cs.ndim != 2 or cs.shape[0] == 0 or not np.all(np.isfinite(cs)):
                raise ConfigError(f"object {self.name!r}: code_samples must be a finite non-empty (n, k) array")
            if self.code_mean is not None and cs.shape[1] != len(self.code_mean):
                raise ConfigError(f"object {self.name!r}: code_samples have {cs.shape[1]} values, code_mean "
                                  f"{len(self.code_mean)}")
            object.__setattr__(self, "code_samples", cs)
        if self.reaction_moment_N2 is not None:
            mom = np.asarray(self.reaction_moment_N2, dtype=np.float64)
            if mom.shape != (3, 3) or not np.all(np.isfinite(mom)) or not np.allclose(mom, mom.T):
                raise ConfigError(f"object {self.name!r}: reaction_moment_N2 must be a finite symmetric 3x3 matrix")
            object.__setattr__(self, "reaction_moment_N2", mom)
        if self.fixture_box_m is not None:
            box = np.asarray(self.fixture_box_m, dtype=np.float64).reshape(-1)
            if box.shape != (6,) or not np.all(np.isfinite(box)) or not np.all(box[3:] > box[:3]):
                raise ConfigError(f"object {self.name!r}: fixture_box_m must be [xmin, ymin, zmin, xmax, ymax, zmax] "
                                  f"with max > min, got {self.fixture_box_m!r}")
            object.__setattr__(self, "fixture_box_m", box)
        if (self.reaction_lo_N is None) != (self.reaction_hi_N is None):
            raise ConfigError(f"object {self.name!r}: reaction_lo_N and reaction_hi_N come together or not at all")
        if self.reaction_lo_N is not None and self.reaction_hi_N is not None:
            lo = np.asarray(self.reaction_lo_N, dtype=np.float64).reshape(-1)
            hi = np.asarray(self.reaction_hi_N, dtype=np.float64).reshape(-1)
            if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
                                                            and np.all(hi >= lo)):
                raise ConfigError(f"object {self.name!r}: reaction_lo_N/reaction_hi_N must be finite (3,), hi >= lo")
            object.__setattr__(self, "reaction_lo_N", lo)
            object.__setattr__(self, "reaction_hi_N", hi)
        if self.reaction_max_N is not None:
            if not (np.isfinite(self.reaction_max_N) and float(self.reaction_max_N) >= 0):
                raise ConfigError(f"object {self.name!r}: reaction_max_N must be finite and >= 0")
            object.__setattr__(self, "reaction_max_N", float(self.reaction_max_N))
        if (self.shape_vertices is None) != (self.shape_faces is None) or (
                (self.shape_vertices is None) != (self.shape_params is None)):
            raise ConfigError(f"object {self.name!r}: shape_vertices, shape_faces and shape_params come together")
        if self.shape_vertices is not None and self.shape_faces is not None and self.shape_params is not None:
            sv = np.asarray(self.shape_vertices, dtype=np.float32)
            sf = np.asarray(self.shape_faces)
            if (sv.ndim != 2 or sv.shape[1] != 3 or not np.all(np.isfinite(sv)) or sf.ndim != 2
                    or sf.shape[1] != 3 or not np.issubdtype(sf.dtype, np.integer)
                    or (sf.size and (sf.min() < 0 or sf.max() >= len(sv)))):
                raise ConfigError(f"object {self.name!r}: shape_vertices (V, 3) / shape_faces (F, 3) indexing them")
            mv, me = self.shape_params
            if (mv is not None and int(mv) < 4) or not float(me) > 0:
                raise ConfigError(f"object {self.name!r}: bad shape_params {self.shape_params!r}")
            object.__setattr__(self, "shape_vertices", sv)
            object.__setattr__(self, "shape_faces", sf.astype(np.int32))
            object.__setattr__(self, "shape_params", (None if mv is None else int(mv), float(me)))

    def to_normalised(self, points_m: np.ndarray) -> np.ndarray:
        """(…, 3) metres, object frame → normalised frame, float32."""
        return ((np.asarray(points_m, dtype=np.float64) - self.center_m) / self.scale_m).astype(np.float32)

    def to_metres(self, points_norm: np.ndarray) -> np.ndarray:
        """(…, 3) normalised frame → metres, object frame, float64."""
        return np.asarray(points_norm, dtype=np.float64) * self.scale_m + self.center_m


@dataclass(frozen=True)
class ConvergenceReport:
    """Result of :meth:`VirdoModel.deformed_positions`.

    converged: every point's residual ‖x + D(x) − p‖ ≤ tol (normalised units); iterations: Newton iterations
    run; max_residual / mean_residual: over all points at the end; num_failed: points above tol.
    """

    converged: bool
    iterations: int
    max_residual: float
    mean_residual: float
    num_failed: int
    tol: float


class ForceModule(nn.Module):
    """F: PointNet(Q) → fc1 → ReLU → c (k); fc2([c ; u_normalised]) → z (m) (the linear head: fc2(c))."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.pointnet = PointNet(config.pointnet)
        self.fc1 = nn.Linear(self.pointnet.out_dim, config.contact_dim)
        force_in = 0 if config.deform_head == "linear" else 3
        self.fc2 = nn.Linear(config.contact_dim + force_in, config.force_code_dim)
        # c = ReLU(fc1(g)) has only k units: with PyTorch's symmetric bias init some start (and stay) dead,
        # and the model then ignores where the contact is. A positive bias starts every unit active.
        with torch.no_grad():
            self.fc1.bias.fill_(0.5)


class VirdoModel(nn.Module):
    """The VIRDO networks for a table of objects (see the module docstring for the maths).

    Buffers ``u_mean`` (3,) and ``u_std`` (3,) (newtons, object frame) normalise the reaction force; set them
    from the training set with :meth:`set_force_statistics`.
    """

    def __init__(self, config: ModelConfig, objects: list[ObjectInfo]) -> None:
        super().__init__()
        if not objects:
            raise ConfigError("a VirdoModel needs at least one object")
        names = [o.name for o in objects]
        if len(set(names)) != len(names):
            raise ConfigError(f"object names must be unique, got {names}")
        for o in objects:
            if o.code_mean is not None and len(o.code_mean) != config.contact_dim:
                raise ConfigError(f"object {o.name!r}: code_mean has {len(o.code_mean)} values, the model's "
                                  f"contact_dim is {config.contact_dim}")
        self.config = config
        self.objects: list[ObjectInfo] = list(objects)
        l, m = config.object_code_dim, config.force_code_dim
        self.object_codes = nn.Embedding(len(objects), l)
        nn.init.normal_(self.object_codes.weight, mean=0.0, std=config.object_code_std)
        on, dn = config.object_net, config.deform_net
        self.object_shapes = layer_shapes(3, 1, on.hidden, on.hidden_layers)
        self.linear_head = config.deform_head == "linear"
        self.deform_shapes = layer_shapes(3, 9 if self.linear_head else 3, dn.hidden, dn.hidden_layers)
        self.object_hyper = HyperNetwork(
            l, self.object_shapes, hidden=config.object_hyper.hidden,
            last_layer_scale=config.object_hyper.last_layer_scale,
        )
        self.deform_hyper = HyperNetwork(
            m + l, self.deform_shapes, hidden=config.deform_hyper.hidden,
            last_layer_scale=config.deform_hyper.last_layer_scale,
        )
        self.force: ForceModule = ForceModule(config)
        self.u_mean: Tensor
        self.u_std: Tensor
        self.register_buffer("u_mean", torch.zeros(3))
        self.register_buffer("u_std", torch.ones(3))

    # ------------------------------------------------------------------ object table
    @property
    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]

    def object_index(self, name: str) -> int:
        """Index of the object called ``name``; ConfigError listing the known names otherwise."""
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise ConfigError(f"unknown object {name!r}; the model knows {', '.join(self.object_names)}")

    def _obj_tensor(self, obj_idx: Tensor | int | list[int], batch: int | None = None) -> Tensor:
        device = self.object_codes.weight.device
        idx = torch.as_tensor(obj_idx, dtype=torch.long, device=device).reshape(-1)
        if batch is not None and idx.numel() == 1 and batch > 1:
            idx = idx.expand(batch)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= len(self.objects)):
            raise ConfigError(f"object index out of range 0..{len(self.objects) - 1}: {idx.tolist()}")
        return idx

    # ------------------------------------------------------------------ object module
    def object_params(self, obj_idx: Tensor | int | list[int]) -> HypoParams:
        """θ_o = Ψ_o(α) for obj_idx (B,) long → HypoParams of O for B scenes."""
        return self.object_hyper(self.object_codes(self._obj_tensor(obj_idx)))

    def sdf_nominal(self, x: Tensor, theta_o: HypoParams) -> Tensor:
        """O(x): x (B, N, 3) normalised → SDF (B, N), normalised units, negative inside."""
        _check_points(x, theta_o.batch_size)
        return hypo_forward(x, theta_o).squeeze(-1)

    # ------------------------------------------------------------------ force module
    def contact_codes(self, contact_sets: Sequence[np.ndarray]) -> np.ndarray:
        """c = contact_feature(Q) of each contact set ``[(Mc, 3) normalised, …]`` → (n, k) float64 (no gradient)."""
        with torch.no_grad():
            return np.stack([self.contact_feature(torch.as_tensor(np.asarray(q, np.float32))[None])[0].double().numpy()
                             for q in contact_sets])

    def record_code_statistics(self, contact_sets: dict[int, list[np.ndarray]]) -> None:
        """Set each listed object's ``code_mean`` / ``code_std``: the mean and std of c = contact_feature(Q) over
        its training contact sets ``{object index: [(Mc, 3) float32 normalised, …]}`` (the estimator's default
        prior on c), and ``code_samples``, the codes themselves. Objects not listed keep theirs."""
        k = self.config.contact_dim
        for idx, sets in contact_sets.items():
            if not sets:
                continue
            codes = self.contact_codes(sets)
            if codes.shape[1] != k:
                raise ConfigError(f"contact features have {codes.shape[1]} values, the model's k is {k}")
            self.objects[idx] = replace(
                self.objects[idx], code_mean=codes.mean(axis=0), code_std=codes.std(axis=0), code_samples=codes
            )

    def record_force_range(self, reactions: dict[int, np.ndarray]) -> None:
        """Set each listed object's ``reaction_lo_N`` / ``reaction_hi_N`` / ``reaction_max_N`` /
        ``reaction_moment_N2`` from its training reactions ``{object index: (n, 3) newtons}``. Objects not listed
        keep theirs."""
        for idx, values in reactions.items():
            u = np.asarray(values, dtype=np.float64).reshape(-1, 3)
            if len(u) == 0:
                continue
            self.objects[idx] = replace(
                self.objects[idx], reaction_lo_N=u.min(axis=0), reaction_hi_N=u.max(axis=0),
                reaction_max_N=float(np.linalg.norm(u, axis=1).max()), reaction_moment_N2=u.T @ u / len(u),
            )

    def record_shape_meshes(self, max_vertices: int | None, max_edge_m: float) -> None:
        """Set every object's ``shape_vertices`` / ``shape_faces`` / ``shape_params``: the estimator's per-frame
        mesh for those ``ShapeConfig`` settings (:func:`virdo_est.meshing.shape_mesh`)."""
        from virdo_est.meshing import shape_mesh

        for idx, obj in enumerate(self.objects):
            v, f = shape_mesh(np.asarray(obj.mesh_vertices, np.float32), np.asarray(obj.mesh_faces, np.int32),
                              max_vertices, max_edge=float(max_edge_m) / obj.scale_m)
            self.objects[idx] = replace(obj, shape_vertices=v, shape_faces=f,
                                        shape_params=(max_vertices, float(max_edge_m)))

    def contact_feature(self, Q: Tensor, mask: Tensor | None = None) -> Tensor:
        """c = ReLU(fc1(PointNet(Q))) (or a leaky ReLU, ``config.contact_activation``): Q (B, Mc, 3) normalised,
        mask (B, Mc) bool or None → (B, k)."""
        pre = self.force.fc1(self.force.pointnet(Q, mask))
        if self.config.contact_activation == "leaky_relu":
            return torch.nn.functional.leaky_relu(pre, negative_slope=0.1)
        return torch.relu(pre)

    def normalise_force(self, u_N: Tensor) -> Tensor:
        """(u − u_mean) / u_std: u_N (B, 3) newtons, object frame (fixture reaction) → (B, 3) unitless (the
        linear head: u / u_std, so that zero load stays zero)."""
        if self.linear_head:
            return u_N / self.u_std
        return (u_N - self.u_mean) / self.u_std

    def force_code(self, c: Tensor, u_N: Tensor) -> Tensor:
        """z = fc2([c ; u_normalised]) (the linear head: fc2(c)): c (B, k), u_N (B, 3) newtons → z (B, m)."""
        if c.dim() != 2 or c.shape[1] != self.config.contact_dim:
            raise ValueError(f"c must be (B, {self.config.contact_dim}), got {tuple(c.shape)}")
        if u_N.shape != (c.shape[0], 3):
            raise ValueError(f"force u must be (B, 3) = ({c.shape[0]}, 3), got {tuple(u_N.shape)}")
        if self.linear_head:
            return self.force.fc2(c)
        return self.force.fc2(torch.cat([c, self.normalise_force(u_N.to(c.dtype))], dim=1))

    def force_normalisation_note(self) -> str | None:
        """A warning for a model whose force normalisation amplifies F/T noise on some axis (per-axis
        statistics of a load set that hardly varies along it, from files written before the normalisation
        became isotropic), else None."""
        std = self.u_std.detach().double().numpy()
        if float(std.max()) <= 0 or float(std.min()) >= 0.1 * float(std.max()):
            return None
        axis = "xyz"[int(np.argmin(std))]
        return (f"per-axis force normalisation (u_std = {np.array2string(std, precision=4)} N): F/T noise along "
                f"{axis} is amplified {float(std.max() / std.min()):.0f}x relative to the other axes, which "
                "drives the deformation network outside its training range; retrain the model with this "
                "version of virdo-est (isotropic force normalisation)")

    def force_code_jacobian(self) -> Tensor:
        """dz/dc (m, k): constant, since z is affine in c (the first k columns of fc2's weight)."""
        return self.force.fc2.weight[:, : self.config.contact_dim]

    @torch.no_grad()
    def set_force_statistics(self, u_N: Tensor | np.ndarray) -> None:
        """Set the force normalisation from training reactions u_N (n, 3) newtons: u_mean = 0 and one
        isotropic scale u_std = RMS(|u|)/√3 on every axis (1 N when every reaction is zero).

        Isotropic because per-axis statistics blow up on an ordinary load set: loads that all lie in one plane
        give the third axis a std of ~0, and F/T noise along it then becomes tens of σ (measured on a user
        tool: every frame flagged; one common scale alone made every frame estimable). No mean, so that zero
        load is ũ = 0 (the linear head relies on it; for the paper head it is a plain shift of fc2's bias).
        """
        u = torch.as_tensor(np.asarray(u_N, dtype=np.float64)).reshape(-1, 3)
        if u.shape[0] == 0 or not torch.isfinite(u).all():
            raise ConfigError("force statistics need at least one finite reaction force")
        rms = float(torch.sqrt(u.pow(2).sum(1).mean() / 3.0))
        self.u_mean.zero_()
        self.u_std.fill_(rms if rms > 1e-9 else 1.0)

    # ------------------------------------------------------------------ deformation module
    def deform_params(
        self, z: Tensor, obj_idx: Tensor | int | list[int], u_N: Tensor | None = None, *,
        alpha: Tensor | None = None,
    ) -> HypoParams:
        """θ_d = Ψ_d([z ; α]): z (B, m), obj_idx (B,) (or one index for all) → HypoParams of D (3 outputs).

        u_N (B, 3) newtons: required by the linear head, whose 9-output θ is folded with ũ (:func:`fold_load`);
        ignored by the paper head (z already holds the force). alpha: the object codes (B, l) to use instead of
        the table's (training passes them detached)."""
        idx = self._obj_tensor(obj_idx, z.shape[0])
        a = self.object_codes(idx) if alpha is None else alpha
        theta = self.deform_hyper(torch.cat([z, a], dim=1))
        if not self.linear_head:
            return theta
        if u_N is None:
            raise ValueError("the linear deformation head needs the force u_N to build θ_d")
        return fold_load(theta, self.normalise_force(u_N.to(z.dtype)))

    def deform_params_from_contact(
        self, c: Tensor, u_N: Tensor, obj_idx: Tensor | int | list[int]
    ) -> HypoParams:
        """θ_d as a (differentiable) function of the contact feature: c (B, k), u_N (B, 3) newtons."""
        return self.deform_params(self.force_code(c, u_N), obj_idx, u_N)

    def deform_params_jacobian(
        self, c: Tensor, u_N: Tensor, obj_idx: Tensor | int | list[int]
    ) -> tuple[HypoParams, HypoParams]:
        """θ_d(c) and its exact Jacobian: tangent HypoParams with tensors (k, B, …), entry j = ∂θ_d/∂c_j.

        Exact because z is affine in c and each per-tensor hyper MLP has a single ReLU.
        """
        z = self.force_code(c, u_N)
        idx = self._obj_tensor(obj_idx, z.shape[0])
        code = torch.cat([z, self.object_codes(idx)], dim=1)
        k, B = self.config.contact_dim, c.shape[0]
        dz = self.force_code_jacobian().t()  # (k, m)
        dcode = torch.zeros((k, B, code.shape[1]), dtype=code.dtype, device=code.device)
        dcode[:, :, : z.shape[1]] = dz.unsqueeze(1)
        theta, dtheta = self.deform_hyper.forward_with_tangents(code, dcode)
        if not self.linear_head:
            return theta, dtheta
        ut = self.normalise_force(u_N.to(code.dtype))
        return fold_load(theta, ut), fold_load(dtheta, ut)

    def deformation(self, x: Tensor, theta_d: HypoParams) -> Tensor:
        """D(x): x (B, N, 3) normalised (deformed space) → displacement (B, N, 3) to the nominal space."""
        _check_points(x, theta_d.batch_size)
        return hypo_forward(x, theta_d)

    def sdf_deformed(self, x: Tensor, theta_o: HypoParams, theta_d: HypoParams) -> Tensor:
        """s(x) = O(x + D(x)): x (B, N, 3) normalised → SDF of the deformed shape (B, N)."""
        return self.sdf_nominal(x + self.deformation(x, theta_d), theta_o)

    def sdf_deformed_jacobian(
        self, x: Tensor, theta_o: HypoParams, c: Tensor, u_N: Tensor, obj_idx: Tensor | int | list[int]
    ) -> tuple[Tensor, Tensor]:
        """s(x; c) and its exact Jacobian ∂s/∂c: x (B, N, 3), c (B, k), u_N (B, 3) → ((B, N), (B, N, k)).

        k forward-mode passes through D and O (no autograd graph); meant for Gauss–Newton over c.
        """
        theta_d, dtheta = self.deform_params_jacobian(c, u_N, obj_idx)
        _check_points(x, theta_d.batch_size)
        d, dd = hypo_forward_tangent(x, theta_d, dparams=dtheta)
        s, ds = hypo_forward_tangent(x + d, theta_o, dx=dd)
        return s.squeeze(-1), ds.squeeze(-1).permute(1, 2, 0)

    def deformed_positions(
        self, nominal: Tensor, theta_d: HypoParams, *, tol: float = 1e-6, max_iter: int = 50,
        init: Tensor | None = None,
    ) -> tuple[Tensor, ConvergenceReport]:
        """Solve x + D(x) = p for x: where a nominal point p (B, N, 3) sits on the deformed shape.

        Newton's method in float64 with the exact 3×3 Jacobian I + ∂D/∂x (forward mode) and step halving,
        started at ``init`` (B, N, 3) where given, else at x₀ = p − D(p). Returns (x (B, N, 3) in p's dtype,
        ConvergenceReport). No gradient flows.
        """
        _check_points(nominal, theta_d.batch_size)
        with torch.no_grad():
            params = theta_d.detach().to(torch.float64)
            p = nominal.detach().to(torch.float64)
            B, N, _ = p.shape
            eye = torch.eye(3, dtype=torch.float64, device=p.device)
            tangents = eye.reshape(3, 1, 1, 3).expand(3, B, N, 3)

            def residual(x: Tensor) -> Tensor:
                return x + hypo_forward(x, params) - p

            x = p - hypo_forward(p, params) if init is None else init.detach().to(torch.float64).reshape(p.shape)
            r = residual(x)
            rn = r.norm(dim=-1)
            it = 0
            while it < max_iter and bool((rn > tol).any()):
                it += 1
                _, dD = hypo_forward_tangent(x, params, dx=tangents)  # (3, B, N, 3): column j = ∂D/∂x_j
                J = eye + dD.permute(1, 2, 3, 0)  # (B, N, 3 out, 3 in)
                step = torch.linalg.solve(J, r.unsqueeze(-1)).squeeze(-1)
                bad = ~torch.isfinite(step).all(dim=-1, keepdim=True)
                step = torch.where(bad, r, step)  # singular J: fall back to a fixed-point step
                t = torch.ones_like(rn)
                new_x = x - step
                new_rn = residual(new_x).norm(dim=-1)
                for _ in range(8):  # halve the step where the residual grew
                    worse = new_rn > rn
                    if not bool(worse.any()):
                        break
                    t = torch.where(worse, t * 0.5, t)
                    new_x = x - t.unsqueeze(-1) * step
                    new_rn = residual(new_x).norm(dim=-1)
                done = rn <= tol
                x = torch.where(done.unsqueeze(-1), x, new_x)
                r = residual(x)
                rn = r.norm(dim=-1)
            failed = rn > tol
            report = ConvergenceReport(
                converged=not bool(failed.any()),
                iterations=it,
                max_residual=float(rn.max()) if rn.numel() else 0.0,
                mean_residual=float(rn.mean()) if rn.numel() else 0.0,
                num_failed=int(failed.sum()),
                tol=float(tol),
            )
            return x.to(nominal.dtype), report


def model_notes(model: VirdoModel) -> list[str]:
    """What is wrong with a model file itself, one line each: a force normalisation that amplifies F/T noise
    (legacy per-axis statistics), an object whose contact features carry no information (every unit's std 0
    over its training BCs: dead ReLU units)."""
    notes = []
    note = model.force_normalisation_note() if hasattr(model, "force_normalisation_note") else None
    if note:
        notes.append(note)
    for obj in getattr(model, "objects", ()):
        std = getattr(obj, "code_std", None)
        if std is not None and float(np.max(std)) <= 1e-9:
            notes.append(f"object {obj.name!r}: its contact features are constant over its training BCs "
                         f"(code_std = 0, code_mean = {np.array2string(np.asarray(obj.code_mean), precision=3)}): "
                         "the model ignores where the contact is and the estimator's prior on c has zero width; "
                         "retrain it with this version (leaky contact activation)")
    return notes


def fold_load(theta: HypoParams, u_tilde: Tensor) -> HypoParams:
    """The linear head's θ (last layer with 9 outputs: J row-major, 3×3 per point) contracted with the
    normalised load ũ (B, 3): an ordinary 3-output hypo-network computing D(x) = J(x)·ũ. Works on tangent
    HypoParams too (a leading K axis, folded with the same ũ)."""
    w, b = theta.weights[-1], theta.biases[-1]
    if w.shape[-2] != 9:
        raise ValueError(f"fold_load needs a 9-output last layer, got {tuple(w.shape)}")
    lead = w.shape[:-2]  # (B,) or (K, B)
    wj = w.reshape(*lead, 3, 3, w.shape[-1])
    bj = b.reshape(*lead, 3, 3)
    ut = u_tilde.to(w.dtype)
    if len(lead) == 2:
        ut = ut.unsqueeze(0)
    w3 = (wj * ut[..., None, :, None]).sum(-2)
    b3 = (bj * ut[..., None, :]).sum(-1)
    return HypoParams((*theta.weights[:-1], w3), (*theta.biases[:-1], b3))


def _check_points(x: Tensor, batch: int) -> None:
    if x.dim() != 3 or x.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(x.shape)}")
    if x.shape[0] != batch:
        raise ValueError(f"points have batch {x.shape[0]} but the parameters have batch {batch}")
