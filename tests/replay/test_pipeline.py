"""End to end: simulated sessions in the three formats replayed with the shipped model, outputs read back by
independent readers; a re-encoded session agrees with the original; the input is never modified; an interrupted
replay leaves no output that looks complete.

The model is the one shipped in the package (``VIRDO_EST_TEST_MODEL`` may point at another file)."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from rosbags.highlevel import AnyReader

from replay.cli import main
from replay.errors import ReplayError
from replay.pipeline import ReplayOptions, ReplayReport, replay_log
from replay.simulate import (
    CameraConfig,
    RobustnessConfig,
    SessionConfig,
    SessionInfo,
    TopicConfig,
    simulate_session,
)

MODEL = os.environ.get("VIRDO_EST_TEST_MODEL", "default")
MESH = 0.006  # coarse FEM mesh for the simulator: fast, same physics
FRAMES = 20
OBJECT = "spatula"


def _cfg(**kw: Any) -> SessionConfig:
    return replace(SessionConfig(object=OBJECT, frames=FRAMES, mesh_size_m=MESH, seed=3), **kw)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SessionInfo]:
    root = tmp_path_factory.mktemp("pipeline_sessions")
    out = {fmt: simulate_session(root / f"run_{fmt}", config=_cfg(format=fmt)) for fmt in ("mcap", "ros1", "ros2")}
    out["reencoded"] = simulate_session(
        root / "run_reencoded",
        config=_cfg(
            format="mcap",
            camera=CameraConfig(encoding="32FC1"),
            topics=TopicConfig(depth="/rig/depth/image", camera_info="/rig/depth/info", wrench="/wrist/ft"),
            robustness=RobustnessConfig(drop_depth_fraction=0.05, jitter_ms=2.0, extra_topics=True),
        ),
    )
    # the mcap session again, its depth as image_transport's compressedDepth (PNG: lossless for 16UC1)
    out["compressed"] = simulate_session(
        root / "run_compressed", config=_cfg(format="mcap", camera=CameraConfig(transport="compressedDepth"))
    )
    return out


@pytest.fixture(scope="module")
def replays(
    sessions: dict[str, SessionInfo], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[ReplayReport, dict[str, Path], str, str]]:
    root = tmp_path_factory.mktemp("pipeline_out")
    results = {}
    for name, info in sessions.items():
        before = _digest(info.log_path)
        suffix = ".bag" if info.format == "ros1" else ".mcap"
        outs = {
            "rrd": root / f"{name}.rrd",
            "mcap": root / f"{name}.annotated{suffix}",
            "json": root / f"{name}.json",
            "png": root / f"{name}.png",
        }
        report = replay_log(
            info.log_path,
            ReplayOptions(
                model=MODEL,
                rrd=outs["rrd"],
                mcap=outs["mcap"],
                json_report=outs["json"],
                png_report=outs["png"],
                progress=False,
            ),
        )
        results[name] = (report, outs, before, _digest(info.log_path))
    return results


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_end_to_end_each_format(fmt: str, sessions: dict[str, SessionInfo], replays: dict[str, Any]) -> None:
    report, outs, before, after = replays[fmt]
    info = sessions[fmt]
    assert before == after, "replay modified its input log"
    assert report.frames == info.depth_frames_written
    # the filter's gate may flag a frame at the load's sharpest change, not a run of them
    assert report.frames_estimated >= report.frames - 3
    assert report.accuracy is not None, "the truth sidecar beside the log was not picked up"
    # a trained model recovers the deflection to well under the deflection itself
    acc = report.accuracy
    assert acc["tip_deflection_err_m_mean"] < 0.5 * max(acc["tip_deflection_m_mean"], 0.004)
    assert acc["cd_mean"] < 5e-3

    js = json.loads(outs["json"].read_text())
    for key in ("frames", "frames_estimated", "frames_flagged", "wall_s", "fps", "realtime_factor", "accuracy"):
        assert key in js
    for key in ("cd_mean", "deflection_err_m_mean", "tip_deflection_err_m_mean"):
        assert np.isfinite(js["accuracy"][key])
    # the start-up is part of the wall time, and the rate after it is the faster one
    assert 0 < js["stage_s"]["start"] < js["wall_s"]
    assert js["realtime_factor_after_start"] > js["realtime_factor"] > 0
    assert js["realtime_factor_after_start"] == pytest.approx(
        js["duration_s"] / (js["wall_s"] - js["stage_s"]["start"]))
    assert outs["png"].stat().st_size > 10_000

    # the annotated log, read by rosbags: every input topic with its count, plus the estimates, one per frame
    with AnyReader([info.log_path]) as r_in:
        counts_in = {c.topic: 0 for c in r_in.connections}
        for c, _, _ in r_in.messages():
            counts_in[c.topic] += 1
    with AnyReader([outs["mcap"]]) as r_out:
        counts_out: dict[str, int] = {}
        types_out = {}
        for c, _, _ in r_out.messages():
            counts_out[c.topic] = counts_out.get(c.topic, 0) + 1
            types_out[c.topic] = c.msgtype
    for topic, n in counts_in.items():
        assert counts_out.get(topic) == n, topic
    added = {t: n for t, n in counts_out.items() if t.startswith("/virdo_est/")}
    assert added, "no estimate topic in the annotated log"
    assert all(n == report.frames for n in added.values()), added
    assert "sensor_msgs/msg/PointCloud2" in {types_out[t] for t in added}


def test_annotated_mcap_read_by_mcap_ros2(replays: dict[str, Any]) -> None:
    """The second, independent reader (mcap + mcap-ros2-support) agrees with rosbags on the added topics."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    report, outs, _, _ = replays["mcap"]
    n_cloud = 0
    log_times = set()
    with outs["mcap"].open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic.startswith("/virdo_est/") and "PointCloud2" in _schema.name:
                n_cloud += 1
                log_times.add(message.log_time)
                assert decoded.header.frame_id == report.object_frame
                names = [f.name for f in decoded.fields]
                assert {"x", "y", "z"} <= set(names)
                assert any("deflection" in n for n in names)
    assert n_cloud == report.frames
    assert len(log_times) == report.frames


def test_rrd_read_back_with_rerun(replays: dict[str, Any]) -> None:
    from rerun.chunk import RrdReader

    _report, outs, _, _ = replays["mcap"]
    reader = RrdReader(outs["rrd"])
    entities = set(reader.store().schema().entity_paths())
    for expected in ("/world/object/mesh", "/world/camera/depth", "/world/object/cloud", "/plots/latent"):
        assert expected in entities, entities


def test_reencoded_session_agrees_with_the_original(replays: dict[str, Any], sessions: dict[str, SessionInfo]) -> None:
    """32FC1 metres instead of 16UC1 mm, other topic names, extra topics, 5 % of depth frames dropped, 2 ms jitter:
    the estimates stay within tolerance of the original session's."""
    orig, _, _, _ = replays["mcap"]
    reenc, _, before, after = replays["reencoded"]
    assert before == after
    assert reenc.frames == sessions["reencoded"].depth_frames_written
    assert reenc.frames < orig.frames or sessions["reencoded"].depth_frames_written == orig.frames
    assert reenc.topics["depth"] == "/rig/depth/image"
    assert reenc.topics["wrench"] == "/wrist/ft"
    assert orig.accuracy is not None
    assert reenc.accuracy is not None
    tip_o = orig.accuracy["tip_deflection_err_m_mean"]
    tip_r = reenc.accuracy["tip_deflection_err_m_mean"]
    assert abs(tip_r - tip_o) < 2e-3 + 0.3 * tip_o
    assert reenc.accuracy["cd_mean"] < 2.0 * orig.accuracy["cd_mean"] + 2e-4


def test_compressed_depth_session_gives_the_same_estimates(replays: dict[str, Any]) -> None:
    """The same session with its depth recorded as ``…/compressedDepth`` PNG instead of raw 16UC1: lossless, so the
    replay finds the topic and its CameraInfo by itself and writes the same estimates, byte for byte."""
    raw, raw_outs, _, _ = replays["mcap"]
    comp, comp_outs, before, after = replays["compressed"]
    assert before == after
    assert comp.topics["depth"] == "/camera/depth/image_rect_raw/compressedDepth"
    assert comp.topics["camera_info"] == raw.topics["camera_info"]
    assert comp.frames == raw.frames
    assert comp.accuracy == raw.accuracy
    est = _estimate_messages(comp_outs["mcap"])
    assert len(est) >= 3 * comp.frames
    assert est == _estimate_messages(raw_outs["mcap"])


def test_ros1_profile_mcap_replays_like_its_bag(replays: dict[str, Any], sessions: dict[str, SessionInfo],
                                                tmp_path: Path) -> None:
    """A ROS 1 session as a ros1-profile MCAP (what ``mcap convert`` makes of a bag; here the annotated log's copy of
    it): read with the mcap backend's ROS 1 decoding, the replay's accuracy is the bag's."""
    from replay.sinks import McapAnnotator

    bag_report = replays["ros1"][0]
    info = sessions["ros1"]
    ros1_mcap = tmp_path / "session_ros1.mcap"
    with McapAnnotator(info.log_path, ros1_mcap) as ann:
        pass
    assert ann.output_format == "mcap-ros1"
    report = replay_log(ros1_mcap, ReplayOptions(model=MODEL, truth=info.truth_path, object_name=OBJECT,
                                                 progress=False))
    assert report.frames == bag_report.frames
    assert report.topics["depth"] == bag_report.topics["depth"]
    assert report.accuracy == bag_report.accuracy


def test_interrupted_replay_leaves_no_output(sessions: dict[str, SessionInfo], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import replay.writeout as writeout

    real = writeout.frame_output
    calls = {"n": 0}

    def failing(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(writeout, "frame_output", failing)
    info = sessions["mcap"]
    before = _digest(info.log_path)
    outs = [tmp_path / "x.rrd", tmp_path / "x.mcap", tmp_path / "x.json"]
    with pytest.raises(KeyboardInterrupt):
        replay_log(
            info.log_path,
            ReplayOptions(model=MODEL, rrd=outs[0], mcap=outs[1], json_report=outs[2], progress=False, max_frames=8),
        )
    assert calls["n"] == 5
    assert not any(p.exists() for p in outs)
    assert list(tmp_path.iterdir()) == [], "temporary files were left behind"
    assert _digest(info.log_path) == before


def test_cli_replay_bad_input_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    result = CliRunner().invoke(main, ["replay", str(bad), "--quiet"])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    assert result.output.strip().startswith("error:")
    assert len(result.output.strip().splitlines()) == 1


def test_unknown_object_is_a_clear_error(sessions: dict[str, SessionInfo]) -> None:
    with pytest.raises(ReplayError, match="--object 'no_such_tool'"):
        replay_log(sessions["mcap"].log_path, ReplayOptions(model=MODEL, object_name="no_such_tool", progress=False))


def test_log_without_depth_is_named_before_the_model(shared_fixtures: Path) -> None:
    """A real ROS 1 bag with no depth topic: the error names the file and what is missing, not the model."""
    bag = shared_fixtures / "rosbag_js" / "example.bag"
    before = _digest(bag)
    result = CliRunner().invoke(main, ["replay", str(bag), "--quiet"])
    assert result.exit_code == 1
    assert "no depth topic" in result.output
    assert str(bag) in result.output
    assert _digest(bag) == before


def _estimate_messages(path: Path) -> list[tuple[str, int, bytes]]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(fh).iter_messages()
                if c.topic.startswith("/virdo_est/")]


def _rrd_depth_images(path: Path) -> dict[int, bytes]:
    """frame → the raw bytes of its DepthImage in a Rerun recording (read with rerun's own reader)."""
    from rerun.chunk import RrdReader

    out: dict[int, bytes] = {}
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path != "/world/camera/depth":
            continue
        rb = chunk.to_record_batch()
        if "DepthImage:buffer" not in rb.schema.names:
            continue
        for frame, buf in zip(rb.column("frame").to_pylist(), rb.column("DepthImage:buffer").to_pylist(), strict=True):
            out[int(frame)] = bytes(buf[0])
    return out


def test_concurrent_writer_gives_the_outputs_of_the_sequential_one(sessions: dict[str, SessionInfo],
                                                                    tmp_path: Path) -> None:
    """The writer process (the default without smoothing: the depth images come with the estimates through the
    pipe) and the in-process writing pass (which re-reads them from the log) write the same estimate messages,
    byte for byte, and Rerun recordings with the same entities and the same depth images."""
    from rerun.chunk import RrdReader

    info = sessions["mcap"]
    outs = {}
    for mode in (True, False):
        o = {"rrd": tmp_path / f"{mode}.rrd", "mcap": tmp_path / f"{mode}.mcap"}
        rep = replay_log(info.log_path, ReplayOptions(model=MODEL, rrd=o["rrd"], mcap=o["mcap"], progress=False,
                                                      max_frames=10, concurrent_write=mode))
        assert ("writer_process" in rep.stage_s) is mode
        if mode:  # its wall time (from its start) and its CPU time, imports included
            assert 0 < rep.stage_s["writer_process_cpu"] < rep.wall_s * 1.5
        outs[mode] = o
    a, b = _estimate_messages(outs[True]["mcap"]), _estimate_messages(outs[False]["mcap"])
    assert len(a) > 10
    assert a == b
    ents = [set(RrdReader(outs[m]["rrd"]).store().schema().entity_paths()) for m in (True, False)]
    assert ents[0] == ents[1]
    depth = [_rrd_depth_images(outs[m]["rrd"]) for m in (True, False)]
    assert sorted(depth[0]) == list(range(10))
    assert depth[0] == depth[1]
    assert len(set(depth[0].values())) == 10  # ten different images, not one repeated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["False.mcap", "False.rrd", "True.mcap", "True.rrd"]


def test_a_failing_writer_process_is_one_error_and_leaves_no_partial_file(sessions: dict[str, SessionInfo],
                                                                          tmp_path: Path) -> None:
    """The Rerun output is a folder (so the writer process's final rename fails): one ReplayError naming the
    failure, and neither output nor any temporary file is left behind."""
    blocker = tmp_path / "out.rrd"
    blocker.mkdir()
    (blocker / "keep").write_text("x")
    with pytest.raises(ReplayError, match="writing the outputs failed"):
        replay_log(sessions["mcap"].log_path, ReplayOptions(model=MODEL, rrd=blocker, mcap=tmp_path / "out.mcap",
                                                            progress=False, max_frames=6))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.rrd"]
    assert [p.name for p in blocker.iterdir()] == ["keep"]


def test_outputs_are_checked_before_any_work(sessions: dict[str, SessionInfo], tmp_path: Path) -> None:
    log = sessions["mcap"].log_path
    with pytest.raises(ReplayError, match=r"--rrd .*the output directory .* does not exist"):
        replay_log(log, ReplayOptions(model=MODEL, rrd=tmp_path / "no" / "x.rrd", progress=False))
    with pytest.raises(ReplayError, match="would overwrite the input log"):
        replay_log(log, ReplayOptions(model=MODEL, mcap=log, progress=False))


def test_a_writer_process_that_dies_at_once_is_one_error(sessions: dict[str, SessionInfo], tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The writer's interpreter exits without reading a byte (here: ``false`` in its place): the replay ends
    with one ReplayError giving the exit code, instead of hanging or leaving files."""
    import shutil
    import sys

    monkeypatch.setattr(sys, "executable", shutil.which("false") or "/bin/false")
    with pytest.raises(ReplayError, match=r"writer process stopped without an answer \(exit code 1\)"):
        replay_log(sessions["mcap"].log_path, ReplayOptions(model=MODEL, rrd=tmp_path / "x.rrd", progress=False,
                                                            max_frames=4))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="F_SETPIPE_SZ is Linux's")
def test_the_writer_pipe_takes_a_frame_in_one_write() -> None:
    import fcntl

    from replay.writeout import _widen_pipe

    r, w = os.pipe()
    with os.fdopen(r, "rb") as fr, os.fdopen(w, "wb") as fw:
        before = fcntl.fcntl(fw.fileno(), fcntl.F_GETPIPE_SZ)
        _widen_pipe(fw)
        assert before < 1 << 20
        assert fcntl.fcntl(fw.fileno(), fcntl.F_GETPIPE_SZ) >= 1 << 20
        _widen_pipe(fr, size=1 << 40)  # beyond the limit: ignored, no error


@pytest.mark.parametrize("smooth", ["none", "rts"])
def test_what_the_pipeline_keeps_of_written_frames_does_not_change_the_outputs(
    smooth: str, sessions: dict[str, SessionInfo], tmp_path: Path
) -> None:
    """Without a truth sidecar the pipeline drops each written frame's shape and cloud (bounded memory on long
    logs); with one it keeps them for the comparison. The estimates written are the same byte for byte, and the
    report's per-frame scalars (the PNG's series) too."""
    info = sessions["mcap"]
    msgs, reports = [], []
    for use_truth in (True, False):
        out = tmp_path / f"{smooth}_{use_truth}.mcap"
        opts = ReplayOptions(model=MODEL, object_name=info.object, mcap=out, smooth=smooth,  # type: ignore[arg-type]
                             progress=False, max_frames=8, use_truth=use_truth)
        rep = replay_log(info.log_path, opts)
        msgs.append(_estimate_messages(out))
        reports.append(rep)
    assert len(msgs[0]) > 8
    assert msgs[0] == msgs[1]
    assert reports[0].accuracy is not None
    assert reports[1].accuracy is None
    assert reports[0].frames_flagged == reports[1].frames_flagged


def test_deflections_a_user_reads_are_right_at_rest_and_under_load(replays: dict[str, Any]) -> None:
    """Issue 15's goals on a replayed session (against the simulator's FEM truth): the bend at rest (mean
    estimated tip deflection over the unloaded frames before the load) below 0.3 mm, the tip error within
    15 % of the true tip deflection over the loaded frames, the surface within a third of the undeformed shape's
    error. Measured with the shipped model: 0.12 mm, 6 %, 0.09 against 2.05 mm (60 frames)."""
    a = replays["mcap"][0].accuracy
    assert 0 < a["frames_loaded"] < a["frames_compared"]  # the session starts unloaded
    assert a["bend_at_rest_m_mean"] < 3e-4
    assert a["tip_deflection_err_frac"] < 0.15
    assert a["surface_err_m_rms"] < a["nominal_surface_err_m_rms"] / 3
