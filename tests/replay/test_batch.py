"""``virdo-est batch``: discovery, the serial and the Ray engine (the same estimates, byte for byte), a failing log
isolated with its one-line error and exit status 1, a Ray worker killed mid-task, and a long log replayed in time
slices against the serial replay.

The Ray tests share one local Ray (``num_cpus=2``, no dashboard, no usage report) started once for the module; the
module's tests run in one xdist worker (``xdist_group``; ``make test`` passes ``--dist loadgroup``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from replay.batch import BatchOptions, discover_logs, output_names, replay_logs, replay_sliced
from replay.cli import main
from replay.errors import ReplayError
from replay.pipeline import ReplayOptions, replay_log
from replay.simulate import CameraConfig, SessionConfig, SessionInfo, simulate_session

pytestmark = pytest.mark.xdist_group("ray")

MODEL = os.environ.get("VIRDO_EST_TEST_MODEL", "default")
OBJECT = "spatula"


def _cfg(**kw: Any) -> SessionConfig:
    """Small sessions: 20 frames (the shortest with a static stretch for the tare), a 320 x 240 camera (the
    default's field of view)."""
    camera = CameraConfig(width=320, height=240, focal_px=307.5)
    return replace(SessionConfig(object=OBJECT, frames=20, mesh_size_m=0.006, seed=11, camera=camera), **kw)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SessionInfo]:
    """A folder holding a ROS 2 MCAP, a ROS 1 bag and a rosbag2 folder (with their truth sidecars), and a file
    that is not a log; and, outside it, a longer session."""
    root = tmp_path_factory.mktemp("fleet")
    logs = root / "logs"
    logs.mkdir()
    out = {fmt: simulate_session(logs / f"run_{fmt}", config=_cfg(format=fmt, seed=11 + i))
           for i, fmt in enumerate(("mcap", "ros1", "ros2"))}
    (logs / "notes.txt").write_text("not a log\n")
    (root / "long").mkdir()
    out["long"] = simulate_session(root / "long" / "long_run", config=_cfg(frames=60, seed=5))
    return out


@pytest.fixture(scope="module")
def ray_local() -> Any:
    """One local Ray for the module's Ray tests."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _estimates(path: Path) -> list[tuple[str, int, bytes]]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(fh).iter_messages()
                if c.topic.startswith("/virdo_est/")]


def _batch_json(out: Path) -> dict[str, Any]:
    return json.loads((out / "batch.json").read_text())


def _run_cli(*args: str) -> Any:
    return CliRunner().invoke(main, ["batch", *args, "--quiet"], catch_exceptions=False)


def test_discovery_finds_the_three_formats_and_ignores_the_rest(tmp_path: Path) -> None:
    (tmp_path / "a.mcap").write_bytes(b"x")
    (tmp_path / "a.truth.npz").write_bytes(b"x")
    (tmp_path / "b.bag").write_bytes(b"x")
    (tmp_path / "day2" / "bag2").mkdir(parents=True)
    (tmp_path / "day2" / "bag2" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp_path / "day2" / "bag2" / "bag2_0.mcap").write_bytes(b"x")  # part of the folder, not a log of its own
    (tmp_path / "day2" / "c.mcap").write_bytes(b"x")
    (tmp_path / "day2" / "c.annotated.mcap").write_bytes(b"x")  # an output
    (tmp_path / ".a.mcap.x1y2.partial").mkdir()  # a writer's temporary folder
    (tmp_path / "readme.txt").write_text("x")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "d.mcap").write_bytes(b"x")
    logs = discover_logs(tmp_path, exclude=[tmp_path / "out"])
    assert [p.relative_to(tmp_path).as_posix() for p in logs] == ["a.mcap", "b.bag", "day2/bag2", "day2/c.mcap"]
    assert output_names(logs, tmp_path) == ["a", "b", "day2__bag2", "day2__c"]
    # two logs that would share a name keep their suffixes
    assert output_names([tmp_path / "r.mcap", tmp_path / "r.bag"], tmp_path) == ["r.mcap", "r.bag"]


def test_serial_and_ray_runs_give_the_same_estimates_byte_for_byte(fleet: dict[str, SessionInfo], ray_local: Any,
                                                                   tmp_path: Path) -> None:
    logs = fleet["mcap"].log_path.parent
    res = {}
    for engine in ("serial", "ray"):
        out = tmp_path / engine
        r = _run_cli(str(logs), "--out", str(out), "--engine", engine, "--workers", "2", "--model", MODEL)
        assert r.exit_code == 0, r.output
        res[engine] = out
        batch = _batch_json(out)
        assert batch["engine"] == engine
        assert batch["workers"] == (1 if engine == "serial" else 2)
        assert batch["sessions_per_hour"] == pytest.approx(3 * 3600 / batch["wall_s"])
        assert [Path(s["log"]).name for s in batch["sessions"]] == ["run_mcap.mcap", "run_ros1.bag", "run_ros2"]
        for s in batch["sessions"]:
            assert s["status"] == "ok"
            assert s["error"] is None
            assert s["wall_s"] > 0
            assert s["report"]["frames"] == 20
            assert s["report"]["model"] == MODEL  # as given, not a Ray worker's cached copy
            assert s["report"]["accuracy"]["frames_compared"] == 20
        names = sorted(p.name for p in out.iterdir())
        expected = sorted(f"run_{f}{suffix}" for f in ("mcap", "ros1", "ros2")
                          for suffix in (".annotated.mcap", ".report.json", ".rrd"))
        assert names == ["batch.json", *expected]
        assert json.loads((out / "run_ros1.report.json").read_text()) == batch["sessions"][1]["report"]
    for fmt in ("mcap", "ros1", "ros2"):
        serial, ray_ = (_estimates(res[e] / f"run_{fmt}.annotated.mcap") for e in ("serial", "ray"))
        assert len(serial) == 4 * 20  # state, mesh, surface, wrench per frame
        assert serial == ray_


def _broken_folder(fleet: dict[str, SessionInfo], root: Path) -> Path:
    logs = root / "logs"
    logs.mkdir()
    good = fleet["ros1"]
    shutil.copy(good.log_path, logs / good.log_path.name)
    shutil.copy(good.truth_path, logs / good.truth_path.name)
    data = fleet["mcap"].log_path.read_bytes()
    (logs / "cut.mcap").write_bytes(data[: len(data) // 2])  # a recording that stopped half-way
    return logs


def test_a_truncated_log_fails_alone_with_its_one_line_error(fleet: dict[str, SessionInfo], ray_local: Any,
                                                            tmp_path: Path) -> None:
    logs = _broken_folder(fleet, tmp_path)
    before = (logs / "cut.mcap").read_bytes()
    out = tmp_path / "out"
    r = _run_cli(str(logs), "--out", str(out), "--engine", "ray", "--no-rrd", "--model", MODEL)
    assert r.exit_code == 1
    batch = _batch_json(out)
    cut, good = batch["sessions"]
    assert cut["status"] == "failed"
    assert cut["report"] is None
    assert "cut.mcap" in cut["error"]
    assert "truncated" in cut["error"]
    assert "\n" not in cut["error"]
    assert "Traceback" not in r.output
    assert good["status"] == "ok"
    assert good["report"]["frames"] == 20
    assert sorted(p.name for p in out.iterdir()) == ["batch.json", "run_ros1.annotated.mcap",
                                                      "run_ros1.report.json"]
    assert (logs / "cut.mcap").read_bytes() == before
    assert batch["sessions_per_hour"] == pytest.approx(3600 / batch["wall_s"])


def test_without_ray_the_ray_engine_is_one_clear_line(fleet: dict[str, SessionInfo], tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    r = CliRunner().invoke(main, ["batch", str(fleet["mcap"].log_path.parent), "--out", str(tmp_path / "o"),
                                  "--engine", "ray"])
    assert r.exit_code == 1
    assert r.output.strip() == "error: --engine ray needs Ray, which is not installed: pip install 'virdo-est[ray]'"
    assert not (tmp_path / "o").exists()
    with pytest.raises(ReplayError, match="needs Ray"):
        replay_logs([fleet["mcap"].log_path], tmp_path / "o", BatchOptions(engine="ray"))


def _writer_of(out: Path, output: str) -> int | None:
    """The pid of the process holding a temporary file of ``OUT/output`` open (the replay's writer process)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for fd in (proc / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith(str(out / f".{output}.")):
                    return int(proc.name)
        except OSError:
            continue
    return None


def test_a_worker_killed_mid_task_is_reported_failed_and_leaves_no_output(fleet: dict[str, SessionInfo],
                                                                         ray_local: Any, tmp_path: Path) -> None:
    """The Ray worker replaying the long log is killed (SIGKILL) while its writer process has the outputs open
    under temporary names: that log is failed (not retried: ``retries=0``), nothing is left at its paths, the
    other log completes."""
    long_log, short = fleet["long"].log_path, fleet["ros2"].log_path
    out = tmp_path / "out"
    killed: list[int] = []

    def kill_when_writing() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            writer = _writer_of(out, "long_run.annotated.mcap")
            if writer is not None and _writer_of(out, "long_run.rrd") is not None:
                worker = int(Path(f"/proc/{writer}/stat").read_text().rsplit(")", 1)[1].split()[1])
                os.kill(worker, signal.SIGKILL)
                killed.append(worker)
                return
            time.sleep(0.02)

    watcher = threading.Thread(target=kill_when_writing, daemon=True)
    watcher.start()
    result = replay_logs([long_log, short], out, BatchOptions(model=MODEL, engine="ray", workers=2,
                                                              progress=False))
    watcher.join()
    assert killed, "the long log's writer process was never seen"
    bad, good = result.sessions
    assert bad.status == "failed"
    assert bad.error is not None
    assert "the Ray worker replaying it died" in bad.error
    assert "\n" not in bad.error
    assert good.status == "ok"
    left = sorted(p.name for p in out.iterdir())
    assert left == ["batch.json", "run_ros2.annotated.mcap", "run_ros2.report.json", "run_ros2.rrd"]
    assert _batch_json(out)["sessions"][0]["status"] == "failed"
    assert not result.ok


def _frames(log: Path, **kw: Any) -> tuple[Any, list[Any]]:
    outs: list[Any] = []
    rep = replay_log(log, ReplayOptions(model=MODEL, progress=False, on_frame=outs.append, **kw))
    return rep, outs


def test_a_time_window_keeps_its_frames_and_warms_up_on_the_ones_before(fleet: dict[str, SessionInfo]) -> None:
    """With RTS smoothing: a window whose warm-up reaches back to the first frame and whose overlap reaches the
    last one smooths exactly what the whole replay smoothed; its kept frames are those of the window."""
    log = fleet["long"].log_path
    full_rep, full = _frames(log, smooth="rts")
    times = [f.log_time_ns for f in full]
    rep, part = _frames(log, smooth="rts", start_ns=times[30], end_ns=times[50], warmup_ns=times[30] - times[0],
                        overlap_ns=times[-1] - times[50] + 1)
    assert [f.index for f in part] == list(range(30, 50))
    assert rep.frames == 20
    assert rep.accuracy is not None
    assert rep.accuracy["frames_compared"] == 20
    for a, b in zip(full[30:50], part, strict=True):
        np.testing.assert_array_equal(a.latent, b.latent)
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
    assert full_rep.frames == 60
    # without the overlap the backward pass misses the frames after the window: its last frames change most
    _, short = _frames(log, smooth="rts", start_ns=times[30], end_ns=times[50], warmup_ns=times[30] - times[0])
    d = [float(np.abs(a.latent - b.latent).max()) for a, b in zip(short, part, strict=True)]
    assert d[-1] > 0
    assert d[-1] > d[0]


def _states(path: Path) -> list[Any]:
    from mcap_ros2.reader import read_ros2_messages

    return [m.ros_msg for m in read_ros2_messages(str(path), topics=["/virdo_est/state"])]


def test_a_long_log_in_time_slices_agrees_with_the_serial_replay(fleet: dict[str, SessionInfo],
                                                                 tmp_path: Path) -> None:
    """Two slices, the second warmed up on 0.5 s (15 frames) before its start. The per-frame solve re-anchors on a
    schedule and keeps solver state (a residual average, the previous vertices), so a slice does not converge
    onto the serial estimates exactly: the tolerance is the estimate's own error against the truth. The slices'
    tip deflections differ from the serial ones by less than the serial estimate's mean tip error, and their
    error against the truth is within 30 % of the serial one; the first slice is the serial replay's first
    half, byte for byte."""
    info = fleet["long"]
    out = tmp_path / "out"
    out.mkdir()
    serial = replay_log(info.log_path, ReplayOptions(model=MODEL, progress=False,
                                                     mcap=tmp_path / "serial.annotated.mcap"))
    rep = replay_sliced(info.log_path, out, BatchOptions(model=MODEL, rrd=False, progress=False), slices=2,
                        warmup_s=0.5)
    assert sorted(p.name for p in out.iterdir()) == ["long_run.annotated.mcap", "long_run.report.json"]
    assert rep["frames"] == serial.frames == 60
    assert sum(s["frames"] for s in rep["slices"]) == 60
    assert min(s["frames"] for s in rep["slices"]) >= 25
    a = _estimates(tmp_path / "serial.annotated.mcap")
    b = _estimates(out / "long_run.annotated.mcap")
    assert [(t, lt) for t, lt, _ in a] == [(t, lt) for t, lt, _ in b]  # the same frames, in the same order
    first = rep["slices"][0]["frames"]
    assert [m for m in a if m[0] == "/virdo_est/state"][:first] == [m for m in b if m[0] == "/virdo_est/state"][:first]
    sa, sb = _states(tmp_path / "serial.annotated.mcap"), _states(out / "long_run.annotated.mcap")
    assert [m.frame_index for m in sb] == list(range(60))

    def tip(m: Any) -> np.ndarray:
        return np.array([m.tip_deflection.x, m.tip_deflection.y, m.tip_deflection.z])

    diff = np.array([np.linalg.norm(tip(x) - tip(y)) for x, y in zip(sa[first:], sb[first:], strict=True)])
    acc = serial.accuracy
    assert acc is not None
    assert diff.mean() < acc["tip_deflection_err_m_mean"]
    assert rep["accuracy"]["deflection_err_m_mean"] == pytest.approx(acc["deflection_err_m_mean"], rel=0.3)
    assert rep["accuracy"]["tip_deflection_err_m_mean"] == pytest.approx(acc["tip_deflection_err_m_mean"], rel=0.3)
