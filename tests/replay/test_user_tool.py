"""The README's new-user workflow on a small case: the user's mesh + spec -> ``dataset make`` -> ``train`` ->
``replay`` of a recording of that tool.

The user's tool is a 300 × 30 × 3 mm polypropylene strip given as an STL file in its own frame (handle along +x
from x = 0); the recording is a simulated session of the built-in ruler, which is the same strip, so its truth
sidecar is ground truth for the user's tool too."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from rosbags.highlevel import AnyReader

from replay.cli import main
from replay.simulate import SessionConfig, simulate_session

SPEC = """
name = "my_strip"
[material]
E = 1.5e9
nu = 0.42
density = 905.0
[fixture]
box = [-0.001, -0.1, -0.1, 0.06, 0.1, 0.1]
[mesh]
size = 0.006
"""

LOADS = [
    ((0.20, 0.24), (0.0, 0.0, 1.0)),
    ((0.24, 0.28), (0.0, 0.0, 0.8)),
    ((0.26, 0.30), (0.0, 0.0, -0.8)),
    ((0.16, 0.20), (0.0, 0.0, 1.5)),
    ((0.22, 0.26), (0.0, 0.2, 1.0)),
    ((0.18, 0.22), (0.0, 0.0, -1.2)),
]


def _write_tool(tmp: Path) -> tuple[Path, Path]:
    box = trimesh.creation.box(extents=(0.300, 0.030, 0.003))
    box.apply_translation((0.150, 0.0, 0.0))
    stl = tmp / "my_strip.stl"
    box.export(stl)
    spec = SPEC
    for (x0, x1), f in LOADS:
        spec += f"[[load]]\nbox = [{x0}, -0.02, -0.01, {x1}, 0.02, 0.01]\nforce = [{f[0]}, {f[1]}, {f[2]}]\n"
    toml = tmp / "my_strip.toml"
    toml.write_text(spec)
    return stl, toml


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_mesh_spec_dataset_train_replay(tmp_path: Path) -> None:
    runner = CliRunner()
    stl, spec = _write_tool(tmp_path)
    data = tmp_path / "data"
    r = runner.invoke(main, ["dataset", "make", str(data), "--mesh", str(stl), "--spec", str(spec), "--quick"])
    assert r.exit_code == 0, r.output
    manifest = json.loads((data / "manifest.json").read_text())
    assert [o["name"] for o in manifest["objects"]] == ["my_strip"]

    model = tmp_path / "my_strip.safetensors"
    r = runner.invoke(main, ["train", str(data), "--out", str(model), "--quick", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert model.is_file()

    info = simulate_session(
        tmp_path / "my_run", config=SessionConfig(object="ruler", frames=20, mesh_size_m=0.006, seed=5)
    )
    out_mcap = tmp_path / "my_run.annotated.mcap"
    report = tmp_path / "my_run.json"
    r = runner.invoke(
        main,
        ["replay", str(info.log_path), "--model", str(model), "--object", "my_strip", "--mcap", str(out_mcap),
         "--json", str(report), "--quiet"],
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(report.read_text())
    assert rep["object"] == "my_strip"
    # a --quick model is not accurate (flagged frames are expected); the workflow must still run through
    assert rep["frames"] == 20
    assert rep["accuracy"]["frames_compared"] == 20  # every frame matched to the truth by its log time
    assert np.isfinite(rep["accuracy"]["cd_mean"])
    with AnyReader([out_mcap]) as reader:
        surface = [c for c in reader.connections if c.topic == "/virdo_est/surface"]
        assert surface
        assert sum(1 for _ in reader.messages(connections=surface)) == 20


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_train_seeds_keeps_the_seed_with_the_lowest_estimator_check(tmp_path: Path) -> None:
    """``train --seeds 2``: two seeds trained (300, 301), the one whose estimator check on the validation blends
    is lower kept under ``--out`` with its side files, the other's files gone; with ``--resume``, or on a dataset
    without validation blends, a one-line error."""
    runner = CliRunner()
    stl, spec = _write_tool(tmp_path)
    data = tmp_path / "data"
    r = runner.invoke(main, ["dataset", "make", str(data), "--mesh", str(stl), "--spec", str(spec), "--quick"])
    assert r.exit_code == 0, r.output
    model = tmp_path / "m.safetensors"
    r = runner.invoke(main, ["train", str(data), "--out", str(model), "--quick", "--epochs", "3", "--seeds", "2",
                             "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output[r.output.index("{"):])
    checks = {int(k): v for k, v in summary["seed_checks"].items()}
    assert sorted(checks) == [300, 301]
    kept = min(checks, key=checks.get)  # type: ignore[arg-type]
    assert summary["seed"] == kept
    assert summary["estimate_check"]["mean"] == pytest.approx(checks[kept])
    assert model.is_file()
    assert (tmp_path / "m.losses.csv").is_file()
    assert (tmp_path / "m.config.json").is_file()
    assert json.loads((tmp_path / "m.config.json").read_text())["seed"] == kept
    assert not list(tmp_path.glob("m.seed*"))
    r = runner.invoke(main, ["train", str(data), "--out", str(model), "--quick", "--seeds", "2", "--resume"])
    assert r.exit_code != 0
    assert "--resume cannot be combined with --seeds" in r.output
    r = runner.invoke(main, ["dataset", "make", str(tmp_path / "plain"), "--mesh", str(stl), "--spec", str(spec),
                             "--quick", "--blends", "0"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["train", str(tmp_path / "plain"), "--out", str(model), "--quick", "--epochs", "2",
                             "--seeds", "2"])
    assert r.exit_code != 0
    assert "needs held-out validation scenes" in r.output
    assert "Traceback" not in r.output
