"""Issue 14's yardstick: a user's own tool, end to end, with nothing hand-tuned.

The tool is none of the built-ins (tests/usertools.py: a wide blade on a thick handle, its own fixture, every
load of its spec in the x–z plane: the load set that blew up the per-axis force normalisation). It goes through
the user's steps with defaults only: ``dataset make`` → ``train`` (the default schedule and head) →
``simulate --dataset`` (gripper fingers over the fixture, unloaded for a second, a gentle ramp) → ``replay`` with
no calibration file and no option beyond the object frame. Ground truth is the simulator's FEM sidecar.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from usertools import write_blade

from replay.cli import main
from replay.simulate import LoadConfig, RigConfig, SessionConfig, simulate_session


@pytest.fixture(scope="module")
def blade_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    tmp = tmp_path_factory.mktemp("e2e")
    tool = write_blade(tmp / "tool")
    runner = CliRunner()
    data = tmp / "data"
    r = runner.invoke(main, ["dataset", "make", str(data), "--mesh", str(tool.mesh), "--spec", str(tool.spec),
                             "--workers", "1"])
    assert r.exit_code == 0, r.output
    model = tmp / "model.safetensors"
    # the cpu schedule but for the deformation stage's length: 600 optimiser steps (the profile's 4500 take ~9 min
    # here) rather than a time budget, so that the model does not depend on the machine's speed; ~2 min on this
    # one-tool dataset (8 spec loads, 28 blended ones to train on and 14 to validate on), 2 idle cores
    r = runner.invoke(main, ["train", str(data), "--out", str(model), "--no-progress", "--steps", "600"])
    assert r.exit_code == 0, r.output
    # the estimator check: c solved from each validation blend's FEM surface, its deflection against the FEM's at
    # the most displaced nodes (measured 2026-12-24 before the node-correspondence term: 9 %, the worst blend 20 %)
    check = re.search(r"estimator check: .* validation scenes bends their most displaced nodes (\d+) % off", r.output)
    assert check is not None, r.output
    assert int(check.group(1)) < 30, r.output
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
    cfg = SessionConfig(dataset=str(data), object=name, frames=150, seed=2, format="ros2",
                        load=LoadConfig(static_s=1.0, ramp_s=1.2))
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
    assert rep["frames_estimated"] == rep["frames"] == 150
    assert "gripper excluded" in rep["crop_exclusion"]  # the spec's fixture, from the model file
    assert rep["model_notes"] == []
    a = rep["accuracy"]
    # issue 14's goals: the surface within a third of the undeformed shape's error, the tip within 20 % of the
    # true tip deflection; the bend at rest is the F/T noise times the tool's compliance (bound 0.35 mm).
    # Measured 2026-12-16 with the former schedule: 0.16 against 0.71 mm, 11.5 %, 0.25 mm; the benchmark's
    # replay of this tool with the full schedule (2026-12-23): 0.19 against 0.71 mm, 14 %, 0.06 mm
    assert a["surface_err_m_rms"] < a["nominal_surface_err_m_rms"] / 3
    assert a["surface_err_m_rms"] < 6e-4
    assert a["tip_deflection_err_frac"] < 0.2
    assert a["bend_at_rest_m_mean"] < 3.5e-4


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_gripper_in_view_changes_the_estimate_little(replays: dict[str, Any]) -> None:
    """The same session with and without the fingers rendered (same seed: the same noise elsewhere): the
    fixture exclusion keeps the fingers out, so the accuracy is the same within 0.1 mm."""
    a, b = replays["fingers"]["accuracy"], replays["no_fingers"]["accuracy"]
    assert abs(a["surface_err_m_rms"] - b["surface_err_m_rms"]) < 1e-4
    assert abs(a["tip_deflection_err_m_loaded"] - b["tip_deflection_err_m_loaded"]) < 1e-4
    assert replays["no_fingers"]["frames_flagged"] == 0
    assert np.isfinite(b["surface_err_m_rms"])
