"""The resumable checkpoint: one safetensors file with the model, the best weights and the optimiser
state as tensors and the loop's state and config as JSON metadata (no pickle).
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from virdo_est.errors import ModelFileError
from virdo_est.files import atomic_write
from virdo_est.model.virdo import VirdoModel
from virdo_est.training.config import TrainConfig
from virdo_est.training.results import EpochRecord

CHECKPOINT_FORMAT = "virdo-est-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class _State:
    stage: str = "nominal"
    epoch: int = 0  # epochs completed in this stage
    best: float = math.inf
    bad_validations: int = 0
    stage_seconds: float = 0.0
    finished: list[str] = field(default_factory=list)
    history: list[EpochRecord] = field(default_factory=list)
    best_val: dict[str, float] = field(default_factory=dict)
    epochs_run: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    stopped_early: dict[str, bool] = field(default_factory=dict)


def _state_to_json(state: _State) -> str:
    d = dataclasses.asdict(state)
    return json.dumps(d, allow_nan=True)


def _state_from_json(text: str) -> _State:
    d = json.loads(text)
    if "best_val_cd" in d:  # written before the validation metric was renamed
        d["best_val"] = d.pop("best_val_cd")
    d["history"] = [EpochRecord(**{("val" if k == "val_cd" else k): v for k, v in r.items()}) for r in d["history"]]
    return _State(**d)


def save_checkpoint(
    path: Path, model: VirdoModel, optimizer: torch.optim.Adam, *, best_state: dict[str, Tensor] | None,
    state: _State, config: TrainConfig,
) -> None:
    """Write the resumable checkpoint (one safetensors file; JSON state and config in its metadata)."""
    from safetensors.torch import save as st_save

    tensors: dict[str, Tensor] = {
        f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()
    }
    if best_state is not None:
        tensors.update({f"best.{k}": v.contiguous().clone() for k, v in best_state.items()})
    opt = optimizer.state_dict()
    for pid, st in opt["state"].items():
        for key, value in st.items():
            tensors[f"optim.{pid}.{key}"] = torch.as_tensor(value).detach().contiguous().clone().reshape(-1) \
                if key == "step" else value.detach().contiguous().clone()
    groups = [dict(g) for g in opt["param_groups"]]
    meta = {
        "format": CHECKPOINT_FORMAT,
        "format_version": str(CHECKPOINT_VERSION),
        "config": json.dumps(config.to_dict()),
        "state": _state_to_json(state),
        "optimizer_groups": json.dumps(groups),
        "objects": json.dumps([{"name": o.name} for o in model.objects]),
    }
    atomic_write(path, st_save(tensors, metadata=meta))


def load_checkpoint(path: Path) -> tuple[dict[str, str], dict[str, Tensor]]:
    """Read a checkpoint written by :func:`save_checkpoint` → (metadata, tensors); ModelFileError if bad."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    try:
        data = path.read_bytes()
        tensors = st_load(data)
        (n,) = struct.unpack("<Q", data[:8])
        meta = json.loads(data[8 : 8 + n]).get("__metadata__", {})
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no checkpoint to resume from") from None
    except (SafetensorError, ValueError, OSError, struct.error) as exc:
        raise ModelFileError(f"{path}: corrupt checkpoint ({' '.join(str(exc).split())})") from None
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("format_version") != str(CHECKPOINT_VERSION):
        raise ModelFileError(f"{path}: not a virdo-est checkpoint of version {CHECKPOINT_VERSION}")
    return meta, tensors


def _restore_optimizer(optimizer: torch.optim.Adam, meta: dict[str, str], tensors: dict[str, Tensor]) -> None:
    groups = json.loads(meta["optimizer_groups"])
    state: dict[int, dict[str, Tensor]] = {}
    for name, value in tensors.items():
        if not name.startswith("optim."):
            continue
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = value.reshape(()) if key == "step" else value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def _config_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_differences(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}")
    return out
