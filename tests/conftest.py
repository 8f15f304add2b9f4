"""Shared test settings.

External log fixtures (real files written by ROS tooling) are found through one setting: the environment
variable ``VIRDO_EST_FIXTURES``, default ``../shared/fixtures`` relative to the repository root. Tests that
need them skip with the reason when the folder is absent. ``tests/usertools.py`` (users' tools built from
primitives) is importable by every test as ``usertools``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the test helpers (usertools) import by name


def fixtures_dir() -> Path:
    return Path(os.environ.get("VIRDO_EST_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures")).resolve()


@pytest.fixture(scope="session")
def shared_fixtures() -> Path:
    path = fixtures_dir()
    if not path.is_dir():
        pytest.skip(f"external log fixtures not found at {path} (set VIRDO_EST_FIXTURES)")
    return path


@pytest.fixture(autouse=True, scope="session")
def _few_threads() -> None:
    # The CI machine has 2 cores and pytest-xdist runs 2 workers: one torch thread each.
    import torch

    torch.set_num_threads(1)
