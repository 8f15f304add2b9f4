"""The ``virdo-est train`` command: outputs next to the model, JSON summary, resume, one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from test_train_shapes import analytic_data

import virdo_est.training.outputs as outputs_mod
from replay.cli import main
from virdo_est.model.io import load_model, read_model_metadata


@pytest.fixture
def fake_dataset(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    data = analytic_data(3)
    small = type(data)(objects=data.objects, nominal=data.nominal, train=data.train[::4], val=data.val[:1])
    monkeypatch.setattr(outputs_mod, "training_data_from_dataset", lambda path: small)
    root = tmp_path / "ds"
    root.mkdir()
    return root


def test_train_command_writes_model_and_side_files(fake_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "models" / "m.safetensors"
    runner = CliRunner()
    res = runner.invoke(main, ["train", str(fake_dataset), "--out", str(out), "--quick", "--epochs", "2",
                               "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["epochs_run"] == {"nominal": 2, "deform": 2}
    for name in ("m.safetensors", "m.losses.csv", "m.losses.png", "m.config.json", "m.ckpt.safetensors"):
        assert (out.parent / name).is_file(), name
    cfg = json.loads((out.parent / "m.config.json").read_text())
    assert cfg["model"]["profile_name"] == "cpu"
    assert cfg["nominal"]["epochs"] == 2
    model = load_model(out)
    assert model.object_names == ["sphere", "box"]
    meta = read_model_metadata(out)
    assert meta["user"]["epochs_run"] == {"nominal": 2, "deform": 2}
    assert meta["user"]["training"]["deform"]["epochs"] == 2
    # the CSV has one row per epoch of both stages
    assert len((out.parent / "m.losses.csv").read_text().splitlines()) == 1 + 4
    # --resume with more epochs continues the deformation stage from the checkpoint
    res2 = runner.invoke(main, ["train", str(fake_dataset), "--out", str(out), "--quick", "--epochs", "3",
                                "--resume", "--json"])
    assert res2.exit_code == 0, res2.output
    assert json.loads(res2.output)["epochs_run"] == {"nominal": 2, "deform": 3}


def test_train_steps_sets_the_deformation_stages_optimiser_steps(fake_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.safetensors"
    res = CliRunner().invoke(main, ["train", str(fake_dataset), "--out", str(out), "--quick", "--steps", "7",
                                    "--json"])
    assert res.exit_code == 0, res.output
    rows = [line.split(",") for line in (tmp_path / "s.losses.csv").read_text().splitlines()[1:]]
    steps = [int(r[2]) for r in rows if r[0] == "deform"]
    assert 7 <= sum(steps) < 7 + steps[0]  # whole epochs: the first that reaches 7 steps ends the stage
    assert json.loads(res.output)["epochs_run"]["deform"] == len(steps)


def test_train_command_errors_are_one_line(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(main, ["train", str(tmp_path / "missing"), "--out", str(tmp_path / "m.safetensors")])
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1
    assert lines[0].startswith("error:")
    assert "missing" in lines[0]
    res = runner.invoke(main, ["train", str(tmp_path), "--out", str(tmp_path / "m.pt")])
    assert res.exit_code == 1
    assert "--out must end in .safetensors" in res.output
    res = runner.invoke(main, ["train", str(tmp_path), "--out", str(tmp_path / "m.safetensors"), "--epochs", "0"])
    assert res.exit_code == 1
    assert "--epochs must be >= 1" in res.output
    res = runner.invoke(main, ["train", str(tmp_path), "--out", str(tmp_path / "m.safetensors"), "--steps", "0"])
    assert res.exit_code == 1
    assert "--steps must be >= 1" in res.output
