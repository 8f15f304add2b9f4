"""``virdo_est.load_model()`` works from an installed package, not only from the source tree: the default model
travels as package data."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def test_load_model_from_an_installed_package(tmp_path: Path) -> None:
    target = tmp_path / "site"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-compile",
         "--target", str(target), str(REPO_ROOT)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    assert (target / "virdo_est" / "assets" / "default_model.safetensors").is_file()
    assert not list((target / "virdo_est" / "assets").glob("*.ckpt.safetensors")), "a checkpoint was packaged"
    # -S: no site processing, so the editable install's import hook (which maps virdo_est to the source tree) is
    # not loaded; the installed copy comes first, the environment's packages (torch, numpy ...) after it
    purelib = sysconfig.get_paths()["purelib"]
    code = (
        "import sys\n"
        "sys.path[:0] = [sys.argv[1], sys.argv[2]]\n"
        "import virdo_est\n"
        "assert virdo_est.__file__.startswith(sys.argv[1]), virdo_est.__file__\n"
        "m = virdo_est.load_model()\n"
        "print(len(m.objects), ' '.join(o.name for o in m.objects))\n"
    )
    run = subprocess.run(
        [sys.executable, "-S", "-c", code, str(target), purelib], cwd=tmp_path, capture_output=True, text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    n, *names = run.stdout.split()
    assert int(n) == len(names) >= 1
