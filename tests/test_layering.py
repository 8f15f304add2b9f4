"""The layering contract (docs/architecture.md): ``virdo_est`` imports neither ``replay`` nor ``calibration``;
``calibration`` imports no torch and no log library (mcap, rosbags); the sinks (``replay.sinks``) and the writer
process (``replay.writeout``) import no torch.

Checked two ways, because each sees what the other cannot:

- statically, by import-linter over the contracts in pyproject.toml: every import statement counts, one inside a
  function (a lazy import) included, and so does a chain through other modules of the three packages — what an
  import-time look at ``sys.modules`` would miss until the function runs;
- at run time, in fresh interpreters: what importing the modules (and the modules of ours they import lazily)
  pulls in through third-party packages, dynamic ``importlib`` imports or a package's ``__init__`` run on the way
  (import-linter reads only our own sources, and a package's ``__init__`` is no edge of its graph), and what the
  real writer process of a replay imports, unpickled frames included.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOG_LIBRARIES = ("mcap", "mcap_ros2", "rosbags")


def _lint(config: Path) -> int:
    from importlinter.cli import lint_imports

    return lint_imports(config_filename=str(config), no_cache=True, no_logo=True)


def _env(**extra: str) -> dict[str, str]:
    path = os.pathsep.join([str(ROOT), *([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])])
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", **extra}


def test_the_layering_contracts_hold() -> None:
    assert _lint(ROOT / "pyproject.toml") == 0  # the broken contract and its import chain are printed above


def test_the_static_check_sees_lazy_and_indirect_imports_but_not_type_checking_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The semantics the contracts rely on, on a throwaway package: a lazy import and a chain break a contract,
    an import under ``if TYPE_CHECKING:`` does not."""
    pkg = tmp_path / "probe_layers"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "lazy.py").write_text("def f():\n    import json\n    return json\n")
    (pkg / "chain.py").write_text("from probe_layers import middle\n")
    (pkg / "middle.py").write_text("import json\n")
    (pkg / "typed.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import json\n")
    head = '[tool.importlinter]\nroot_packages = ["probe_layers"]\ninclude_external_packages = true\n'
    head += "exclude_type_checking_imports = true\n"
    monkeypatch.syspath_prepend(str(tmp_path))
    for name, broken in (("lazy", True), ("chain", True), ("typed", False)):
        config = tmp_path / f"{name}.toml"
        config.write_text(head + textwrap.dedent(f"""
            [[tool.importlinter.contracts]]
            name = "{name}"
            type = "forbidden"
            source_modules = ["probe_layers.{name}"]
            forbidden_modules = ["json"]
            """))
        assert _lint(config) == (1 if broken else 0), name


_IMPORT_ALL = """
import importlib, json, pkgutil, sys
pkgs = sys.argv[1].split(",")
for name in pkgs:
    mod = importlib.import_module(name)
    for info in pkgutil.walk_packages(getattr(mod, "__path__", []), name + "."):
        if not info.name.endswith("__main__"):
            importlib.import_module(info.name)
print(json.dumps(sorted(sys.modules)))
"""


def _imported_by(*packages: str) -> set[str]:
    """Every module in ``sys.modules`` of a fresh interpreter after importing ``packages`` and all their
    submodules."""
    out = subprocess.run([sys.executable, "-c", _IMPORT_ALL, ",".join(packages)], env=_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    return set(json.loads(out.stdout.splitlines()[-1]))


def _top(modules: set[str], names: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in names)


def _first_party_imports(*modules: str) -> list[str]:
    """The modules of the three packages that ``modules`` and their submodules import, lazily or not (not under
    TYPE_CHECKING): importing them too runs the package ``__init__`` on their way, which the static graph omits
    (``calibration.config -> virdo_est.files`` runs ``virdo_est/__init__.py``)."""
    import grimp

    graph = grimp.build_graph("virdo_est", "replay", "calibration", exclude_type_checking_imports=True, cache_dir=None)
    inside = set(modules).union(*(graph.find_descendants(m) for m in modules if graph.find_children(m)))
    return sorted({i for m in inside for i in graph.find_modules_directly_imported_by(m)} - inside)


def test_importing_every_module_keeps_the_layers() -> None:
    extra = _first_party_imports("calibration")
    assert "virdo_est.files" in extra  # CalibrationFile.save's lazy import
    calibration = _imported_by("calibration", *extra)
    assert "calibration.crop" in calibration  # the walk did import the submodules
    assert _top(calibration, ("torch", *LOG_LIBRARIES)) == []
    writer = _imported_by("replay.sinks", "replay.writeout", *_first_party_imports("replay.sinks", "replay.writeout"))
    assert "replay.sinks.rerun_sink" in writer
    assert _top(writer, ("torch",)) == []
    virdo = _imported_by("virdo_est")
    assert "virdo_est.estimator" in virdo
    assert _top(virdo, ("replay", "calibration")) == []


def test_the_writer_process_of_a_replay_imports_no_torch(tmp_path: Path) -> None:
    """A short replay with both outputs written by the concurrent writer process; that process alone profiles its
    imports (``PYTHONPROFILEIMPORTTIME`` set after the parent started, inherited by the child only)."""
    from replay.simulate import SessionConfig, simulate_session

    log = simulate_session(tmp_path / "s.mcap", config=SessionConfig(frames=12, seed=0, mesh_size_m=0.008)).log_path
    script = textwrap.dedent(f"""
        import os
        os.environ["PYTHONPROFILEIMPORTTIME"] = "1"
        from replay.pipeline import ReplayOptions, replay_log
        replay_log({str(log)!r}, ReplayOptions(mcap={str(tmp_path / 'a.mcap')!r}, rrd={str(tmp_path / 'a.rrd')!r},
                   progress=False, concurrent_write=True, use_truth=False, object_name="spatula"))
    """)
    out = subprocess.run([sys.executable, "-c", script], env=_env(), cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "a.mcap").is_file()
    assert (tmp_path / "a.rrd").is_file()
    child = {line.rsplit("|", 1)[1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert "replay.writeout" in child  # the profile is the writer process's
    assert "replay.sinks.mcap_sink" in child
    assert _top(child, ("torch",)) == []
