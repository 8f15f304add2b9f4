"""The notebook API: ``dir()`` of the lazy packages lists their public names, each one resolves, and importing the
package imports no torch until a name that needs it is used."""

from __future__ import annotations

import ast
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PUBLIC = {
    "virdo_est": {
        "__version__", "load_model", "save_model", "VirdoModel", "ModelConfig", "load_dataset", "Estimator",
        "EstimatorConfig", "ShapeEstimate", "EstimateStatus", "latent_prior_from_dataset",
    },
    "virdo_est.dataset": {
        "Box", "Material", "MATERIALS", "Tool", "BUILTIN_TOOLS", "build_tool", "cantilever_strip", "vertex_normals",
        "MeshConfig", "TetMesh", "ElasticModel", "Solution", "Load", "load_dataset", "Dataset", "ObjectEntry",
        "BCEntry", "make_dataset", "BuildConfig", "load_spec", "ToolSpec", "SdfConfig", "sample_sdf",
    },
}  # fmt: skip


@pytest.mark.parametrize("package", sorted(PUBLIC))
def test_dir_lists_the_public_names_and_each_resolves(package: str) -> None:
    mod = importlib.import_module(package)
    listed = dir(mod)
    assert set(listed) == PUBLIC[package]  # no `os`, `importlib`, `lazy_loader` or `annotations`
    assert sorted(mod.__all__) == sorted(listed)
    for name in listed:
        value = getattr(mod, name)
        if name != "__version__" and not name.isupper():
            assert value.__module__.startswith(package), (name, value.__module__)
    with pytest.raises(AttributeError):
        _ = mod.no_such_name


@pytest.mark.parametrize("package", sorted(PUBLIC))
def test_the_stub_declares_every_runtime_name(package: str) -> None:
    """Editors and mypy read ``__init__.pyi``: each public name is imported there from the module that defines it."""
    mod = importlib.import_module(package)
    stub = Path(mod.__file__).with_suffix(".pyi")  # type: ignore[arg-type]
    declared: dict[str, str] = {}
    for node in ast.parse(stub.read_text()).body:
        if isinstance(node, ast.ImportFrom):
            declared.update({a.asname or a.name: f"{package}.{node.module}" for a in node.names})
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            declared[node.target.id] = package
    assert PUBLIC[package] <= set(declared)
    for name, module in declared.items():
        if name in PUBLIC[package] and name != "__version__":
            assert hasattr(importlib.import_module(module), name), f"{stub}: {module} has no {name}"


def test_importing_the_packages_imports_no_torch_until_a_name_needs_it() -> None:
    code = (
        "import json, sys\n"
        "import virdo_est, virdo_est.dataset\n"
        "names = dir(virdo_est) + dir(virdo_est.dataset)\n"
        "before = 'torch' in sys.modules\n"
        "virdo_est.ShapeEstimate, virdo_est.EstimateStatus\n"  # the per-frame records are torch-free
        "records = 'torch' in sys.modules\n"
        "virdo_est.Estimator\n"
        "print(json.dumps([before or records, 'torch' in sys.modules, len(names)]))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    before, after, n = json.loads(out.stdout.splitlines()[-1])
    assert (before, after) == (False, True)
    assert n == len(PUBLIC["virdo_est"]) + len(PUBLIC["virdo_est.dataset"])
