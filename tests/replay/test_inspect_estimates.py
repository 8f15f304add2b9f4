"""``virdo-est inspect`` of an annotated log decodes the toolkit's own topics (``/virdo_est/mesh``
foxglove_msgs/SceneUpdate, ``/virdo_est/state`` virdo_est_msgs/LatentState) and sums them up."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from replay.cli import main
from replay.sinks import FrameOutput, McapAnnotator
from replay.sources.summary import inspect_log
from tests.replay.conftest import K, shape_estimate, write_session


def outputs(s, n_vertices: int = 12) -> list[FrameOutput]:
    rng = np.random.default_rng(0)
    nominal = rng.uniform(-0.05, 0.05, size=(n_vertices, 3)).astype(np.float32)
    faces = rng.integers(0, n_vertices, size=(20, 3)).astype(np.int32)
    outs = []
    for i, (t_log, t_stamp) in enumerate(zip(s.depth_log_ns, s.depth_stamp_ns, strict=True)):
        defl = np.zeros((n_vertices, 3), np.float32)
        defl[0, 2] = 0.001 * (i + 1)  # the tip: 1, 2, ... mm
        outs.append(FrameOutput(
            estimate=shape_estimate(nominal + defl, faces, defl, rng.normal(size=3), np.eye(3), flagged=i == 2,
                                    residual=1e-3, iterations=4, tip_deflection_m=defl[0].astype(np.float64)),
            index=i, log_time_ns=t_log, stamp_ns=t_stamp, frame_id="tool", wrench_force_N=np.ones(3),
            wrench_torque_Nm=np.zeros(3), wrench_frame_id="tool", cloud_m=nominal[:5],
            depth_m=np.full((6, 8), 0.5, np.float32), K=K,
            camera_frame_id="camera_depth_optical_frame", T_world_object=np.eye(4), T_world_camera=np.eye(4)))
    return outs


@pytest.mark.parametrize(("kind", "suffix"), [("mcap_ros2", ".mcap"), ("ros1", ".bag"), ("ros1", ".mcap")])
def test_inspect_decodes_the_estimate_topics(tmp_path: Path, kind: str, suffix: str) -> None:
    s = write_session(kind, tmp_path / f"in_{kind}{'.mcap' if kind == 'mcap_ros2' else '.bag'}", n_frames=4)
    out = tmp_path / f"annotated{suffix}"
    with McapAnnotator(s.path, out) as ann:
        for o in outputs(s):
            ann.write(o)
    report = inspect_log(out)
    by = {t.name: t for t in report.topics}
    state, mesh = by["/virdo_est/state"], by["/virdo_est/mesh"]
    assert state.decodable
    assert mesh.decodable
    assert state.summary == "4 estimates (1 flagged), latent dim 3, largest tip deflection 4.00 mm; ok 4"
    assert mesh.summary == "4 scene updates (entities: virdo_est/mesh); last mesh 12 vertices, 20 triangles"
    assert by["/virdo_est/state"].role is None  # decoded for the report, never used as input

    res = CliRunner().invoke(main, ["inspect", str(out)])
    assert res.exit_code == 0, res.output
    lines = {ln.split()[0]: ln for ln in res.output.splitlines() if ln.strip().startswith("/virdo_est/")}
    assert "(not decoded)" not in lines["/virdo_est/state"]
    assert "(not decoded)" not in lines["/virdo_est/mesh"]
    assert f"  /virdo_est/state: {state.summary}" in res.output
    js = json.loads(CliRunner().invoke(main, ["inspect", str(out), "--json"]).output)
    assert {t["name"]: t["summary"] for t in js["topics"]}["/virdo_est/mesh"] == mesh.summary
