"""The dataset directory: ``manifest.json`` + ``.npz`` arrays, read with ``allow_pickle=False``.

Layout (docs/interfaces.md, "Dataset directory")::

    DATASET/manifest.json          {"format": "virdo-est-dataset", "version": 1, "units", "frames",
                                    "objects": [...], "bcs": [...], "split": {...}, "build": {...}}
    DATASET/<object>/nominal.npz   the undeformed shape
    DATASET/<object>/bc_<NNN>.npz  one boundary condition (load case)
    DATASET/<object>/fem_mesh.npz  the tet mesh the FEM used (metres), so a resumed build reuses it

Arrays (float32 unless stated; "norm" = normalised frame ``x_norm = (x_m - center_m) / scale_m``):

==================== =========== ===================================================================
name                 shape       meaning
==================== =========== ===================================================================
surface_nodes        (S, 3)      FEM surface nodes, norm; in a BC file the deformed positions of the
                                 same nodes in the same order (the nominal↔deformed correspondence)
surface_normals      (S, 3)      unit outward vertex normals (area-weighted) of that surface
query_points         (P, 3)      SDF query points, norm
query_sdf            (P,)        true signed distance, norm units (metres / scale_m), negative inside
query_on_surface     (P,) bool   the point was drawn on the surface (sdf == 0 exactly there)
query_normals        (P, 3)      unit outward normal on the surface, zero off-surface
mesh_vertices_m      (V, 3)      surface-mesh vertices, metres, object frame (V = S, same order)
mesh_faces           (F, 3)      int32, outward winding, same topology nominal and deformed
contact_points       (Mc, 3)     BC only: deformed positions of the loaded surface nodes, norm
contact_ids          (Mc,)       BC only, int64: their indices into surface_nodes
load_N               (3,)        BC only, float64: total applied load, newtons, object frame
reaction_N           (3,)        BC only, float64: force of the fixture on the tool (= -load_N, checked)
reaction_moment_Nm   (3,)        BC only, float64: its moment about the object-frame origin, N·m
max_deflection_m     ()          BC only, float64: max |displacement| over the surface nodes, metres
==================== =========== ===================================================================

The manifest's ``objects`` entries carry ``name``, ``center_m`` (3,), ``scale_m`` (``scale_m`` = half the
largest nominal bounding-box extent × 1.05), ``material`` {name, E_Pa, nu, density_kg_m3}, ``fixture_box_m``
and mesh statistics; ``bcs`` entries carry ``object``, ``bc``, ``split`` ("train" | "test" | "val": a user
tool's validation blends), ``file``, ``load_N``, ``reaction_N``, ``max_deflection_m``, ``contact_center_m`` and
``n_contact`` (a blended case also ``blend_of`` {``loads``: [a, b], ``weight``: w of a}).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from virdo_est.dataset.tools import Material
from virdo_est.errors import DatasetError
from virdo_est.files import atomic_write

FORMAT = "virdo-est-dataset"
VERSION = 1
MANIFEST = "manifest.json"
NORMALISATION_MARGIN = 1.05

SHAPE_ARRAYS = (
    "surface_nodes",
    "surface_normals",
    "query_points",
    "query_sdf",
    "query_on_surface",
    "query_normals",
    "mesh_vertices_m",
    "mesh_faces",
)
BC_ARRAYS = (*SHAPE_ARRAYS, "contact_points", "contact_ids", "load_N", "reaction_N", "max_deflection_m")


def normalisation(vertices_m: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """``center_m`` (3,) = nominal bounding-box centre; ``scale_m`` = half the largest extent × 1.05."""
    lo, hi = vertices_m.min(axis=0), vertices_m.max(axis=0)
    return (lo + hi) / 2, float((hi - lo).max() / 2 * NORMALISATION_MARGIN)


def bc_filename(bc: int) -> str:
    """``bc_007.npz`` for ``bc = 7``."""
    return f"bc_{bc:03d}.npz"


# --- atomic writers ---------------------------------------------------------------------------------


def write_npz_atomic(path: Path, arrays: dict[str, NDArray[Any]], *, compress: bool = True) -> None:
    """Write ``arrays`` to ``path`` atomically (:func:`virdo_est.files.atomic_write`: a temporary file in the same
    directory, then ``os.replace``)."""
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)  # type: ignore[arg-type]
    atomic_write(path, buf.getvalue())


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON atomically (:func:`virdo_est.files.atomic_write`)."""
    atomic_write(path, json.dumps(data, indent=1) + "\n")


def read_npz(path: Path, required: tuple[str, ...] = ()) -> dict[str, NDArray[Any]]:
    """Load every array of an ``.npz`` (no pickles); a missing, corrupt or incomplete file is a DatasetError."""
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"missing dataset file {path}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"cannot read {path}: {exc}") from None
    missing = [k for k in required if k not in out]
    if missing:
        raise DatasetError(f"{path} lacks the array(s) {', '.join(missing)}")
    return out


# --- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectEntry:
    """One object of a dataset: normalisation, material and its nominal arrays (loaded on demand)."""

    name: str
    center_m: NDArray[np.float64]
    """(3,) metres, object frame: ``x_norm = (x_m - center_m) / scale_m``."""
    scale_m: float
    """Metres per normalised unit."""
    material: Material
    root: Path
    meta: dict[str, Any]

    def nominal(self) -> dict[str, NDArray[Any]]:
        """The arrays of ``<object>/nominal.npz`` (see the module docstring)."""
        return read_npz(self.root / self.name / "nominal.npz", SHAPE_ARRAYS)


@dataclass(frozen=True)
class BCEntry:
    """One boundary condition (load case) of an object."""

    object: str
    bc: int
    split: str
    """"train" or "test"."""
    load_N: NDArray[np.float64]  # noqa: N815 (unit suffix, docs/interfaces.md)
    """(3,) total applied load, N, object frame."""
    reaction_N: NDArray[np.float64]  # noqa: N815
    """(3,) force of the fixture on the tool, N, object frame (the model's input u)."""
    max_deflection_m: float
    path: Path
    meta: dict[str, Any]

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The arrays of ``<object>/bc_<NNN>.npz`` (see the module docstring)."""
        return read_npz(self.path, BC_ARRAYS)


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset directory (manifest parsed, arrays read on demand)."""

    path: Path
    manifest: dict[str, Any]
    objects: list[ObjectEntry]
    bcs: list[BCEntry]

    def object(self, name: str) -> ObjectEntry:
        """The object called ``name``; DatasetError if there is none."""
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise DatasetError(f"dataset {self.path} has no object {name!r}; it has {[o.name for o in self.objects]}")

    def split(self, split: str, *, object: str | None = None) -> list[BCEntry]:
        """The BCs of one split ("train" | "test" | "val": a user tool's validation blends), of one object too."""
        if split not in ("train", "test", "val"):
            raise DatasetError(f"split must be 'train', 'test' or 'val', got {split!r}")
        return [b for b in self.bcs if b.split == split and (object is None or b.object == object)]


def _vec3(value: Any, what: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"manifest field {what} is not a 3-vector: {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise DatasetError(f"manifest field {what} is not a finite 3-vector: {value!r}")
    return arr


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Open a dataset directory written by :func:`virdo_est.dataset.make_dataset`.

    Checks the manifest (format, version, required fields) and that every listed file exists; arrays are
    read later by ``ObjectEntry.nominal()`` / ``BCEntry.arrays()``. Any problem is a DatasetError.
    """
    root = Path(path)
    mpath = root / MANIFEST
    if not root.is_dir():
        raise DatasetError(f"dataset directory {root} does not exist")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{mpath} is missing (not a dataset directory, or the build did not finish)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read {mpath}: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{mpath} is not a {FORMAT} manifest")
    if manifest.get("version") != VERSION:
        raise DatasetError(f"{mpath} has format version {manifest.get('version')!r}; this reader knows {VERSION}")
    objects: list[ObjectEntry] = []
    try:
        for k, o in enumerate(manifest["objects"]):
            m = o["material"]
            objects.append(
                ObjectEntry(
                    name=str(o["name"]),
                    center_m=_vec3(o["center_m"], f"objects[{k}].center_m"),
                    scale_m=float(o["scale_m"]),
                    material=Material(str(m["name"]), float(m["E_Pa"]), float(m["nu"]), float(m["density_kg_m3"])),
                    root=root,
                    meta=dict(o),
                )
            )
        names = {o.name for o in objects}
        bcs: list[BCEntry] = []
        for k, b in enumerate(manifest["bcs"]):
            if b["object"] not in names:
                raise DatasetError(f"{mpath}: bcs[{k}] names an unknown object {b['object']!r}")
            if b["split"] not in ("train", "test", "val"):
                raise DatasetError(f"{mpath}: bcs[{k}].split must be 'train', 'test' or 'val', got {b['split']!r}")
            fpath = root / str(b["file"])
            if not fpath.is_file():
                raise DatasetError(f"missing dataset file {fpath} (listed in {mpath})")
            bcs.append(
                BCEntry(
                    object=str(b["object"]),
                    bc=int(b["bc"]),
                    split=str(b["split"]),
                    load_N=_vec3(b["load_N"], f"bcs[{k}].load_N"),
                    reaction_N=_vec3(b["reaction_N"], f"bcs[{k}].reaction_N"),
                    max_deflection_m=float(b["max_deflection_m"]),
                    path=fpath,
                    meta=dict(b),
                )
            )
    except KeyError as exc:
        raise DatasetError(f"{mpath} lacks the field {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{mpath} has a malformed entry: {exc}") from None
    for o in objects:
        if not (o.root / o.name / "nominal.npz").is_file():
            raise DatasetError(f"missing dataset file {o.root / o.name / 'nominal.npz'}")
    return Dataset(path=root, manifest=manifest, objects=objects, bcs=bcs)
