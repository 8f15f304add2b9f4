"""Issue 14's yardstick: a user's own tool, end to end, with nothing hand-tuned.

The tool is none of the built-ins (tests/usertools.py: a wide blade on a thick handle, its own fixture, every
load of its spec in the x–z plane: the load set that blew up the per-axis force normalisation). It goes through
the user's steps with defaults only: ``dataset make`` (a 6 mm FEM mesh) → ``train`` (the default schedule and head) →
``simulate --dataset`` (gripper fingers over the fixture, unloaded for a second, a gentle ramp) → ``replay`` with
no calibration file and no option beyond the object frame. Ground truth is the simulator's FEM sidecar.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from usertools import write_blade

from replay.cli import main
from replay.simulate import CameraConfig, FTConfig, LoadConfig, RigConfig, SessionConfig, simulate_session

CAMERA = CameraConfig(width=320, height=240, focal_px=308.0, rate_hz=15.0)


@pytest.fixture(scope="module")
def blade_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    tmp = tmp_path_factory.mktemp("e2e")
    tool = write_blade(tmp / "tool", mesh_size_m=0.006)
    runner = CliRunner()
    data = tmp / "data"
    r = runner.invoke(main, ["dataset", "make", str(data), "--mesh", str(tool.mesh), "--spec", str(tool.spec),
                             "--workers", "1"])
    assert r.exit_code == 0, r.output
    model = tmp / "model.safetensors"
    # the cpu schedule as it is: both stages stop early on their validation CD (~1 min on this one-tool dataset,
    # 2 idle cores), so the model does not depend on the machine's speed as a time budget would
    r = runner.invoke(main, ["train", str(data), "--out", str(model), "--no-progress"])
    assert r.exit_code == 0, r.output
    return data, model, tool.name


def _replay(log: Path, model: Path, tmp: Path, name: str) -> dict[str, Any]:
    report = tmp / f"{name}.json"
    r = CliRunner().invoke(main, ["replay", str(log), "--model", str(model), "--object-frame", "tool",
                                  "--json", str(report), "--quiet"])
    assert r.exit_code == 0, r.output
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def replays(blade_model: tuple[Path, Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    data, model, name = blade_model
    tmp = tmp_path_factory.mktemp("e2e_runs")
    cfg = SessionConfig(dataset=str(data), object=name, frames=75, camera=CAMERA, seed=2, format="ros2",
                        ft=FTConfig(noise_force_N=0.03, noise_torque_Nm=0.002),
                        load=LoadConfig(static_s=1.0, ramp_s=1.2, move_frac=0.2, release_frac=0.1))
    out = {}
    for label, c in (("fingers", cfg), ("no_fingers", replace(cfg, rig=RigConfig(gripper=False)))):
        info = simulate_session(tmp / label, config=c)
        out[label] = _replay(info.log_path, model, tmp, label)
    return out


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_users_tool_replays_with_defaults_only(replays: dict[str, Any]) -> None:
    rep = replays["fingers"]
    # every frame estimated (none flagged, so none after the tare's rest stretch either)
    assert rep["frames_flagged"] == 0, rep["flags"]
    assert rep["frames_estimated"] == rep["frames"] == 75
    assert "gripper excluded" in rep["crop_exclusion"]  # the spec's fixture, from the model file
    assert rep["model_notes"] == []
    a = rep["accuracy"]
    print("E2E", {k: round(v, 6) for k, v in a.items()}, replays["no_fingers"]["accuracy"]["surface_err_m_rms"])
    # a 1-minute model on a coarse dataset: the surface within half the undeformed shape's error, the tip
    # within 35 % of the true tip deflection, the bend at rest below 0.3 mm (measured: see the closing note)
    assert a["surface_err_m_rms"] < 0.5 * a["nominal_surface_err_m_rms"]
    assert a["tip_deflection_err_frac"] < 0.35
    assert a["bend_at_rest_m_mean"] < 3e-4


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_gripper_in_view_changes_the_estimate_little(replays: dict[str, Any]) -> None:
    """The same session with and without the fingers rendered (same seed: the same noise elsewhere): the
    fixture exclusion keeps the fingers out, so the accuracy is the same within 0.1 mm."""
    a, b = replays["fingers"]["accuracy"], replays["no_fingers"]["accuracy"]
    assert abs(a["surface_err_m_rms"] - b["surface_err_m_rms"]) < 1e-4
    assert abs(a["tip_deflection_err_m_loaded"] - b["tip_deflection_err_m_loaded"]) < 1e-4
    assert replays["no_fingers"]["frames_flagged"] == 0
    assert np.isfinite(b["surface_err_m_rms"])
