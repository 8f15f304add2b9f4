"""Model files: one ``.safetensors`` file holding the weights, the JSON config and the object table.

Layout. Tensors: the model's ``state_dict`` (float32, or float16 when saved with ``dtype=torch.float16``;
loading always gives float32), plus ``objects.<i>.mesh_vertices`` (V, 3) float32 normalised frame and
``objects.<i>.mesh_faces`` (F, 3) int32. Metadata (all strings): ``format`` = ``virdo-est-model``,
``format_version`` = :data:`FORMAT_VERSION`, ``config`` (ModelConfig JSON), ``objects`` (JSON list of
``{"name", "center_m", "scale_m"}``, plus where known ``"code_mean"`` and ``"code_std"`` (the statistics of
the object's training contact features, the estimator's default prior on c), ``"code_samples"`` (those
features themselves, (n, k) as a list of lists: the estimator's cold starts), ``"fixture_box_m"`` (the box the
gripper clamps), ``"reaction_lo_N"``, ``"reaction_hi_N"``, ``"reaction_max_N"`` (the training reactions'
range), ``"reaction_moment_N2"`` (their 3×3 second moment: the trained force directions) and ``"shape_mesh"``
(``{"max_vertices", "max_edge_m"}``: the settings of the estimator's per-frame mesh stored as
``objects.<i>.shape_vertices`` / ``shape_faces``)) and ``user`` (JSON of the caller's ``metadata``).

Loading runs no code: the header is parsed and checked (size, offsets, format, version) before any tensor
is built, and every problem raises :class:`ModelFileError` with one line naming the file.
"""

from __future__ import annotations

import json
import os
import struct
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from virdo_est.errors import ConfigError, ModelFileError
from virdo_est.files import atomic_write
from virdo_est.model.config import ModelConfig
from virdo_est.model.virdo import ObjectInfo, VirdoModel

FORMAT = "virdo-est-model"
FORMAT_VERSION = 1
DEFAULT_MODEL_NAME = "default_model.safetensors"
_MAX_HEADER = 100 * 1024 * 1024


def default_model_path() -> Path:
    """Where the default model ships: ``virdo_est/assets/default_model.safetensors`` in the package."""
    return Path(str(resources.files("virdo_est") / "assets" / DEFAULT_MODEL_NAME))


def save_model(
    model: VirdoModel,
    path: str | os.PathLike[str],
    *,
    metadata: dict[str, Any] | None = None,
    dtype: torch.dtype = torch.float32,
) -> Path:
    """Write ``model`` to ``path`` atomically (temp file in the same folder, then ``os.replace``).

    metadata: JSON-serialisable extras (training config, figures) stored under ``user``; dtype: storage
    precision of the floating-point weights (float32 or float16). Returns the path written.
    """
    if dtype not in (torch.float32, torch.float16, torch.bfloat16):
        raise ConfigError(f"save_model: dtype must be float32, float16 or bfloat16, got {dtype}")
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    for name, value in model.state_dict().items():
        t = value.detach().cpu()
        if t.is_floating_point():
            t = t.to(dtype)
        tensors[name] = t.contiguous().clone()
    table = []
    for i, obj in enumerate(model.objects):
        verts = np.ascontiguousarray(obj.mesh_vertices, np.float32)
        tensors[f"objects.{i}.mesh_vertices"] = torch.from_numpy(verts.copy())
        faces = np.ascontiguousarray(obj.mesh_faces, np.int32)
        tensors[f"objects.{i}.mesh_faces"] = torch.from_numpy(faces.copy())
        entry: dict[str, Any] = {"name": obj.name, "center_m": [float(v) for v in obj.center_m], "scale_m": obj.scale_m}
        if obj.code_mean is not None and obj.code_std is not None:
            entry["code_mean"] = [float(v) for v in obj.code_mean]
            entry["code_std"] = [float(v) for v in obj.code_std]
        if obj.code_samples is not None:
            entry["code_samples"] = [[float(v) for v in row] for row in obj.code_samples]
        if obj.fixture_box_m is not None:
            entry["fixture_box_m"] = [float(v) for v in obj.fixture_box_m]
        if obj.reaction_lo_N is not None and obj.reaction_hi_N is not None:
            entry["reaction_lo_N"] = [float(v) for v in obj.reaction_lo_N]
            entry["reaction_hi_N"] = [float(v) for v in obj.reaction_hi_N]
        if obj.reaction_max_N is not None:
            entry["reaction_max_N"] = float(obj.reaction_max_N)
        if obj.reaction_moment_N2 is not None:
            entry["reaction_moment_N2"] = [[float(v) for v in row] for row in obj.reaction_moment_N2]
        if obj.shape_vertices is not None and obj.shape_faces is not None and obj.shape_params is not None:
            tensors[f"objects.{i}.shape_vertices"] = torch.from_numpy(
                np.ascontiguousarray(obj.shape_vertices, np.float32).copy())
            tensors[f"objects.{i}.shape_faces"] = torch.from_numpy(
                np.ascontiguousarray(obj.shape_faces, np.int32).copy())
            entry["shape_mesh"] = {"max_vertices": obj.shape_params[0], "max_edge_m": obj.shape_params[1]}
        table.append(entry)
    try:
        user = json.dumps(metadata or {}, sort_keys=True)
    except TypeError as exc:
        raise ConfigError(f"save_model: metadata is not JSON-serialisable ({exc})") from None
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "config": model.config.to_json(),
        "objects": json.dumps(table),
        "user": user,
        "storage_dtype": str(dtype).removeprefix("torch."),
    }
    blob = st_save(tensors, metadata=meta)
    atomic_write(path, blob)
    return path


def read_model_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The decoded metadata of a model file (format, version, config, objects, user); loads no weights."""
    path = Path(path)
    data = _read_bytes(path)
    header = _parse_header(path, data)
    meta = _check_meta(path, header)
    return {
        "format": meta["format"],
        "format_version": int(meta["format_version"]),
        "config": _json(path, meta, "config"),
        "objects": _json(path, meta, "objects"),
        "user": _json(path, meta, "user") if "user" in meta else {},
    }


def load_model(path: str | os.PathLike[str] | None = None) -> VirdoModel:
    """Load a model file; ``None`` or ``"default"`` loads the default model shipped in the package.

    Returns a float32 :class:`VirdoModel` in eval mode. Every bad file (missing, not safetensors, a pickle,
    truncated, corrupt, another format version, mismatched tensors) raises ModelFileError naming the file.
    """
    if path is None or str(path) == "default":
        path = default_model_path()
        if not path.is_file():
            raise ModelFileError(f"the default model is not installed (expected {path}); train one with "
                                 "'virdo-est train' or pass a model file")
    path = Path(path)
    data = _read_bytes(path)
    header = _parse_header(path, data)
    meta = _check_meta(path, header)
    try:
        config = ModelConfig.from_dict(_json(path, meta, "config"))
    except ConfigError as exc:
        raise ModelFileError(f"{path}: bad model config in metadata ({exc})") from None
    table = _json(path, meta, "objects")
    if not isinstance(table, list) or not table:
        raise ModelFileError(f"{path}: the object table in the metadata is empty or not a list")
    try:
        tensors = st_load(data)
    except Exception as exc:  # the safetensors parser's own errors
        raise ModelFileError(f"{path}: corrupt safetensors data ({_one_line(exc)})") from None
    objects = []
    for i, entry in enumerate(table):
        try:
            verts = tensors.pop(f"objects.{i}.mesh_vertices").float().numpy()
            faces = tensors.pop(f"objects.{i}.mesh_faces").numpy()
            shape = entry.get("shape_mesh")
            shape_v = shape_f = shape_params = None
            if shape is not None:
                shape_v = tensors.pop(f"objects.{i}.shape_vertices").float().numpy()
                shape_f = tensors.pop(f"objects.{i}.shape_faces").numpy()
                mv = shape["max_vertices"]
                shape_params = (None if mv is None else int(mv), float(shape["max_edge_m"]))
            objects.append(ObjectInfo(
                name=str(entry["name"]), center_m=np.asarray(entry["center_m"], dtype=np.float64),
                scale_m=float(entry["scale_m"]), mesh_vertices=verts, mesh_faces=faces,
                code_mean=None if entry.get("code_mean") is None else np.asarray(entry["code_mean"], np.float64),
                code_std=None if entry.get("code_std") is None else np.asarray(entry["code_std"], np.float64),
                fixture_box_m=_opt_array(entry, "fixture_box_m"),
                reaction_lo_N=_opt_array(entry, "reaction_lo_N"),
                reaction_hi_N=_opt_array(entry, "reaction_hi_N"),
                reaction_max_N=None if entry.get("reaction_max_N") is None else float(entry["reaction_max_N"]),
                code_samples=None if entry.get("code_samples") is None else np.asarray(entry["code_samples"],
                                                                                       np.float64),
                reaction_moment_N2=_opt_array(entry, "reaction_moment_N2"),
                shape_vertices=shape_v, shape_faces=shape_f, shape_params=shape_params,
            ))
        except KeyError as exc:
            raise ModelFileError(f"{path}: object {i} lacks {exc.args[0]!r}") from None
        except (ConfigError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{path}: bad object {i} in the object table ({_one_line(exc)})") from None
    try:
        model = VirdoModel(config, objects)
    except ConfigError as exc:
        raise ModelFileError(f"{path}: {exc}") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing:
        raise ModelFileError(f"{path}: missing tensor {missing[0]!r} ({len(missing)} missing)")
    if unexpected:
        raise ModelFileError(f"{path}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} unexpected)")
    for name, ref in expected.items():
        if tuple(tensors[name].shape) != tuple(ref.shape):
            raise ModelFileError(
                f"{path}: tensor {name!r} has shape {tuple(tensors[name].shape)}, the config needs "
                f"{tuple(ref.shape)}"
            )
        t = tensors[name]
        tensors[name] = t.to(ref.dtype) if t.is_floating_point() else t
        if t.is_floating_point() and not bool(torch.isfinite(tensors[name]).all()):
            raise ModelFileError(f"{path}: tensor {name!r} holds NaN or infinite values")
    model.load_state_dict(tensors)
    model.eval()
    return model


def _opt_array(entry: dict[str, Any], key: str) -> np.ndarray | None:
    value = entry.get(key)
    return None if value is None else np.asarray(value, np.float64)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such model file") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path}: is a directory, not a model file") from None
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read ({exc.strerror})") from None


def _parse_header(path: Path, data: bytes) -> dict[str, Any]:
    try:
        return _parse_safetensors_header(path, data)
    except ModelFileError:
        kind = _foreign_kind(data)
        if kind:
            raise ModelFileError(
                f"{path}: is {kind}, not a safetensors model file; refusing to load it (pickles can run code)"
            ) from None
        raise


def _foreign_kind(data: bytes) -> str:
    """Recognise files that must never be unpickled: a raw pickle or a torch.save zip archive."""
    if len(data) >= 2 and data[0] == 0x80 and 2 <= data[1] <= 5:
        return "a Python pickle"
    if data[:4] == b"PK\x03\x04":
        return "a zip archive (torch.save)"
    return ""


def _parse_safetensors_header(path: Path, data: bytes) -> dict[str, Any]:
    if len(data) < 8:
        raise ModelFileError(f"{path}: truncated or empty ({len(data)} bytes), not a safetensors model file")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER:
        raise ModelFileError(f"{path}: not a safetensors model file (header length {n} is implausible)")
    if 8 + n > len(data):
        raise ModelFileError(f"{path}: truncated (header needs {8 + n} bytes, file has {len(data)})")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ModelFileError(f"{path}: not a safetensors model file (its header is not JSON)") from None
    if not isinstance(header, dict):
        raise ModelFileError(f"{path}: not a safetensors model file (its header is not a JSON object)")
    end = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            end = max(end, int(info["data_offsets"][1]))
        except (KeyError, TypeError, IndexError, ValueError):
            raise ModelFileError(f"{path}: corrupt safetensors header (entry {name!r})") from None
    if 8 + n + end > len(data):
        raise ModelFileError(
            f"{path}: truncated (tensor data needs {8 + n + end} bytes, file has {len(data)})"
        )
    return header


def _check_meta(path: Path, header: dict[str, Any]) -> dict[str, str]:
    meta = header.get("__metadata__")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: a safetensors file but not a virdo-est model (metadata format is "
                             f"{(meta or {}).get('format')!r}, expected {FORMAT!r})")
    version = meta.get("format_version")
    if version != str(FORMAT_VERSION):
        raise ModelFileError(
            f"{path}: model format version {version!r} is not supported (this virdo-est reads version "
            f"{FORMAT_VERSION})"
        )
    for key in ("config", "objects"):
        if key not in meta:
            raise ModelFileError(f"{path}: metadata lacks {key!r}")
    return meta


def _json(path: Path, meta: dict[str, str], key: str) -> Any:
    try:
        return json.loads(meta[key])
    except (KeyError, json.JSONDecodeError):
        raise ModelFileError(f"{path}: metadata {key!r} is missing or not JSON") from None


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
