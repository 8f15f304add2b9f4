"""The Estimator: flagged frames never stop a run, the no-F/T policies, filter/smoother against known codes,
and the README's notebook example.

The model is small with random D/Ψ_d/force-module weights (scaled so that c matters) and an object module
whose generated weights are fixed to a nearly round level-set function (≈ |y| − 0.5), so that frames made by
:func:`virdo_est.sequences.model_sequence` from known codes are exact ground truth.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import virdo_est
from virdo_est.errors import ConfigError, VirdoError
from virdo_est.estimator import (
    EstimateStatus,
    Estimator,
    EstimatorConfig,
    EstimatorFrame,
    ForceConfig,
    ShapeConfig,
    SolverConfig,
)
from virdo_est.filter import FilterConfig, FilterStatus
from virdo_est.infer import LevenbergMarquardtSolver, LMConfig, SolveResult, SolveStatus
from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, VirdoModel, save_model
from virdo_est.sequences import model_sequence

K = 4
U = np.array([0.5, -1.0, 2.0])
H = 32


def _round_targets(hidden: int, radius: float = 0.5) -> list[torch.Tensor]:
    j = np.arange(hidden) + 0.5
    z = 1 - 2 * j / hidden
    phi = np.pi * (1 + 5**0.5) * j
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    eye = torch.eye(hidden)
    return [
        torch.as_tensor(dirs, dtype=torch.float32), torch.zeros(hidden), eye, torch.zeros(hidden), eye.clone(),
        torch.zeros(hidden), torch.full((1, hidden), 4.0 / hidden), torch.tensor([-radius]),
    ]


def make_model(seed: int = 0) -> VirdoModel:
    torch.manual_seed(seed)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    obj = ObjectInfo("ball", np.array([0.2, 0.0, 0.0]), 0.1, np.asarray(sphere.vertices, np.float32),
                     np.asarray(sphere.faces))
    cfg = ModelConfig(
        object_net=HypoNetConfig(hidden=H, hidden_layers=3), deform_net=HypoNetConfig(hidden=H, hidden_layers=3),
        object_hyper=HyperNetConfig(hidden=8), deform_hyper=HyperNetConfig(hidden=16), profile_name="test",
    )
    m = VirdoModel(cfg, [obj])
    with torch.no_grad():
        for net, target in zip(m.object_hyper.nets, _round_targets(H), strict=True):
            net[2].weight.zero_()  # θ_o = the last layer's bias: O is the round level-set function exactly
            net[2].bias.copy_(target.reshape(-1))
        for net in m.deform_hyper.nets:
            net[2].weight.mul_(30.0)
        m.set_force_statistics(np.random.default_rng(1).normal(0, 2.0, (50, 3)))
    return m.eval()


@pytest.fixture(scope="module")
def model() -> VirdoModel:
    return make_model()


def smooth_codes(T: int, rng: np.random.Generator, amp: float = 0.1) -> np.ndarray:
    t = np.arange(T) / 30.0
    ph = rng.uniform(0, 2 * np.pi, K)
    return amp * np.sin(2 * np.pi * 0.4 * t[:, None] + ph[None, :])


def test_flagged_frames_do_not_stop_the_run(model: VirdoModel, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(0)
    codes = smooth_codes(10, rng)
    seq = model_sequence(model, "ball", codes, np.tile(U, (10, 1)), n_points=200, noise_sigma=1e-3, rng=rng)
    # no scheduled cold re-solves: the forced failures below count the solver's calls (a failed warm solve is
    # still retried cold)
    est = Estimator(model, object="ball", config=EstimatorConfig(
        solver=SolverConfig(reanchor_every=None, reanchor_residual_ratio=None)))
    frames: list[EstimatorFrame | tuple] = [EstimatorFrame(f.points_m, f.force_N, f.t_ns) for f in seq]
    frames[3] = (np.zeros((0, 3)), U, seq[3].t_ns)  # empty cloud
    frames[5] = (np.full((300, 3), np.nan), U, seq[5].t_ns)  # all-NaN cloud
    real_solve = est._solver.solve
    calls = {"n": 0}

    def flaky(problem, init=None):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] in (6, 7):  # frame 7 (frames 3 and 5 have no solve): the solver fails, and its cold retry
            return SolveResult(np.full(K, np.nan), np.full((K, K), np.nan), np.nan, np.nan, 3, SolveStatus.DIVERGED,
                               message="forced")
        if calls["n"] == 8:  # frame 8: the solver raises a numerical error
            raise RuntimeError("forced numerical failure")
        return real_solve(problem, init=init)

    monkeypatch.setattr(est._solver, "solve", flaky)
    monkeypatch.setattr(est, "_warm_solver", est._solver)  # warm-started frames go through the same solver
    out = est.run(frames)
    assert len(out) == 10
    statuses = [e.status for e in out]
    assert statuses[3] is EstimateStatus.NO_POINTS
    assert statuses[5] is EstimateStatus.NO_POINTS
    assert statuses[7] is EstimateStatus.SOLVER_FAILED
    assert statuses[8] is EstimateStatus.SOLVER_FAILED
    assert "forced numerical failure" in out[8].reason
    for i in (3, 5, 7, 8):
        assert out[i].flagged
        assert out[i].reason
        assert out[i].filter_status is FilterStatus.SKIPPED
        # the flagged frame still carries the filter's prediction and a full mesh
        assert np.all(np.isfinite(out[i].latent))
        assert out[i].vertices_m.shape == model.objects[0].mesh_vertices.shape
    for i in (0, 1, 2, 4, 6, 9):
        assert statuses[i] is EstimateStatus.OK
        assert not out[i].flagged
    # the prediction on a flagged frame is the previous posterior (random walk), the uncertainty grows
    assert np.allclose(out[3].latent, out[2].latent)
    assert np.trace(out[3].latent_cov) > np.trace(out[2].latent_cov)
    # smoothing fills the flagged frames from their neighbours
    sm = est.smooth()
    assert all(s.smoothed for s in sm)
    assert "smoothed" in sm[3].reason
    assert np.linalg.norm(sm[3].latent - codes[3]) < np.linalg.norm(out[3].latent - codes[3]) + 0.02


def test_first_frames_without_estimate_and_bad_calls(model: VirdoModel) -> None:
    est = Estimator(model, object="ball")
    e = est.step(np.zeros((0, 3)), U, 0)
    assert e.status is EstimateStatus.NO_ESTIMATE
    assert e.flagged
    assert np.all(np.isnan(e.latent))
    assert np.allclose(e.deflection_m, 0)  # the nominal shape
    with pytest.raises(VirdoError, match=r"points must be \(N, 3\)"):
        est.step(np.zeros((5, 2)), U, 1)
    with pytest.raises(VirdoError, match="t_ns must be an int"):
        est.step(np.zeros((5, 3)), U, 0.5)  # type: ignore[arg-type]
    with pytest.raises(VirdoError, match="force_N must have 3"):
        est.step(np.zeros((5, 3)), np.zeros(4), 2)
    with pytest.raises(VirdoError, match="unknown object"):
        Estimator(model, object="spoon")
    with pytest.raises(VirdoError, match="expected an EstimatorFrame"):
        est.run([(np.zeros((5, 3)),)])


def test_filter_and_smoother_beat_raw_solves_on_known_codes(model: VirdoModel) -> None:
    rng = np.random.default_rng(1)
    T = 40
    codes = smooth_codes(T, rng)
    seq = model_sequence(model, "ball", codes, np.tile(U, (T, 1)), n_points=150, noise_sigma=4e-3, rng=rng)
    cfg = EstimatorConfig(
        solver=SolverConfig(lm=LMConfig(noise_sigma=4e-3, max_iterations=20)),
        filter=FilterConfig(process_noise=0.3),
    )
    est = Estimator(model, object="ball", config=cfg)
    out = est.run([(f.points_m, f.force_N, f.t_ns) for f in seq])
    assert all(e.status is EstimateStatus.OK for e in out)
    raw = np.array([e.measurement for e in out])
    filt = np.array([e.latent for e in out])
    smooth = np.array([e.latent for e in est.smooth()])
    err = {name: np.sqrt(np.mean((v - codes) ** 2)) for name, v in [("raw", raw), ("filt", filt), ("rts", smooth)]}
    assert err["filt"] < err["raw"]
    assert err["rts"] < err["filt"]
    # smoothed covariance never exceeds the filtered one; every covariance is symmetric positive definite
    for e, s in zip(out, est.smooth(), strict=True):
        for P in (e.latent_cov, s.latent_cov):
            assert np.allclose(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0
        assert np.linalg.eigvalsh(e.latent_cov - s.latent_cov).min() > -1e-12
    # shapes: deflections are deformed − nominal in metres, and the tip is the vertex farthest from the origin
    e = out[-1]
    nominal_m = model.objects[0].to_metres(model.objects[0].mesh_vertices)
    assert np.allclose(e.vertices_m - nominal_m, e.deflection_m)
    tip = int(np.argmax(np.linalg.norm(nominal_m, axis=1)))
    assert np.allclose(e.tip_deflection_m, e.deflection_m[tip])
    assert e.max_deflection_m == pytest.approx(np.linalg.norm(e.deflection_m, axis=1).max())
    # the estimated mesh is close to the model's own deformed mesh for the true code (≪ the deflection itself)
    truth = seq[-1].truth_vertices_m
    assert np.abs(e.vertices_m - truth).max() < 0.25 * np.abs(truth - nominal_m).max() + 1e-4


def test_no_force_policies_hold_or_estimate(model: VirdoModel) -> None:
    rng = np.random.default_rng(2)
    T = 8
    codes = smooth_codes(T, rng)
    seq = model_sequence(model, "ball", codes, np.tile(U, (T, 1)), n_points=200, noise_sigma=1e-3, rng=rng)
    frames = [(f.points_m, f.force_N if i < 4 else None, f.t_ns) for i, f in enumerate(seq)]
    frames[5] = (seq[5].points_m, np.array([np.nan, 0.0, 0.0]), seq[5].t_ns)  # a non-finite reading
    frames[6] = (seq[6].points_m, np.array([500.0, 0.0, 0.0]), seq[6].t_ns)  # a saturated sensor
    hold = Estimator(model, object="ball", config=EstimatorConfig(force=ForceConfig(saturation_N=100.0)))
    out = hold.run(frames)
    assert [e.force_source for e in out] == ["measured"] * 4 + ["held"] * 4
    assert all(np.allclose(e.force_N, U) for e in out)
    assert all(e.status is EstimateStatus.OK for e in out)
    assert "held" in out[5].reason
    est = Estimator(model, object="ball",
                    config=EstimatorConfig(force=ForceConfig(missing="estimate", saturation_N=100.0)))
    out2 = est.run(frames)
    assert [e.force_source for e in out2] == ["measured"] * 4 + ["estimated"] * 4
    for e in out2[4:]:
        assert e.status is EstimateStatus.OK
        assert np.all(np.isfinite(e.force_N))
        assert not np.allclose(e.force_N, U)  # really estimated, not copied
        assert np.linalg.norm(e.force_N - U) < 5.0  # and held near the last measurement by its prior
        assert e.residual < 3 * out[4].residual + 1e-3


def test_readme_example_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import virdo_est.estimator as mod
    import virdo_est.model.io as io

    if not io.default_model_path().is_file():  # before the trained default model ships: a tiny stand-in
        path = save_model(make_model(), tmp_path / "default_model.safetensors")
        monkeypatch.setattr(io, "default_model_path", lambda: path)
    doc = mod.__doc__ or ""
    block = doc.split("The notebook example (the README's; it runs as a test)::", 1)[1]
    lines = [ln[4:] for ln in block.splitlines() if ln.startswith("    ") or not ln.strip()]
    code = "\n".join(lines).strip()
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 12
    exec(compile(code, "README-example", "exec"), {})
    printed = capsys.readouterr().out
    assert re.match(r"(ok|gated|reset|shape_not_converged) tip deflection \d+\.\d mm", printed), printed
    assert virdo_est.Estimator is Estimator


def _reference_shape(model: VirdoModel, est: Estimator, c: np.ndarray) -> tuple[np.ndarray, bool]:
    """The model's own float64 inverse deformation of the estimator's mesh at c and U, to 1e-7: (vertices in
    metres, whether it converged)."""
    with torch.no_grad():
        theta_d = model.deform_params_from_contact(
            torch.as_tensor(c, dtype=torch.float32)[None], torch.as_tensor(U, dtype=torch.float32)[None], [0]
        )
        ref, report = model.deformed_positions(torch.as_tensor(est.nominal)[None], theta_d, tol=1e-7)
    return model.objects[0].to_metres(ref[0].numpy()), bool(report.converged)


def test_shape_matches_the_models_deformed_positions_from_any_start(model: VirdoModel) -> None:
    est = Estimator(model, object="ball", config=EstimatorConfig(shape=ShapeConfig(tol=1e-5)))  # tight: see below
    rng = np.random.default_rng(4)
    c = rng.normal(0, 0.1, K)
    ref_m, converged = _reference_shape(model, est, c)
    assert converged
    assert np.abs(ref_m - est.nominal_m).max() > 1e-3  # a real deformation
    cold, defl, ok = est.shape_from_latent(c, U)
    assert ok
    warm, _, ok2 = est.shape_from_latent(c, U, init=ref_m + rng.normal(0, 1e-4, ref_m.shape))
    assert ok2
    tol_m = 2 * est.config.shape.tol * model.objects[0].scale_m
    assert np.abs(cold - ref_m).max() < tol_m
    assert np.abs(warm - ref_m).max() < tol_m
    assert np.allclose(defl, cold - est.nominal_m)
    # the next frame (c moved a little): the previous frame's Jacobian is reused (chord steps), same answer
    c2 = c + rng.normal(0, 0.02, K)
    ref2_m, _ = _reference_shape(model, est, c2)
    assert np.abs(ref2_m - ref_m).max() > 10 * tol_m
    stale = est._last_jinv
    assert stale is not None
    nxt, _, ok3 = est.shape_from_latent(c2, U, init=warm)
    assert ok3
    assert np.abs(nxt - ref2_m).max() < tol_m


def test_shape_fallback_goes_on_from_the_chord_result_at_the_unconverged_vertices_only(
    model: VirdoModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each vertex's x + D(x) = p is its own problem: where the chord iterations leave some vertices above the
    tolerance (here: one iteration allowed), the damped float64 Newton runs on those vertices alone, started
    where the chord iterations left them, and the frame's shape converges. (A replayed blade had 7 frames of
    150 flagged ``shape_not_converged`` for one or two vertices of ~1000 at 1.5–2.4× the tolerance, 30–50 µm,
    when the fallback restarted every vertex from p − D(p) with its two iterations.)"""
    cfg = EstimatorConfig(shape=ShapeConfig(tol=1e-6, max_iter=1, fallback_max_iter=8))
    est = Estimator(model, object="ball", config=cfg)
    c = np.random.default_rng(6).normal(0, 0.1, K)
    calls: list[tuple[int, bool]] = []
    real = model.deformed_positions

    def spy(p: torch.Tensor, theta: object, **kw: object):  # type: ignore[no-untyped-def]
        calls.append((int(p.shape[1]), kw.get("init") is not None))
        return real(p, theta, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(model, "deformed_positions", spy)
    verts, _, ok = est.shape_from_latent(c, U)
    assert ok
    assert len(calls) == 1
    n_left, started = calls[0]
    assert 0 < n_left < len(est.nominal)  # only the vertices the chord iteration left above the tolerance
    assert started  # from where it left them
    monkeypatch.setattr(model, "deformed_positions", real)
    ref_m, converged = _reference_shape(model, est, c)
    assert converged
    # float32 vertices: a few float32 ulps of the normalised frame above the 1e-6 tolerance, in metres
    assert np.abs(verts - ref_m).max() < 1e-5 * model.objects[0].scale_m


def test_a_few_unconverged_vertices_are_filled_from_their_neighbours(
    model: VirdoModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Where both solvers leave at most ``ShapeConfig.max_filled`` of the vertices above the tolerance (here the
    fallback's first vertices pushed off their solution), those vertices take their converged neighbours' mean
    deflection and the shape stands, the count in ``last_shape_filled``; more, and the shape has not converged.
    On this smooth field (a 162-vertex sphere) a filled vertex is within 5 % of its own deflection of the exact
    one (measured: 0.2–0.6 %)."""
    cfg = EstimatorConfig(shape=ShapeConfig(tol=1e-6, max_iter=1, fallback_max_iter=8, max_filled=0.05))
    est = Estimator(model, object="ball", config=cfg)
    c = np.random.default_rng(6).normal(0, 0.1, K)
    ref_m, converged = _reference_shape(model, est, c)
    assert converged
    real = model.deformed_positions
    spoiled: list[int] = []
    m = {"n": 3}

    def spoil(p: torch.Tensor, theta: object, **kw: object):  # type: ignore[no-untyped-def]
        x, report = real(p, theta, **kw)  # type: ignore[arg-type]
        n = min(m["n"], int(p.shape[1]))
        rows = np.asarray(p[0, :n].numpy(), np.float64)
        spoiled[:] = [int(np.argmin(np.linalg.norm(est.nominal - r, axis=1))) for r in rows]
        x = x.clone()
        x[0, :n] += 0.1
        return x, dataclasses.replace(report, converged=False)

    monkeypatch.setattr(model, "deformed_positions", spoil)
    verts, defl, ok = est.shape_from_latent(c, U)
    assert ok
    assert est.last_shape_filled == 3 == len(set(spoiled))
    true_defl = ref_m - est.nominal_m
    err = np.linalg.norm(defl[spoiled] - true_defl[spoiled], axis=1)
    assert (err < 0.05 * np.linalg.norm(true_defl[spoiled], axis=1)).all(), err
    others = np.setdiff1d(np.arange(len(verts)), spoiled)
    assert np.abs(verts[others] - ref_m[others]).max() < 1e-5 * model.objects[0].scale_m  # untouched
    m["n"] = 9  # above 5 % of 162 vertices: not filled
    _, _, ok = est.shape_from_latent(c, U)
    assert not ok
    assert est.last_shape_filled == 0
    with pytest.raises(ConfigError, match="max_filled"):
        ShapeConfig(max_filled=0.5)


def test_free_space_samples_lie_on_the_camera_rays(model: VirdoModel) -> None:
    import json

    from virdo_est.estimator import FreeSpaceConfig

    rng = np.random.default_rng(5)
    seq = model_sequence(model, "ball", smooth_codes(2, rng), np.tile(U, (2, 1)), n_points=200, rng=rng)
    fs = FreeSpaceConfig(enabled=True, samples_per_point=2, min_offset=0.05, max_offset=0.2)
    cfg = EstimatorConfig(solver=SolverConfig(free_space=fs))
    est = Estimator(model, object="ball", config=cfg)
    cam = seq[0].camera_origin_m
    x = est._prepare_points(seq[0].points_m, 0)
    free = est._free_points(x, cam, 0)
    assert free is not None
    assert free.shape == (2 * len(x), 3)
    cam_n = model.objects[0].to_normalised(cam)
    src = np.repeat(x, 2, axis=0)
    to_cam = cam_n - src
    along = np.sum((free - src) * to_cam, axis=1) / np.linalg.norm(to_cam, axis=1)
    off = np.linalg.norm(free - src, axis=1)
    assert np.allclose(along, off, atol=1e-5)  # on the ray towards the camera
    assert off.min() >= 0.05 - 1e-6
    assert off.max() <= 0.2 + 1e-6
    e = est.step(seq[0].points_m, seq[0].force_N, seq[0].t_ns, camera_origin_m=cam)
    assert e.status is EstimateStatus.OK
    with pytest.raises(VirdoError, match="camera_origin_m"):
        est.step(seq[1].points_m, seq[1].force_N, seq[1].t_ns, camera_origin_m=[0.0, np.nan, 0.0])
    json.dumps(cfg.to_dict())  # the resolved config is JSON-ready (saved next to outputs)


def test_marching_cubes_mesh_on_request_lies_on_the_deformed_zero_level(model: VirdoModel) -> None:
    rng = np.random.default_rng(7)
    seq = model_sequence(model, "ball", smooth_codes(1, rng), U[None], n_points=200, rng=rng)
    est = Estimator(model, object="ball")
    e = est.step(seq[0].points_m, seq[0].force_N, seq[0].t_ns)
    V, F = est.marching_cubes_mesh(e, resolution=40)
    assert len(V) > 100
    assert F.dtype == np.int32
    assert F.max() < len(V)
    info = model.objects[0]
    with torch.no_grad():
        theta_d = model.deform_params_from_contact(
            torch.as_tensor(e.latent, dtype=torch.float32)[None], torch.as_tensor(e.force_N, dtype=torch.float32)[None],
            [0],
        )
        s = model.sdf_deformed(torch.as_tensor(info.to_normalised(V))[None], est.theta_o, theta_d)[0].numpy()
    assert np.abs(s).max() < 2.0 / 39  # within a grid cell of the zero level set
    # and it agrees with the fixed-topology mesh of the same estimate (both are the deformed shape)
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(e.vertices_m.astype(np.float32)), o3d.core.Tensor(e.faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(V.astype(np.float32))).numpy()
    assert np.median(d) < 0.03 * info.scale_m  # the icosphere's facets are ~1.5 % off a round surface
    with pytest.raises(VirdoError, match="no latent"):
        est.marching_cubes_mesh(Estimator(model, object="ball").step(np.zeros((0, 3)), U, 0))


def test_a_failed_warm_solve_is_retried_cold_and_the_schedule_solves_cold(
    model: VirdoModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(3)
    codes = smooth_codes(12, rng)
    seq = model_sequence(model, "ball", codes, np.tile(U, (12, 1)), n_points=200, noise_sigma=1e-3, rng=rng)
    est = Estimator(model, object="ball", config=EstimatorConfig(
        solver=SolverConfig(warm_start="previous", reanchor_every=4, reanchor_residual_ratio=None),
        filter=FilterConfig(enabled=False)))
    est._warm_solver = LevenbergMarquardtSolver(est.config.solver.lm)  # a separate object to patch
    real_warm, real_cold = est._warm_solver.solve, est._solver.solve
    calls = {"warm": 0, "cold": 0}

    def warm(problem, init=None):  # type: ignore[no-untyped-def]
        calls["warm"] += 1
        if calls["warm"] == 2:  # frame 2: the warm solve diverges
            return SolveResult(np.full(K, np.nan), np.full((K, K), np.nan), np.nan, np.nan, 3, SolveStatus.DIVERGED)
        return real_warm(problem, init=init)

    def cold(problem, init=None):  # type: ignore[no-untyped-def]
        calls["cold"] += 1
        return real_cold(problem, init=init)

    monkeypatch.setattr(est._warm_solver, "solve", warm)
    monkeypatch.setattr(est._solver, "solve", cold)
    out = est.run([(f.points_m, f.force_N, f.t_ns) for f in seq])
    assert out[2].status is EstimateStatus.OK  # rescued by the cold solve
    assert out[2].iterations > 3
    # frame 0 cold; frame 2 (failure); then every 4th warm frame after the last cold one: 6, 10
    assert calls["cold"] == 4
    assert calls["warm"] == 11
    truth = np.stack([f.truth_latent for f in seq])
    got = np.stack([e.latent for e in out])
    assert np.all(np.isfinite(got))
    assert np.abs(got - truth).max() < 0.2


def test_a_cold_solve_starts_at_the_training_code_that_fits_best(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the object's training codes in the model file, a cold solve starts at whichever of them (or the
    prior mean) gives the frame's points the lowest robust cost: here the training code nearest the frame's
    true code, far from the prior mean; with ``cold_starts="prior_mean"`` or without recorded codes it starts
    at the prior mean."""
    import dataclasses

    m = make_model()
    true_c = np.array([0.6, -0.5, 0.4, 0.7])
    samples = np.stack([true_c + 0.02, -true_c, np.zeros(K), np.array([-0.6, 0.6, 0.6, -0.6])])
    rng = np.random.default_rng(4)
    seq = model_sequence(m, "ball", true_c[None], U[None], n_points=300, noise_sigma=1e-3, rng=rng)
    frame = seq[0]
    assert np.allclose(frame.truth_latent, true_c)
    starts: list[np.ndarray] = []

    def run(model: VirdoModel, cold_starts: str) -> None:
        est = Estimator(model, object="ball", config=EstimatorConfig(
            solver=SolverConfig(cold_starts=cold_starts), filter=FilterConfig(enabled=False)))  # type: ignore[arg-type]
        real = est._solver.solve

        def spy(problem, init=None):  # type: ignore[no-untyped-def]
            starts.append(np.asarray(init, np.float64).copy())
            return real(problem, init=init)

        monkeypatch.setattr(est._solver, "solve", spy)
        out = est.step(frame.points_m, frame.force_N, frame.t_ns)
        assert out.status is EstimateStatus.OK

    m.objects[0] = dataclasses.replace(m.objects[0], code_samples=samples)
    run(m, "training_codes")
    assert np.allclose(starts[-1], samples[0])
    run(m, "prior_mean")
    assert np.allclose(starts[-1], 0.0)  # this model file has no code statistics: the broad N(0, 2²) prior
    m.objects[0] = dataclasses.replace(m.objects[0], code_samples=None)
    run(m, "training_codes")
    assert np.allclose(starts[-1], 0.0)
    with pytest.raises(VirdoError, match="cold_starts"):
        SolverConfig(cold_starts="random")  # type: ignore[arg-type]


def test_a_force_along_an_untrained_direction_is_dropped() -> None:
    """Training reactions all in the x–z plane (a user's blade pushed up and along it): the y part of a measured
    force (F/T noise) is dropped before the solve, from the model file's second moment of the reactions or,
    without it, from a nil training range along y; loads trained in every direction are used as measured."""
    import dataclasses

    m = make_model()
    rng = np.random.default_rng(5)
    plane = np.stack([rng.uniform(-0.5, 0.5, 40), np.zeros(40), rng.uniform(0.2, 1.0, 40)], axis=1)
    m.record_force_range({0: plane})
    assert np.allclose(m.objects[0].reaction_moment_N2, plane.T @ plane / 40)
    u = np.array([0.3, 0.04, 0.8])
    frame = model_sequence(m, "ball", np.zeros((1, K)), u[None], n_points=200, noise_sigma=1e-3, rng=rng)[0]
    used = Estimator(m, object="ball").step(frame.points_m, u, frame.t_ns).force_N
    np.testing.assert_allclose(used, [0.3, 0.0, 0.8], atol=1e-12)
    legacy = dataclasses.replace(m.objects[0], reaction_moment_N2=None)  # a file from before: the per-axis range
    m.objects[0] = legacy
    np.testing.assert_allclose(Estimator(m, object="ball").step(frame.points_m, u, frame.t_ns).force_N,
                               [0.3, 0.0, 0.8], atol=1e-12)
    off = EstimatorConfig(force=ForceConfig(untrained_direction_rel=None))
    np.testing.assert_allclose(Estimator(m, object="ball", config=off).step(frame.points_m, u, frame.t_ns).force_N, u)
    m.record_force_range({0: rng.normal(0, 1.0, (40, 3))})  # every direction trained: as measured
    np.testing.assert_allclose(Estimator(m, object="ball").step(frame.points_m, u, frame.t_ns).force_N, u)
    with pytest.raises(VirdoError, match="untrained_direction_rel"):
        ForceConfig(untrained_direction_rel=1.5)


def test_the_reduced_mesh_bends_like_the_full_one() -> None:
    """The per-frame mesh (quadric decimation, long edges split again) of the shipped model's flattest tool, bent
    hard: within the sampling noise of the model's full mesh bent the same way, watertight, and smaller. (Quadric
    decimation alone fails this: a flat blade then bends across long triangles.)"""
    from virdo_est.metrics import chamfer_distance
    from virdo_est.model import load_model

    shipped = load_model()
    full = Estimator(shipped, object="ruler", config=EstimatorConfig(shape=ShapeConfig(max_vertices=None)))
    small = Estimator(shipped, object="ruler")
    assert len(small.nominal) < 0.9 * len(full.nominal)
    assert trimesh.Trimesh(small.nominal, small.faces, process=False).is_watertight
    rng = np.random.default_rng(0)

    def samples(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        return np.asarray(trimesh.Trimesh(vertices, faces, process=False).sample(20000, seed=rng), dtype=np.float64)

    c = small._prior_c.mean + 0.1
    u = np.array([0.0, -8.0, 3.0])
    v_full, d_full, ok1 = full.shape_from_latent(c, u)
    v_small, _, ok2 = small.shape_from_latent(c, u)
    assert ok1
    assert ok2
    assert np.linalg.norm(d_full, axis=1).max() > 0.01  # bent by more than a centimetre
    a, b = samples(v_full, full.faces), samples(v_small, small.faces)
    floor = chamfer_distance(a, samples(v_full, full.faces))
    assert chamfer_distance(a, b) < 1.5 * floor


def test_a_history_without_shapes_gives_the_same_estimates_and_smoothing(model: VirdoModel) -> None:
    """``keep_shapes=False`` (the replay's bounded memory): ``step`` returns the same estimates, the history holds
    them without vertex arrays, and the smoother gives the same codes and (within the shape solver's tolerance) the
    same shapes — also for the leading frame that has no filter state and keeps its forward estimate."""
    rng = np.random.default_rng(3)
    T = 12
    codes = smooth_codes(T, rng)
    seq = model_sequence(model, "ball", codes, np.tile(U, (T, 1)), n_points=150, noise_sigma=2e-3, rng=rng)
    frames = [(np.zeros((0, 3)), U, seq[0].t_ns)] + [(f.points_m, f.force_N, f.t_ns) for f in seq[1:]]
    full = Estimator(model, object="ball")
    light = Estimator(model, object="ball", config=EstimatorConfig(keep_shapes=False))
    out_full, out_light = full.run(frames), light.run(frames)
    V = model.objects[0].mesh_vertices.shape[0]
    for a, b in zip(out_full, out_light, strict=True):
        assert b.vertices_m.shape == (V, 3)
        assert np.array_equal(a.vertices_m, b.vertices_m)
        assert np.array_equal(a.latent, b.latent, equal_nan=True)
    assert all(e.vertices_m.shape == (0, 3) and e.deflection_m.shape == (0, 3) for e in light.estimates)
    assert [e.tip_deflection_m.tolist() for e in light.estimates] == [e.tip_deflection_m.tolist() for e in out_full]
    sm_full, sm_light = full.smooth(), light.smooth()
    assert not sm_full[0].smoothed  # no filter state on the empty first frame: its forward estimate
    assert not sm_light[0].smoothed
    scale = float(model.objects[0].scale_m)
    for a, b in zip(sm_full, sm_light, strict=True):
        assert np.array_equal(a.latent, b.latent, equal_nan=True)
        assert b.vertices_m.shape == (V, 3)
        assert np.abs(a.vertices_m - b.vertices_m).max() < 2e-3 * scale
    assert np.abs(sm_full[-1].deflection_m).max() > 10 * 2e-3 * scale  # the shapes compared do bend


def test_the_noise_scale_follows_the_residuals_of_the_stream(model: VirdoModel) -> None:
    """``SolverConfig.noise_adapt``: σ becomes 2 × the residual scale the solves fit (points drawn with SDF noise
    1e-3: σ̂ ≈ 1e-3, so σ ≈ 2e-3; ±30 % for the median of 15 robust scale fits of 150 points), never above the
    configured σ (noise 1e-2 keeps the configured 5e-3) nor below its floor (exact points: 2 % of it); reset
    restores the configured one. Against the known codes, the adapted σ, whose weight on the points is (5/2)²
    the fixed one's against the same prior, recovers them better than the fixed σ."""
    rng = np.random.default_rng(4)
    T = 30
    codes = smooth_codes(T, rng, amp=0.15)
    prior = SolverConfig(prior_mean=0.0, prior_std=0.1, reanchor_every=None)

    def run(noise: float, adapt: float | None) -> tuple[Estimator, float]:
        seq = model_sequence(model, "ball", codes, np.tile(U, (T, 1)), n_points=150, noise_sigma=noise,
                             rng=np.random.default_rng(5))
        cfg = EstimatorConfig(solver=dataclasses.replace(prior, noise_adapt=adapt), filter=FilterConfig(enabled=False))
        est = Estimator(model, object="ball", config=cfg)
        out = est.run([(f.points_m, f.force_N, f.t_ns) for f in seq])
        assert all(e.status is EstimateStatus.OK for e in out)
        return est, float(np.sqrt(np.mean((np.array([e.latent for e in out]) - codes) ** 2)))

    configured = LMConfig().noise_sigma
    adapted, err_adapted = run(1e-3, 2.0)
    assert 1.4e-3 < adapted.noise_sigma < 2.6e-3, adapted.noise_sigma
    fixed, err_fixed = run(1e-3, None)
    assert fixed.noise_sigma == configured
    assert err_adapted < 0.8 * err_fixed, (err_adapted, err_fixed)
    noisy, _ = run(1e-2, 2.0)
    assert noisy.noise_sigma == configured
    exact, _ = run(0.0, 2.0)
    assert exact.noise_sigma == pytest.approx(SolverConfig().noise_floor_rel * configured)
    exact.reset()
    assert exact.noise_sigma == configured
    with pytest.raises(ConfigError, match="noise_adapt"):
        SolverConfig(noise_adapt=0.0)
