"""``virdo-est simulate`` for a user's own tool (tests/usertools.py: a wide blade and a three-tined fork, not among
the built-ins): a session held by gripper fingers over the spec's fixture box, loaded at the spec's load patches with
their forces, a consistent truth sidecar, ROS 2 with 16UC1 depth and ROS 1 with 32FC1 depth and a sensor frame
turned 90° about the tool axis, and replay's readers, tare and wrench chain reading them back."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from calibration import CalibrationFile, Intrinsics, depth_to_points
from calibration.session import PreprocessConfig, SessionPreprocessor, reaction_force_in_object
from replay.align import first_frames
from replay.cli import main
from replay.pipeline import auto_tare_rest
from replay.simulate import CameraConfig, FTConfig, LoadConfig, RigConfig, SessionConfig, SessionInfo, simulate_session
from replay.sources import open_log
from replay.topics import select_topics
from virdo_est.errors import VirdoError

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from usertools import UserTool, write_blade, write_fork

MESH = 0.006  # coarse FEM mesh: fast, same physics
SMALL = CameraConfig(width=160, height=120, focal_px=154.0, rate_hz=10.0)  # 10 Hz: seconds of F/T, few images
NOISE_N = 0.02


def _cfg(tool: UserTool, **kw: Any) -> SessionConfig:
    """A 3.6 s session at 10 Hz: unloaded for 1 s, a gentle ramp to 0.9 N over 1.2 s, a short move, release."""
    base = SessionConfig(
        mesh_file=str(tool.mesh), spec_file=str(tool.spec), frames=36, mesh_size_m=MESH, camera=SMALL,
        ft=FTConfig(noise_force_N=NOISE_N, noise_torque_Nm=0.001),
        load=LoadConfig(static_s=1.0, ramp_s=1.2, peak_force_N=0.9, move_frac=0.2, release_frac=0.1),
    )
    return replace(base, **kw)


@pytest.fixture(scope="module")
def tools(tmp_path_factory: pytest.TempPathFactory) -> dict[str, UserTool]:
    root = tmp_path_factory.mktemp("usertools")
    return {"blade": write_blade(root / "blade"), "fork": write_fork(root / "fork")}


@pytest.fixture(scope="module")
def blade_ros2(tools: dict[str, UserTool], tmp_path_factory: pytest.TempPathFactory) -> SessionInfo:
    out = tmp_path_factory.mktemp("blade") / "blade_run"
    return simulate_session(out, config=_cfg(tools["blade"], format="ros2", seed=3))


@pytest.fixture(scope="module")
def fork_ros1(tools: dict[str, UserTool], tmp_path_factory: pytest.TempPathFactory) -> SessionInfo:
    out = tmp_path_factory.mktemp("fork") / "fork_run"
    cfg = _cfg(tools["fork"], format="ros1", seed=4, camera=replace(SMALL, encoding="32FC1"),
               rig=RigConfig(sensor_roll_deg=90.0))
    return simulate_session(out, config=cfg)


def _truth(info: SessionInfo) -> dict[str, np.ndarray]:
    with np.load(info.truth_path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("which", ["blade", "fork"])
def test_truth_is_the_specs_tool_loaded_by_its_load_cases(
    which: str, tools: dict[str, UserTool], blade_ros2: SessionInfo, fork_ros1: SessionInfo
) -> None:
    info = blade_ros2 if which == "blade" else fork_ros1
    tool = tools[which]
    z = _truth(info)
    assert str(z["object"]) == tool.name == info.object
    assert str(z["tool_source"]) == "spec"
    np.testing.assert_allclose(z["fixture_box_m"], tool.fixture)
    cases = z["station_cases"]
    assert len(cases) >= 2
    # each station carries its case's force direction, scaled to the 0.9 N peak
    spec_f = tool.forces[cases]
    np.testing.assert_allclose(z["station_forces_N"], 0.9 * spec_f / np.linalg.norm(spec_f, axis=1)[:, None],
                               rtol=1e-12)
    static, loaded = z["frame_static"], z["frame_loaded"]
    assert static[:10].all()
    assert not static[10:].any()
    assert not loaded[static].any()
    assert loaded.any()
    peak = float(np.linalg.norm(z["contact_force_N"], axis=1).max())
    assert 0.6 < peak <= 0.9 + 1e-9
    # the FEM's own fixture reaction balances the applied load (linear FEM; 1e-6 of the peak: solver tolerance)
    np.testing.assert_allclose(z["fem_reaction_N"], -z["contact_force_N"], atol=1e-6 * peak)
    np.testing.assert_array_equal(z["reaction_N"], -z["contact_force_N"])
    # loaded frames deflect the tool, the tip most where the load is largest; nothing moves inside the fixture
    assert z["max_deflection_m"][loaded].max() > 1e-3
    assert np.all(z["max_deflection_m"][~loaded] == 0)
    held = np.all((z["nominal_vertices_m"] >= tool.fixture[:3]) & (z["nominal_vertices_m"] <= tool.fixture[3:]), axis=1)
    assert np.abs(z["deflection_m"][:, held]).max() < 1e-9
    # the wrench the contact exerts on the sensor is that load, turned into the sensor frame
    R_st = z["T_sensor_tool"][:3, :3]
    np.testing.assert_allclose(z["contact_wrench_sensor"][:, :3], z["contact_force_N"] @ R_st.T, atol=1e-12)
    if which == "blade":  # the spec's loads all lie in the x-z plane: so does every force of the session
        assert np.all(tool.forces[:, 1] == 0)
        assert np.all(z["contact_force_N"][:, 1] == 0)


def _replayed(info: SessionInfo) -> tuple[list[Any], Any, str, Any]:
    """Every aligned frame of the log as replay reads it, the tare and the object cloud / wrench preprocessor."""
    with open_log(info.log_path) as source:
        sel = select_topics(source, None, require_wrench=True, warn=False)
        ft, rest, origin = auto_tare_rest(source, sel.wrench)
        frames_iter, _ = first_frames(source, sel)
        frames = list(frames_iter)
    pre = SessionPreprocessor(calibration=CalibrationFile(), ft=ft, config=PreprocessConfig(object_frame="tool"))
    return frames, (ft, rest, origin), sel.depth, pre


@pytest.mark.parametrize("which", ["blade", "fork"])
def test_replay_reads_the_session_and_recovers_bias_and_reaction(
    which: str, blade_ros2: SessionInfo, fork_ros1: SessionInfo
) -> None:
    info = blade_ros2 if which == "blade" else fork_ros1
    z = _truth(info)
    frames, (ft, rest, origin), depth_topic, pre = _replayed(info)
    assert len(frames) == 36
    enc = "16UC1" if which == "blade" else "32FC1"
    assert {f.depth.encoding for f in frames} == {enc}
    assert str(z["depth_encoding"]) == enc
    if which == "blade":
        assert info.log_path.is_dir()  # a rosbag2 folder
        assert frames[0].depth.pixels.dtype == np.uint16
    else:
        assert info.log_path.suffix == ".bag"
        assert frames[0].depth.pixels.dtype == np.float32
        assert np.isnan(frames[0].depth.pixels).any()  # 32FC1: NaN marks no depth
    # --tare auto: the rest stretch is the unloaded first second, not the slow ramp after it
    at_rest = z["ft_wrench"][0]  # noiseless reading of the unloaded tool: bias + weight
    assert rest.stop_ns - origin < 1.05e9
    assert rest.duration_s > 0.5
    np.testing.assert_allclose(ft.bias_force_N, at_rest[:3], atol=0.3 * NOISE_N)  # the bound of tests/calibration
    # the wrench chain (compensation, the sensor's TF, u = -R_tool_sensor f) gives the truth's fixture reaction,
    # the 90-degree sensor roll included (a wrong rotation would be off by ~|u|); 5 sigma of the F/T noise
    by_time = {int(t): i for i, t in enumerate(z["frame_log_time_ns"])}
    errs = []
    for f in frames:
        pre.add_transforms(f.transforms)
        cw = pre.contact_wrench(f.wrench, stamp_ns=f.stamp_ns)
        u = reaction_force_in_object(cw.force_N, pre.tf.lookup("tool", cw.frame, f.stamp_ns))
        errs.append(np.abs(u - z["reaction_N"][by_time[f.log_time_ns]]).max())
    assert max(errs) < 5 * NOISE_N
    if which == "fork":  # sensor z stays along the tool axis, its x/y turned a quarter turn against the blade's
        R_st = z["T_sensor_tool"][:3, :3]
        np.testing.assert_allclose(R_st @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
        np.testing.assert_allclose(np.abs(R_st @ [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)
    del depth_topic


def _fixture_points(info: SessionInfo, tool: UserTool) -> tuple[int, int]:
    """Depth points (all frames) on the held handle (inside the fixture box, within 2 mm of the handle's bounding
    box, where the fingers reach along it) and on the rest of the tool's bounding box, in the tool frame."""
    z = _truth(info)
    V = z["nominal_vertices_m"]
    lo_f, hi_f = np.asarray(tool.fixture[:3]), np.asarray(tool.fixture[3:])
    held = np.all((lo_f <= V) & (hi_f >= V), axis=1)
    h_lo, h_hi = V[held].min(axis=0) - 0.002, V[held].max(axis=0) + 0.002
    h_hi[0] = V[held, 0].max() - 0.005  # the fingers end 5 mm short of the fixture box's end
    free_lo, free_hi = V[~held].min(axis=0) - 0.002, V[~held].max(axis=0) + 0.002
    T = z["T_optical_tool"]
    K = z["camera_K"]
    intr = Intrinsics(width=int(z["camera_width"]), height=int(z["camera_height"]), fx=K[0, 0], fy=K[1, 1],
                      cx=K[0, 2], cy=K[1, 2])
    n_held = n_free = 0
    with open_log(info.log_path) as source:
        sel = select_topics(source, None, warn=False)
        frames_iter, _ = first_frames(source, sel)
        for f in frames_iter:
            p_cam = depth_to_points(f.depth.pixels, intr, depth_scale_m=f.depth.depth_scale_m).points
            p = (p_cam - T[:3, 3]) @ T[:3, :3]  # optical -> tool (the tool is static)
            n_held += int(np.all((p >= np.maximum(h_lo, lo_f)) & (p <= np.minimum(h_hi, hi_f)), axis=1).sum())
            n_free += int(np.all((p >= free_lo) & (p <= free_hi) & (p[:, :1] > hi_f[0] + 0.01), axis=1).sum())
    return n_held, n_free


def test_fingers_occlude_the_fixture_and_nothing_else(tools: dict[str, UserTool], tmp_path: Path) -> None:
    tool = tools["fork"]
    cfg = _cfg(tool, frames=12, load=LoadConfig(peak_force_N=0.5), camera=replace(SMALL, rate_hz=30.0))
    with_f = simulate_session(tmp_path / "with", config=cfg)
    without = simulate_session(tmp_path / "without", config=replace(cfg, rig=replace(cfg.rig, gripper=False)))
    assert bool(_truth(with_f)["gripper_rendered"])
    assert not bool(_truth(without)["gripper_rendered"])
    held_w, free_w = _fixture_points(with_f, tool)
    held_wo, free_wo = _fixture_points(without, tool)
    assert held_wo > 100  # the handle is in view without the gripper
    assert held_w < 0.25 * held_wo, (held_w, held_wo)  # the fingers hide most of it
    # beyond the fixture the view is the same (same seed: the same noise; the fingers' shadow ends at the grip)
    assert abs(free_w - free_wo) <= 0.05 * free_wo


def test_cli_mesh_spec_and_dataset_routes(tools: dict[str, UserTool], tmp_path: Path) -> None:
    from virdo_est.dataset import BuildConfig, make_dataset

    tool = tools["blade"]
    runner = CliRunner()
    common = ["--frames", "12", "--no-gripper", "--loads", "3,1", "--peak-force", "0.7"]
    r = runner.invoke(main, ["simulate", str(tmp_path / "a"), "--mesh", str(tool.mesh), "--spec", str(tool.spec),
                             "--mesh-size", str(MESH), *common])
    assert r.exit_code == 0, r.output
    assert "wide_blade" in r.output
    za = np.load(tmp_path / "a.truth.npz")
    assert za["station_cases"].tolist() == [3, 1]
    assert not bool(za["gripper_rendered"])
    # the dataset route: the dataset's own FEM mesh and load cases (BC k = [[load]] k), no mesh or spec files
    data = tmp_path / "data"
    make_dataset(data, BuildConfig(objects=(), mesh_file=str(tool.mesh), spec_file=str(tool.spec), quick=True,
                                   workers=1))
    r = runner.invoke(main, ["simulate", str(tmp_path / "b"), "--dataset", str(data), *common])
    assert r.exit_code == 0, r.output
    zb = np.load(tmp_path / "b.truth.npz")
    assert str(zb["object"]) == "wide_blade"
    assert str(zb["tool_source"]) == "dataset"
    assert zb["station_cases"].tolist() == [3, 1]
    np.testing.assert_allclose(zb["fixture_box_m"], tool.fixture)
    np.testing.assert_allclose(zb["station_forces_N"], za["station_forces_N"], rtol=1e-9)  # the spec's forces
    # both routes mesh the same surface at 6 mm: the same shape, loaded alike (element layouts may differ)
    np.testing.assert_allclose(zb["nominal_vertices_m"].max(0), za["nominal_vertices_m"].max(0), atol=1e-6)
    tip_a = np.abs(za["tip_deflection_m"]).max()
    tip_b = np.abs(zb["tip_deflection_m"]).max()
    assert tip_a > 5e-4
    assert abs(tip_a - tip_b) < 0.2 * tip_a
    # bad input: one-line errors naming the problem
    for args, needle in (
        (["--mesh", str(tool.mesh)], "--spec"),
        (["--mesh", str(tool.mesh), "--spec", str(tool.spec), "--object", "x"], "--object"),
        (["--dataset", str(data), "--object", "nope"], "nope"),
        (["--dataset", str(data), "--loads", "8"], "no load case 8"),  # BC 8 is a blend of two of the spec's loads
        (["--dataset", str(data), "--mesh-size", "0.004"], "--mesh-size"),
        (["--mesh", str(tool.mesh), "--spec", str(tool.spec), "--loads", "0,99"], "99"),
    ):
        r = runner.invoke(main, ["simulate", str(tmp_path / "bad"), "--frames", "12", *args])
        assert r.exit_code != 0
        assert needle in r.output, r.output
        assert "Traceback" not in r.output
    with pytest.raises(VirdoError, match="--loads"):
        SessionConfig(load=LoadConfig(spec_loads=(0,))).validate()


def test_replay_report_says_which_rest_stretch_the_tare_used(blade_ros2: SessionInfo, tmp_path: Path) -> None:
    """``--tare auto``'s summary line and the JSON report's ``tare_rest``: the unloaded first second, how still."""
    import json

    from replay.commands.replay import _summary_table
    from replay.pipeline import ReplayOptions, replay_log

    report = replay_log(blade_ros2.log_path, ReplayOptions(object_name="spatula", object_frame="tool", max_frames=2,
                                                           progress=False, json_report=tmp_path / "r.json",
                                                           use_truth=False))
    rest = report.tare_rest
    assert rest is not None
    assert rest["start_s"] == 0.0
    assert 0.5 < rest["stop_s"] < 1.05
    assert rest["ended_by"] == "change"
    assert max(rest["noise_force_N"]) == pytest.approx(NOISE_N, rel=0.3)
    assert rest["trend_t_max"] <= 4.0
    z = _truth(blade_ros2)
    np.testing.assert_allclose(rest["bias_force_N"], z["ft_wrench"][0, :3], atol=0.3 * NOISE_N)
    assert json.loads((tmp_path / "r.json").read_text())["tare_rest"]["samples"] == rest["samples"]
    line = next(ln for ln in _summary_table(report).splitlines() if ln.startswith("F/T compensation"))
    assert "at rest over 0.00-" in line
    assert "noise" in line
    assert "trend" in line
