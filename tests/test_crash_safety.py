"""SIGKILL at random moments: ``simulate``, ``replay``, ``dataset make --quick`` and ``train --quick`` killed while
they write leave no file at any output path, and a later run with the same outputs (no ``--overwrite``) succeeds.

Each command runs as a real process (``python -m replay.cli``); the kill lands a seeded random time after the
process has begun writing (its first temporary file or folder has appeared), when a half-written output would
exist if writes were not atomic. SIGKILL runs no clean-up, so temporary files may stay behind: they are hidden
(dot-names), never at an output path, and the later run (in this process, to save the start-up) must not trip on
them. A handful of kills in all, to keep the suite fast.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from click.testing import CliRunner

from replay.cli import main

ROOT = Path(__file__).resolve().parents[1]
RNG = random.Random(16)


def start(*args: str, cwd: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "replay.cli", *args], cwd=cwd, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def kill_while_writing(proc: subprocess.Popen[bytes], started: Callable[[], bool], *, spread_s: float,
                       timeout_s: float = 120.0) -> float:
    """SIGKILL ``proc`` a random time in [0, ``spread_s``) after ``started()`` first holds; the delay used."""
    t_end = time.monotonic() + timeout_s
    while not started():
        assert proc.poll() is None, f"finished before writing began: {proc.stderr.read().decode()[-500:]}"  # type: ignore[union-attr]
        assert time.monotonic() < t_end, "never began writing"
        time.sleep(0.01)
    delay = RNG.uniform(0.0, spread_s)
    time.sleep(delay)
    assert proc.poll() is None, f"finished {delay:.2f} s after it began writing, before the kill"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return delay


def hidden(folder: Path) -> Callable[[], bool]:
    return lambda: folder.is_dir() and any(p.name.startswith(".") for p in folder.iterdir())


def only_hidden_left(folder: Path, outputs: list[str]) -> None:
    for name in outputs:
        assert not (folder / name).exists(), f"{name} exists after the kill"
    assert all(p.name.startswith(".") for p in folder.iterdir()), sorted(
        p.name for p in folder.iterdir())


def only_whole_outputs_left(folder: Path, outputs: list[str]) -> None:
    """After a kill: hidden temporary files, and of the outputs only whole ones — the replay renames each output
    when it is complete, so a kill just after the annotated log's rename (the process still writing the report)
    leaves that log, whole: it must read back with every frame, the JSON parse, the PNG decode."""
    import json

    from PIL import Image

    from replay.sources import open_log

    assert all(p.name.startswith(".") or p.name in outputs for p in folder.iterdir()), sorted(
        p.name for p in folder.iterdir())
    for name in outputs:
        path = folder / name
        if not path.exists():
            continue
        assert path.stat().st_size > 0, name
        if name.endswith(".mcap"):
            with open_log(path) as log:
                assert log.topic("/virdo_est/state").count == 12, name
        elif name.endswith(".json"):
            assert json.loads(path.read_text())["frames"] == 12
        elif name.endswith(".png"):
            with Image.open(path) as im:
                im.verify()


def test_killed_simulate_and_replay_leave_no_output(tmp_path: Path) -> None:
    from replay.sources import open_log

    runner = CliRunner()
    sim = ["simulate", "s.mcap", "--frames", "12", "--mesh-size", "0.008"]
    proc = start(*sim, cwd=tmp_path)
    kill_while_writing(proc, hidden(tmp_path), spread_s=0.3)
    only_hidden_left(tmp_path, ["s.mcap", "s.truth.npz"])
    res = runner.invoke(main, [*sim[:1], str(tmp_path / "s.mcap"), *sim[2:]])
    assert res.exit_code == 0, res.output
    with open_log(tmp_path / "s.mcap") as log:
        assert log.topic("/camera/depth/image_rect_raw").count == 12
    assert (tmp_path / "s.truth.npz").is_file()

    out = tmp_path / "out"
    out.mkdir()
    names = ["a.mcap", "a.rrd", "a.json", "a.png"]
    args = ["replay", str(tmp_path / "s.mcap"), "--tare", "off", "--quiet",
            *(x for n in names for x in (f"--{n.split('.')[1]}", str(out / n)))]
    for spread in (0.2, 1.5):  # early in the writing, and later
        proc = start(*args, cwd=tmp_path)
        kill_while_writing(proc, hidden(out), spread_s=spread)
        only_whole_outputs_left(out, names)
        for p in out.iterdir():  # the next replay starts from nothing (a temporary can be a folder)
            # the writer process (replay.writeout.ConcurrentWriter) deletes its partial files itself once the killed
            # pipeline's pipe closes, so one can vanish between the listing and its removal (seen once in CI on
            # 2026-12-24: an .rrd partial): gone is what this cleanup wants
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
    res = runner.invoke(main, args)
    assert res.exit_code == 0, res.output
    for n in names:
        assert (out / n).stat().st_size > 0, n
    with open_log(out / "a.mcap") as log:
        assert log.topic("/virdo_est/state").count == 12


def test_killed_dataset_make_and_train_leave_no_output(tmp_path: Path) -> None:
    """``dataset make`` builds its folder piece by piece and resumes: a killed build leaves only finished files
    (each written atomically) and hidden temporary ones, which the resumed build clears; ``train`` writes its
    model file only at the end."""
    from virdo_est.dataset import load_dataset
    from virdo_est.model.io import load_model

    runner = CliRunner()
    ds = tmp_path / "ds"
    make = ["dataset", "make", str(ds), "--objects", "spatula", "--bcs", "3", "--quick", "--workers", "1"]
    proc = start(*make, cwd=tmp_path)
    kill_while_writing(proc, lambda: ds.is_dir() and any(ds.rglob("*")), spread_s=2.0)
    res = runner.invoke(main, make)
    assert res.exit_code == 0, res.output
    data = load_dataset(ds)
    assert len(data.bcs) == 3
    for bc in data.bcs:
        assert bc.arrays()["query_sdf"].size > 0  # every BC file complete
    assert not list(ds.rglob(".*.tmp"))

    model = tmp_path / "m.safetensors"
    train = ["train", str(ds), "--out", str(model), "--quick", "--epochs", "2", "--no-progress"]
    proc = start(*train, cwd=tmp_path)
    kill_while_writing(proc, lambda: any(tmp_path.glob("m.*")), spread_s=0.5)
    assert not model.exists()
    res = runner.invoke(main, train)
    assert res.exit_code == 0, res.output
    assert load_model(model).object_names == ["spatula"]
