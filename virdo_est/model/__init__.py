"""The VIRDO networks (object, force and deformation modules), their configuration and model files."""

from __future__ import annotations

from virdo_est.model.config import HyperNetConfig, HypoNetConfig, ModelConfig, PointNetConfig
from virdo_est.model.hyper import HyperNetwork, HypoParams, hypo_forward, hypo_forward_tangent
from virdo_est.model.io import FORMAT_VERSION, load_model, save_model
from virdo_est.model.pointnet import PointNet
from virdo_est.model.virdo import ConvergenceReport, ForceModule, ObjectInfo, VirdoModel

__all__ = [
    "FORMAT_VERSION",
    "ConvergenceReport",
    "ForceModule",
    "HyperNetConfig",
    "HyperNetwork",
    "HypoNetConfig",
    "HypoParams",
    "ModelConfig",
    "ObjectInfo",
    "PointNet",
    "PointNetConfig",
    "VirdoModel",
    "hypo_forward",
    "hypo_forward_tangent",
    "load_model",
    "save_model",
]
