"""The estimate records import no torch: a consumer of estimates (the writer process, the sinks) can name them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("module", ["virdo_est.records", "replay.sinks", "replay.writeout", "replay.results"])
def test_estimate_consumers_import_no_torch(module: str) -> None:
    """In a fresh interpreter: importing the module, and unpickling a FrameOutput built from an estimate, loads
    neither torch nor the estimator."""
    code = (
        f"import pickle, sys, numpy as np; import {module}\n"
        "from virdo_est.records import EstimateStatus, ShapeEstimate, SolveStatus, FilterStatus\n"
        "from replay.sinks import FrameOutput\n"
        "est = ShapeEstimate(t_ns=1, status=EstimateStatus.GATED, flagged=True, reason='r', latent=np.zeros(2),\n"
        "    latent_cov=np.eye(2), force_N=np.zeros(3), vertices_m=np.zeros((3, 3)), faces=np.array([[0, 1, 2]]),\n"
        "    deflection_m=np.zeros((3, 3)), tip_deflection_m=np.zeros(3), max_deflection_m=0.0, residual=0.5,\n"
        "    iterations=2, solve_status=SolveStatus.CONVERGED, filter_status=FilterStatus.GATED)\n"
        "out = FrameOutput(estimate=est, index=0, log_time_ns=1, stamp_ns=1, frame_id='t')\n"
        "out = pickle.loads(pickle.dumps(out))\n"
        "assert out.status == 'gated' and out.flagged and out.vertices_m.dtype == np.float32, out\n"
        "print(sorted(m for m in ('torch', 'virdo_est.estimator', 'virdo_est.infer') if m in sys.modules))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_the_estimator_re_exports_the_records() -> None:
    """``virdo_est.estimator``, ``infer`` and ``filter`` give the same classes as before the move."""
    from virdo_est import estimator, filter, infer, records

    assert estimator.ShapeEstimate is records.ShapeEstimate
    assert estimator.EstimateStatus is records.EstimateStatus
    assert infer.SolveStatus is records.SolveStatus
    assert filter.FilterStatus is records.FilterStatus
