"""Configuration of the VIRDO networks: nested frozen dataclasses with named profiles.

Two profiles exist:

* ``paper`` — the sizes of the public VIRDO checkpoint (hypo-networks 3→256→256→256→out, hyper hidden 256,
  object code l=12, contact feature k=4, force code m=16). The paper's m=32 is ``force_code_dim=32``.
* ``cpu`` — a smaller network for this project's 2-core CPU target (see ``ModelConfig.profile``).

All sizes are plain integers; nothing here has a unit. Coordinates the networks see are in the
*normalised* object frame (``x_norm = (x_m - center_m) / scale_m``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

from virdo_est.errors import ConfigError

Pooling = Literal["max", "mean"]
PROFILES: tuple[str, ...] = ("cpu", "paper")
DEFORM_HEADS: tuple[str, ...] = ("paper", "linear")
CONTACT_ACTIVATIONS: tuple[str, ...] = ("relu", "leaky_relu")


@dataclass(frozen=True)
class HypoNetConfig:
    """A hypo-network: a ReLU MLP ``in → hidden × hidden_layers → out`` with a linear output layer."""

    hidden: int = 256
    """Width H of every hidden layer."""
    hidden_layers: int = 3
    """Number of hidden layers (3 gives 3→H→H→H→out, four linear layers, as the public checkpoint)."""


@dataclass(frozen=True)
class HyperNetConfig:
    """A hyper-network: one ``Linear(code→hidden) → ReLU → Linear(hidden→numel)`` per target tensor."""

    hidden: int = 256
    """Hidden width of each per-tensor MLP."""
    last_layer_scale: float = 0.01
    """The last layer's Kaiming-normal weights are multiplied by this (the public code's ÷100)."""


@dataclass(frozen=True)
class PointNetConfig:
    """PointNet over the contact set Q (normalised frame): optional input T-Net, shared MLP, pooling."""

    shared: tuple[int, ...] = (64, 128, 64)
    """Widths of the shared per-point MLP; ReLU after every layer but the last (the public code's form)."""
    tnet: bool = True
    """Use the input transform (T-Net) that predicts a 3×3 matrix right-multiplied onto the points."""
    tnet_shared: tuple[int, ...] = (64, 128, 1024)
    """Widths of the T-Net's shared per-point MLP (ReLU after each)."""
    tnet_fc: tuple[int, ...] = (512, 256)
    """Widths of the T-Net's fully connected head before the 9 outputs (ReLU after each)."""
    pooling: Pooling = "max"
    """Permutation-invariant pooling over valid points: ``max`` (PointNet) or ``mean`` (the public code)."""


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and choices of the whole VIRDO model (object module O, force module F, deformation module D)."""

    object_code_dim: int = 12
    """l: size of the learned object code α."""
    contact_dim: int = 4
    """k: size of the contact feature c = ReLU(fc1(PointNet(Q)))."""
    force_code_dim: int = 16
    """m: size of the force code z = fc2([c ; u_normalised])."""
    object_net: HypoNetConfig = field(default_factory=HypoNetConfig)
    """Shape of O: 3 → H… → 1 (SDF, normalised units)."""
    deform_net: HypoNetConfig = field(default_factory=HypoNetConfig)
    """Shape of D: 3 → H… → 3 (displacement from deformed to nominal space, normalised units)."""
    object_hyper: HyperNetConfig = field(default_factory=HyperNetConfig)
    """Ψ_o: α → θ_o."""
    deform_hyper: HyperNetConfig = field(default_factory=HyperNetConfig)
    """Ψ_d: [z ; α] → θ_d."""
    pointnet: PointNetConfig = field(default_factory=PointNetConfig)
    """Contact-set encoder."""
    object_code_std: float = 0.1
    """Standard deviation of the N(0, σ²) init of the object codes α."""
    profile_name: str = "paper"
    """Name of the profile this config was derived from (informational)."""
    deform_head: str = "paper"
    """How the deformation depends on the reaction force u. ``paper``: D(x) = hypo(x; Ψ_d([fc2([c ; ũ]) ; α]))
    (ũ = (u − u_mean)/u_std), the paper's head: nothing makes D vanish at u = 0, and it does not extrapolate
    beyond the trained loads. ``linear``: D(x) = J(x; c, α)·ũ with ũ = u / u_std and J (3×3 per point) the
    9 outputs of a hypo-network generated from [fc2(c) ; α]: zero at zero load by construction and linear in
    the load at a fixed contact, as small-strain elasticity is (exact for the linear-elastic FEM data).
    Model files without this key are ``paper``."""
    contact_activation: str = "relu"
    """The activation of the contact feature c = act(fc1(PointNet(Q))): ``relu`` (the paper's) or
    ``leaky_relu`` (slope 0.1), whose units cannot die: with ``relu`` every unit of a user tool's model was
    found at 0 for every training contact set after training (the model then ignores where the contact is)."""

    def __post_init__(self) -> None:
        for name in ("object_code_dim", "contact_dim", "force_code_dim"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"model config: {name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("object_net", "deform_net"):
            net = getattr(self, name)
            if net.hidden < 1 or net.hidden_layers < 1:
                raise ConfigError(f"model config: {name} needs hidden >= 1 and hidden_layers >= 1, got {net}")
        if self.deform_head not in DEFORM_HEADS:
            raise ConfigError(f"model config: deform_head must be one of {', '.join(DEFORM_HEADS)}, "
                              f"got {self.deform_head!r}")
        if self.contact_activation not in CONTACT_ACTIVATIONS:
            raise ConfigError(f"model config: contact_activation must be one of {', '.join(CONTACT_ACTIVATIONS)}, "
                              f"got {self.contact_activation!r}")
        if self.pointnet.pooling not in ("max", "mean"):
            raise ConfigError(
                f"model config: pointnet.pooling must be 'max' or 'mean', got {self.pointnet.pooling!r}"
            )

    @classmethod
    def profile(cls, name: str) -> ModelConfig:
        """The named profile: ``paper`` (public checkpoint sizes) or ``cpu`` (small, for a 2-core CPU).

        ``cpu``: hypo-networks 3→96→96→96→out, hyper hidden 64, T-Net 64-128-256 / 128-64; l, k, m as
        ``paper``; the contact feature through a leaky ReLU (its units cannot die).
        The choice comes from ``benchmarks/model.py`` (see the model report): a Gauss–Newton step over c on
        ~1000 points costs a few ms there, and training the built-in dataset fits in the 60-minute budget.
        """
        if name == "paper":
            return cls(profile_name="paper")
        if name == "cpu":
            return cls(
                object_net=HypoNetConfig(hidden=96, hidden_layers=3),
                deform_net=HypoNetConfig(hidden=96, hidden_layers=3),
                object_hyper=HyperNetConfig(hidden=64),
                deform_hyper=HyperNetConfig(hidden=64),
                pointnet=PointNetConfig(tnet_shared=(64, 128, 256), tnet_fc=(128, 64)),
                profile_name="cpu",
                contact_activation="leaky_relu",
            )
        raise ConfigError(f"unknown model profile {name!r} (choose one of {', '.join(PROFILES)})")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready nested dict (tuples become lists)."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown or mistyped keys raise :class:`ConfigError` naming the key."""
        return _build(cls, data, "model")


def _build(kind: type[Any], data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table/object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(kind)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(kind(), name) if _has_defaults(kind) else None
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            if not isinstance(value, list | tuple):
                raise ConfigError(f"{where}.{name}: expected a list, got {value!r}")
            kwargs[name] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true/false, got {value!r}")
            kwargs[name] = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}.{name}: expected an integer, got {value!r}")
            kwargs[name] = value
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{where}.{name}: expected a number, got {value!r}")
            kwargs[name] = float(value)
        else:
            kwargs[name] = value
    return kind(**kwargs)


def _has_defaults(kind: type[Any]) -> bool:
    try:
        kind()
    except TypeError:
        return False
    return True
