"""Flags by reason in a replay's outputs: the JSON report's ``flags`` (reason → count, adding up to
``frames_flagged``), the summary table and the PNG, on a simulated session replayed with a model whose
recorded training reactions, widened by the guard's factor and margins, reach only half the session's peak load
(the loaded frames beyond it are flagged ``force_out_of_range``)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import virdo_est
from replay.commands.replay import _summary_table
from replay.pipeline import ReplayOptions, replay_log
from replay.simulate import SessionConfig, simulate_session
from virdo_est.model import save_model

OBJECT = "spatula"


def test_flags_by_reason_in_the_report_the_table_and_the_png(tmp_path: Path) -> None:
    info = simulate_session(tmp_path / "run", config=SessionConfig(object=OBJECT, frames=16, mesh_size_m=0.006,
                                                                   seed=5))
    with np.load(info.truth_path, allow_pickle=False) as z:
        written = np.asarray(z["frame_written"], dtype=bool)
        u_true = np.asarray(z["reaction_N"])[written]
    peak = float(np.linalg.norm(u_true, axis=1).max())
    assert peak > 1.0
    model = virdo_est.load_model()
    i = model.object_index(OBJECT)
    # a range whose widened limit (the model's default factor: 3 for the shipped linear head) is half the peak
    factor = virdo_est.Estimator(model, object=OBJECT).force_range_factor
    g = virdo_est.estimator.GuardConfig()
    half = (0.5 * peak - g.force_margin_N) / (factor + g.force_margin)
    model.objects[i] = replace(model.objects[i], reaction_lo_N=np.full(3, -half), reaction_hi_N=np.full(3, half),
                               reaction_max_N=half)
    path = save_model(model, tmp_path / "narrow_range.safetensors")
    out = {"json": tmp_path / "r.json", "png": tmp_path / "r.png"}
    report = replay_log(info.log_path, ReplayOptions(model=str(path), json_report=out["json"],
                                                     png_report=out["png"], progress=False))
    # the frames loaded clearly beyond the limit (by more than the F/T noise and the tare's error) are flagged for
    # it, and no more than those loaded beyond its lower edge
    limit = half + (factor - 1 + g.force_margin) * half + g.force_margin_N
    assert limit == pytest.approx(0.5 * peak)
    n_true = np.linalg.norm(u_true, axis=1)
    n_flag = report.flags.get("force_out_of_range", 0)
    assert int(np.sum(n_true > limit + 0.3)) <= n_flag <= int(np.sum(n_true > limit - 0.3))
    assert n_flag >= 3
    # flags add up to frames_flagged; preprocessing counts are apart
    assert sum(report.flags.values()) == report.frames_flagged
    assert report.frames_estimated + report.frames_flagged == report.frames
    js = json.loads(out["json"].read_text())
    assert js["flags"] == report.flags
    assert sum(js["flags"].values()) == js["frames_flagged"]
    assert isinstance(js["input_notes"], dict)
    table = _summary_table(report)
    assert f"force_out_of_range {n_flag}" in table
    assert "flagged by reason" in table
    assert out["png"].stat().st_size > 10_000
    # with the shipped model (its recorded range reaches far beyond this session's loads) the same frames are
    # estimated, not flagged for their force
    plain = replay_log(info.log_path, ReplayOptions(model="default", progress=False))
    assert "force_out_of_range" not in plain.flags
    assert plain.frames_flagged < report.frames_flagged


@pytest.mark.parametrize("flags", [{}, {"gated": 2, "out_of_envelope": 1}])
def test_summary_table_lists_flags_and_input_notes(flags: dict[str, int], tmp_path: Path) -> None:
    from replay.pipeline import ReplayReport

    report = ReplayReport(
        log="x.mcap", frames=10, frames_estimated=10 - sum(flags.values()), frames_flagged=sum(flags.values()),
        wall_s=1.0, fps=10.0, realtime_factor=0.33, duration_s=0.33, stage_s={"start": 0.1}, align={},
        object=OBJECT, object_frame="tool", model="default", smooth="none", tare="auto", topics={}, flags=flags,
        accuracy=None, outputs={}, options={}, input_notes={"no_wrench": 1},
    )
    table = _summary_table(report)
    assert "input notes       no_wrench 1" in table
    assert ("flagged by reason gated 2, out_of_envelope 1" in table) == bool(flags)
