"""The Estimator's guards (issue 14), each failure class on its own: outliers in the cloud, a force far outside
the training reactions, zero force on a model trained only on loaded scenes, a cloud of another object, and
the per-frame work of a sequence with bad frames (counted in iterations, not timed).

The model is the one shipped in the package (its training-code statistics are in the file); the spatula's
training reactions are set here to a loaded range along −z (narrower than those the file records). Frames come
from :func:`virdo_est.sequences.model_sequence`: points on the model's own deformed shape for known codes, so the
clean estimate is the reference the guarded ones are compared with.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import virdo_est
from virdo_est.estimator import (
    EstimateStatus,
    Estimator,
    EstimatorConfig,
    GuardConfig,
    ShapeConfig,
    SolverConfig,
)
from virdo_est.filter import FilterConfig, FilterStatus
from virdo_est.infer import LMConfig, SolveResult, SolveStatus
from virdo_est.model import HyperNetConfig, HypoNetConfig, ModelConfig, ObjectInfo, VirdoModel
from virdo_est.sequences import SequenceFrame, model_sequence

OBJECT = "spatula"
LO = np.array([-0.5, -0.5, -6.0])  # training reactions (N): loaded, along −z; zero is outside
HI = np.array([0.5, 0.5, -2.0])
UMAX = 6.05
PAPER = EstimatorConfig(guard=GuardConfig(force_range_factor=1.0))  # the factor a paper-head model gets


@pytest.fixture(scope="module")
def model() -> VirdoModel:
    m = virdo_est.load_model()
    i = m.object_index(OBJECT)
    m.objects[i] = replace(m.objects[i], reaction_lo_N=LO, reaction_hi_N=HI, reaction_max_N=UMAX)
    return m


@pytest.fixture(scope="module")
def frames(model: VirdoModel) -> list[SequenceFrame]:
    """16 frames of a slowly changing code near the training mean, loaded in range (−3 → −5 N along z)."""
    info = model.objects[model.object_index(OBJECT)]
    assert info.code_mean is not None
    assert info.code_std is not None
    T = 16
    rng = np.random.default_rng(0)
    ph = rng.uniform(0, 2 * np.pi, 4)
    t = np.arange(T) / 30.0
    codes = np.maximum(info.code_mean + 0.5 * info.code_std * np.sin(2 * np.pi * 0.5 * t[:, None] + ph), 0.0)
    forces = np.c_[np.full(T, 0.1), np.full(T, -0.1), np.linspace(-3.0, -5.0, T)]
    return model_sequence(model, OBJECT, codes, forces, n_points=400, noise_sigma=1e-3, view_dir=(0.3, -0.8, 0.5),
                          rng=rng)


def _outliers(info: virdo_est.model.ObjectInfo, pts: np.ndarray, fraction: float,
              rng: np.random.Generator) -> np.ndarray:
    """``pts`` with points added so that ``fraction`` of the result are outliers: half on a table plane 1 cm
    below the tool, half clutter anywhere in the model's box."""
    n = round(fraction / (1 - fraction) * len(pts))
    lo, hi = info.to_metres(np.full(3, -1.2)), info.to_metres(np.full(3, 1.2))
    m = n // 2
    table = np.c_[rng.uniform(lo[0], hi[0], m), rng.uniform(lo[1], hi[1], m), np.full(m, pts[:, 2].min() - 0.01)]
    return np.r_[pts, table, rng.uniform(lo, hi, (n - m, 3))].astype(np.float32)


def _rms_mm(a: np.ndarray, b: np.ndarray) -> float:
    return 1e3 * float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_a_cloud_with_30_percent_outliers_stays_near_the_clean_estimate(
    model: VirdoModel, frames: list[SequenceFrame]
) -> None:
    info = model.objects[model.object_index(OBJECT)]
    rng = np.random.default_rng(1)
    dirty = [_outliers(info, f.points_m, 0.3, rng) for f in frames]
    clean = Estimator(model, object=OBJECT).run([(f.points_m, f.force_N, f.t_ns) for f in frames])
    assert all(e.status is EstimateStatus.OK for e in clean)
    defl = max(1e3 * float(np.linalg.norm(e.deflection_m, axis=1).max()) for e in clean)
    assert defl > 3.0  # mm: the frames bend
    errs = {}
    for loss in ("cauchy", "huber", "none"):
        cfg = EstimatorConfig() if loss == "cauchy" else EstimatorConfig(solver=SolverConfig(lm=LMConfig(robust=loss)))
        out = Estimator(model, object=OBJECT, config=cfg).run(
            [(p, f.force_N, f.t_ns) for p, f in zip(dirty, frames, strict=True)])
        errs[loss] = [_rms_mm(r.vertices_m, c.vertices_m) for r, c in zip(out, clean, strict=True)]
        if loss == "cauchy":  # the default: the outliers are seen as such and no frame is flagged
            assert all(e.status is EstimateStatus.OK for e in out), [e.reason for e in out if e.flagged]
            assert all(0.5 < e.inlier_fraction < 0.8 for e in out)  # ~70 % of the points are the spatula's
    # bound: the default (Cauchy) estimate within 0.1 mm RMS of the clean one on average and 0.5 mm on every
    # frame (measured with the shipped model: 0.006 / 0.017 mm, with deflections up to 14 mm; the frames' noise
    # is 1e-3 normalised = 0.13 mm); Huber and least squares are dragged farther (measured 0.23 and 1.7 mm on
    # average)
    assert np.mean(errs["cauchy"]) < 0.1, errs["cauchy"]
    assert max(errs["cauchy"]) < 0.5, errs["cauchy"]
    assert np.mean(errs["huber"]) > 3 * np.mean(errs["cauchy"])
    assert np.mean(errs["none"]) > 3 * np.mean(errs["cauchy"])


def test_a_force_five_times_outside_the_training_range_is_flagged_not_fused(
    model: VirdoModel, frames: list[SequenceFrame]
) -> None:
    est = Estimator(model, object=OBJECT)
    assert est.force_range_factor == 3.0  # the shipped model's head is linear in u: 3× the range by default
    bad = 8
    out = []
    for i, f in enumerate(frames[:12]):
        u = f.force_N * 5 * UMAX / np.linalg.norm(f.force_N) if i == bad else f.force_N
        out.append(est.step(f.points_m, u, f.t_ns))
    e = out[bad]
    assert e.status is EstimateStatus.FORCE_OUT_OF_RANGE
    assert e.flagged
    assert "above the training reactions' largest" in e.reason
    assert e.filter_status is FilterStatus.SKIPPED
    assert e.measurement is None
    assert e.iterations == 0
    # the shape is the prediction (the previous posterior, random walk) under the last in-range force
    assert e.force_source == "held"
    assert np.allclose(e.force_N, frames[bad - 1].force_N)
    assert np.allclose(e.latent, out[bad - 1].latent)
    assert _rms_mm(e.vertices_m, out[bad - 1].vertices_m) < 0.05  # within the inverse deformation's tolerance
    assert all(x.status is EstimateStatus.OK for i, x in enumerate(out) if i != bad)
    # with a paper-head model's factor (1: D does not extrapolate in u), a per-axis excursion (in magnitude within
    # range) is flagged too, naming the axis, and twice the range is out; the default factor 3 accepts the latter
    strict = Estimator(model, object=OBJECT, config=PAPER)
    e2 = strict.step(frames[12].points_m, np.array([3.0, 0.0, -3.0]), frames[12].t_ns)
    assert e2.status is EstimateStatus.FORCE_OUT_OF_RANGE
    assert "u_x" in e2.reason
    f = frames[13]
    twice = f.force_N * 2 * UMAX / np.linalg.norm(f.force_N)
    assert strict.force_range_issue(twice) != ""
    assert est.force_range_issue(twice) == ""
    for head, factor in (("paper", 1.0), ("linear", 3.0)):  # a small model of each head, same training range
        cfg = ModelConfig(object_net=HypoNetConfig(hidden=16), deform_net=HypoNetConfig(hidden=16),
                          object_hyper=HyperNetConfig(hidden=8), deform_hyper=HyperNetConfig(hidden=8),
                          deform_head=head, profile_name="test")
        bar = ObjectInfo("bar", np.zeros(3), 0.1, np.random.default_rng(0).uniform(-1, 1, (30, 3)),
                         np.array([[0, 1, 2]]), reaction_lo_N=LO, reaction_hi_N=HI, reaction_max_N=UMAX)
        small = Estimator(VirdoModel(cfg, [bar]).eval(), object="bar", config=EstimatorConfig(
            shape=ShapeConfig(max_vertices=None)))
        assert small.force_range_factor == factor
        assert (small.force_range_issue(twice) == "") == (head == "linear")
        assert small.force_range_issue(5 * twice) != ""


def test_zero_force_on_a_model_trained_only_loaded_is_flagged(
    model: VirdoModel, frames: list[SequenceFrame]
) -> None:
    """With a paper-head model's factor (1): zero force is outside a loaded-only range. (A linear head's D is
    zero at zero load: its default factor 3 lets zero through.)"""
    est = Estimator(model, object=OBJECT, config=PAPER)
    zero = np.zeros(3)
    first = [est.step(f.points_m, zero, f.t_ns) for f in frames[:3]]  # at rest: before any in-range force
    for e in first:
        assert e.status is EstimateStatus.FORCE_OUT_OF_RANGE
        assert e.flagged
        assert "u_z" in e.reason
        assert "nominal shape" in e.reason
        assert np.all(e.deflection_m == 0)  # the nominal shape, not a 38 mm "bend"
    loaded = [est.step(f.points_m, f.force_N, f.t_ns) for f in frames[3:8]]
    assert all(e.status is EstimateStatus.OK for e in loaded)
    again = est.step(frames[8].points_m, zero, frames[8].t_ns)  # released: the last in-range estimate's shape
    assert again.status is EstimateStatus.FORCE_OUT_OF_RANGE
    assert again.force_source == "held"
    assert _rms_mm(again.vertices_m, loaded[-1].vertices_m) < 0.05
    # a model file without training reactions has no such check (None fields: no check)
    plain = virdo_est.load_model()
    j = plain.object_index(OBJECT)
    plain.objects[j] = replace(plain.objects[j], reaction_lo_N=None, reaction_hi_N=None, reaction_max_N=None)
    e = Estimator(plain, object=OBJECT, config=PAPER).step(frames[0].points_m, zero, frames[0].t_ns)
    assert e.status is not EstimateStatus.FORCE_OUT_OF_RANGE
    # nor with the check turned off
    off = Estimator(model, object=OBJECT, config=EstimatorConfig(guard=GuardConfig(force_check=False,
                                                                                   force_range_factor=1.0)))
    assert off.step(frames[0].points_m, zero, frames[0].t_ns).status is not EstimateStatus.FORCE_OUT_OF_RANGE


def test_a_cloud_of_another_object_is_flagged_and_its_code_stays_bounded(
    model: VirdoModel, frames: list[SequenceFrame]
) -> None:
    """A round cylinder lying across the spatula's blade: its points are not the spatula; the frames are
    flagged (poor fit) and the solves' codes stay inside the trust region (never 100 σ away)."""
    rng = np.random.default_rng(3)
    info = model.objects[model.object_index(OBJECT)]
    ang = rng.uniform(0, np.pi, 400)  # the upper half of a cylinder of radius 2 cm along y, over the blade
    other = np.c_[0.2 + 0.02 * np.cos(ang), rng.uniform(-0.05, 0.05, 400), 0.02 * np.sin(ang)]
    est = Estimator(model, object=OBJECT)
    good = [est.step(f.points_m, f.force_N, f.t_ns) for f in frames[:4]]
    assert all(e.status is EstimateStatus.OK for e in good)
    out = [est.step(other + rng.normal(0, 2e-4, other.shape), f.force_N, f.t_ns) for f in frames[4:10]]
    g = est.config.guard
    assert g.trust_radius is not None
    for e in out:
        assert e.flagged
        assert e.status in (EstimateStatus.POOR_FIT, EstimateStatus.OUT_OF_ENVELOPE), e.reason
        assert e.filter_status is FilterStatus.SKIPPED  # not fused
        assert e.measurement is not None
        # the solve's code: inside the trust region (in prior stds, which are the training stds here) and far
        # from 100 σ
        assert e.envelope_distance <= g.trust_radius * 1.05
    # the shape is the prediction: the last good frame's code
    assert np.allclose(out[-1].latent, good[-1].latent)
    # without the trust region and checks the same clouds are fused (nothing stops them)
    off = Estimator(model, object=OBJECT, config=EstimatorConfig(guard=GuardConfig(
        trust_radius=None, envelope_sigma=None, min_inlier_fraction=None)))
    for f in frames[:4]:
        off.step(f.points_m, f.force_N, f.t_ns)
    fused = [off.step(other, f.force_N, f.t_ns) for f in frames[4:10]]
    assert all(not e.flagged for e in fused)
    assert info.scale_m > 0


def test_no_frame_works_more_than_ten_times_the_median(
    model: VirdoModel, frames: list[SequenceFrame], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Work per frame = solver linearisations + Newton iterations of the mesh (what its time is made of),
    over a sequence where good frames alternate with bad ones: outliers, another object, a force out of range,
    no points, and a solve that returns an absurd code (500 σ: the mesh step's worst case)."""
    info = model.objects[model.object_index(OBJECT)]
    assert info.code_mean is not None
    assert info.code_std is not None
    rng = np.random.default_rng(4)
    ang = rng.uniform(0, np.pi, 400)
    other = np.c_[0.2 + 0.02 * np.cos(ang), rng.uniform(-0.05, 0.05, 400), 0.02 * np.sin(ang)]
    absurd = info.code_mean + 500 * info.code_std * np.array([1.0, -1.0, 1.0, -1.0])
    unguarded = EstimatorConfig(guard=GuardConfig(trust_radius=None, envelope_sigma=None, min_inlier_fraction=None),
                                filter=FilterConfig(enabled=False))  # no gate either: the code reaches the mesh
    for config in (EstimatorConfig(), unguarded):
        guard = config.guard
        est = Estimator(model, object=OBJECT, config=config)
        real = est._solver.solve
        calls = {"absurd": False}

        def solve(problem, init=None, real=real, calls=calls):  # type: ignore[no-untyped-def]
            res = real(problem, init=init)
            if calls["absurd"] and res.ok:
                return SolveResult(absurd.copy(), res.covariance, res.residual, res.cost, res.iterations,
                                   SolveStatus.CONVERGED)
            return res

        monkeypatch.setattr(est._solver, "solve", solve)
        monkeypatch.setattr(est, "_warm_solver", est._solver)
        out = []
        for i, f in enumerate(frames):
            pts, u = f.points_m, f.force_N
            kind = i % 6 if i >= 4 else 0
            calls["absurd"] = kind == 5
            if kind == 1:
                pts = _outliers(info, pts, 0.3, rng)
            elif kind == 2:
                pts = other
            elif kind == 3:
                u = 5 * UMAX * u / np.linalg.norm(u)
            elif kind == 4:
                pts = np.zeros((0, 3))
            out.append(est.step(pts, u, f.t_ns))
        work = np.array([e.iterations + e.shape_iterations for e in out])
        cfg = est.config
        assert all(e.shape_iterations <= cfg.shape.max_iter + cfg.shape.fallback_max_iter for e in out)
        assert all(e.iterations <= 2 * est.lm_config.max_iterations for e in out)  # a warm solve + a cold one
        med = float(np.median(work))
        assert med >= 1
        assert work.max() <= 10 * med, (work.tolist(), [e.status.value for e in out])
        absurd_frames = [e for i, e in enumerate(out) if i >= 4 and i % 6 == 5]
        if guard.envelope_sigma is not None:  # flagged, and the mesh never sees the code
            assert all(e.status is EstimateStatus.OUT_OF_ENVELOPE for e in absurd_frames)
        else:  # fused: the mesh step gives up within its caps and keeps the previous shape
            assert all(e.status is EstimateStatus.SHAPE_NOT_CONVERGED for e in absurd_frames), [
                (e.status.value, e.reason, e.shape_iterations, e.filter_status) for e in absurd_frames]
            for e in absurd_frames:
                assert not e.shape_converged
                assert "previous" in e.reason
                assert float(np.linalg.norm(e.deflection_m, axis=1).max()) < 0.02  # not a 400 mm "bend"


def test_trust_region_bounds_the_solve() -> None:
    """The LM iterates stay inside the prior's ellipsoid of the trust radius, and a solve pushing against it
    ends there."""
    from virdo_est.infer import LatentPrior, LatentProblem, LevenbergMarquardtSolver

    class Linear(LatentProblem):  # r = x − target: the optimum is the target, 50 prior stds away
        def __init__(self) -> None:
            self.prior = LatentPrior.isotropic(np.zeros(2), 0.1)

        @property
        def dim(self) -> int:
            return 2

        @property
        def num_data(self) -> int:
            return 40

        def residuals(self, c):  # type: ignore[no-untyped-def]
            return (c - torch.tensor([5.0, 0.0])).repeat(20)

        def linearize(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return np.tile(np.asarray(c, np.float64) - [5.0, 0.0], 20), np.tile(np.eye(2), (20, 1))

    free = LevenbergMarquardtSolver(LMConfig(robust="none")).solve(Linear())
    assert np.linalg.norm(free.c / 0.1) > 40
    bounded = LevenbergMarquardtSolver(LMConfig(robust="none", trust_radius=6.0)).solve(Linear())
    assert bounded.ok
    assert np.linalg.norm(bounded.c / 0.1) == pytest.approx(6.0, rel=1e-6)
    assert bounded.c[0] > 0
    assert abs(bounded.c[1]) < 1e-6
    assert "bound" in bounded.message
    with pytest.raises(virdo_est.errors.ConfigError, match="trust_radius"):
        LMConfig(trust_radius=0.0)
    with pytest.raises(virdo_est.errors.ConfigError, match="envelope_sigma"):
        GuardConfig(envelope_sigma=-1.0)
