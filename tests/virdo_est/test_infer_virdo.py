"""The VIRDO latent problem: exact Jacobians against the model's own paths, and recovery of known codes.

The model's D, Ψ_d and force module are real (random weights, scaled up so that c matters); O is set to an exact
level-set function (nearly round, ≈ |y| − 0.5, written as a ReLU hypo-network), so that points generated on
the level set s(x; c_true) = ε_i (ε_i ~ N(0, σ²)) make a sequence *made by the model itself from known codes*.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.stats import chi2

from virdo_est.errors import VirdoError
from virdo_est.infer import (
    AdamConfig,
    AdamSolver,
    HyperAffine,
    InferenceError,
    LatentPrior,
    LatentProblem,
    LevenbergMarquardtSolver,
    LMConfig,
    SolveStatus,
    VirdoLatentProblem,
)
from virdo_est.model import HyperNetConfig, HypoNetConfig, HypoParams, ModelConfig, ObjectInfo, VirdoModel

K = 4
U = np.array([1.0, -2.0, 0.5])


def small_config() -> ModelConfig:
    return ModelConfig(
        object_net=HypoNetConfig(hidden=32, hidden_layers=3),
        deform_net=HypoNetConfig(hidden=32, hidden_layers=3),
        object_hyper=HyperNetConfig(hidden=16),
        deform_hyper=HyperNetConfig(hidden=16),
        profile_name="test",
    )


def round_sdf(hidden: int, radius: float = 0.5) -> HypoParams:
    """θ_o of a nearly round level-set function written as a ReLU hypo-network 3→H→H→H→1.

    O(y) = (4/H) Σ_j ReLU(n_j · y) − radius with H directions n_j spread evenly over the sphere (a Fibonacci
    lattice): the mean of ReLU(n · ŷ) over the sphere is 1/4, so O ≈ |y| − radius with many small kinks.
    """
    j = np.arange(hidden) + 0.5
    z = 1 - 2 * j / hidden
    phi = np.pi * (1 + 5**0.5) * j
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    W0 = torch.as_tensor(dirs, dtype=torch.float32)
    eye = torch.eye(hidden)
    W3 = torch.full((1, hidden), 4.0 / hidden)
    ws = (W0, eye, eye.clone(), W3)
    bs = (torch.zeros(hidden), torch.zeros(hidden), torch.zeros(hidden), torch.tensor([-radius]))
    return HypoParams(tuple(w[None] for w in ws), tuple(b[None] for b in bs))


@pytest.fixture(scope="module", params=["paper", "linear"])
def model(request: pytest.FixtureRequest) -> VirdoModel:
    """A small model with each deformation head (the problem's exact Jacobian holds for both)."""
    torch.manual_seed(0)
    obj = ObjectInfo("tool", np.zeros(3), 0.1, np.random.default_rng(0).uniform(-1, 1, (8, 3)), np.array([[0, 1, 2]]))
    m = VirdoModel(replace(small_config(), deform_head=request.param), [obj])
    with torch.no_grad():  # the public init makes D ~1e-3; scale it so that c visibly deforms the shape
        for net in m.deform_hyper.nets:
            net[2].weight.mul_(30.0)
        m.set_force_statistics(np.random.default_rng(1).normal(0, 2.0, (50, 3)))
    m.eval()
    return m


def level_set_points(
    model: VirdoModel, theta_o: HypoParams, c: np.ndarray, n: int, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """n points of the half z > 0 (a partial view) with s(x; c) = ε, ε ~ N(0, σ²), by Newton along ∇s."""
    d = rng.normal(size=(3 * n, 3))
    x = d / np.linalg.norm(d, axis=1, keepdims=True) * 0.5
    x = x[x[:, 2] > 0][:n]
    eps = torch.as_tensor(rng.normal(0, sigma, len(x)), dtype=torch.float64)
    ct = torch.as_tensor(c, dtype=torch.float32)[None]
    ut = torch.as_tensor(U, dtype=torch.float32)[None]
    with torch.no_grad():
        theta_d = model.deform_params_from_contact(ct, ut, [0]).to(torch.float64)
    theta_o64 = theta_o.to(torch.float64)
    xt = torch.as_tensor(x, dtype=torch.float64)[None]
    for _ in range(30):
        xt = xt.detach().requires_grad_(True)
        s = model.sdf_deformed(xt, theta_o64, theta_d)[0]
        (g,) = torch.autograd.grad(s.sum(), xt)
        g = g[0]
        with torch.no_grad():
            xt = xt - ((s - eps) / (g * g).sum(1).clamp_min(1e-12))[None, :, None] * g[None]
    with torch.no_grad():
        s = model.sdf_deformed(xt, theta_o64, theta_d)[0]
    good = (s - eps).abs() < 1e-7
    assert good.float().mean() > 0.9
    return xt[0][good].numpy().astype(np.float32)


def test_residuals_and_jacobian_match_the_model(model: VirdoModel) -> None:
    rng = np.random.default_rng(0)
    with torch.no_grad():
        theta_o = model.object_params([0])
    x = torch.as_tensor(rng.uniform(-1, 1, (200, 3)), dtype=torch.float32)
    c = rng.normal(0, 0.5, K).astype(np.float32)
    prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=x, force_N=U)
    r, J = prob.linearize(c)
    with torch.no_grad():
        s_ref, J_ref = model.sdf_deformed_jacobian(
            x[None], theta_o, torch.as_tensor(c)[None], torch.as_tensor(U, dtype=torch.float32)[None], [0]
        )
    assert np.abs(J_ref).max() > 1e-5
    assert np.allclose(r, s_ref[0].numpy(), atol=1e-6)
    assert np.allclose(J, J_ref[0].numpy(), atol=1e-5 * np.abs(J_ref.numpy()).max())


def test_a_shared_hyper_affine_gives_the_same_problem(model: VirdoModel) -> None:
    """The estimator makes Ψ_d's affine first layers once and hands them to every frame's problem."""
    rng = np.random.default_rng(4)
    with torch.no_grad():
        theta_o = model.object_params([0])
    pts = rng.uniform(-1, 1, (120, 3))
    aff = HyperAffine.of(model, 0)
    cases: list[tuple[dict, np.ndarray]] = [
        ({"force_N": U}, rng.normal(0, 0.5, K)),
        ({"estimate_force": True}, np.r_[rng.normal(0, 0.5, K), U]),
    ]
    if model.linear_head:  # a joint force estimate is the paper head's only (refused with the reason)
        with pytest.raises(InferenceError, match="paper head only"):
            VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, affine=aff, estimate_force=True)
        cases = cases[:1]
    for kw, v in cases:
        own = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, **kw)
        shared = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, affine=aff, **kw)
        (r0, J0), (r1, J1) = own.linearize(v), shared.linearize(v)
        assert np.abs(J0).max() > 1e-5
        assert np.allclose(r0, r1, atol=1e-6)
        assert np.allclose(J0, J1, atol=1e-6 * np.abs(J0).max())
    other_force = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, force_N=-10 * U, affine=aff)
    # its force still counts (float32 noise is ~1e-7 here; the untrained linear head moves the SDF by ~2e-4)
    assert np.abs(other_force.evaluate(v[:K]) - shared.evaluate(v)).max() > 1e-5
    # its θ_d is the hyper-network's, for any force
    for c, u in ((rng.normal(0, 0.5, K), U), (rng.normal(0, 0.5, K), -3 * U)):
        th = aff.theta(c, u)
        with torch.no_grad():
            ref = model.deform_params_from_contact(
                torch.as_tensor(c, dtype=torch.float32)[None], torch.as_tensor(u, dtype=torch.float32)[None], [0]
            )
        for a, b in zip(th.weights + th.biases, ref.weights + ref.biases, strict=True):
            assert a.shape == b.shape
            assert torch.allclose(a, b, atol=1e-5 * float(b.abs().max()))
    with pytest.raises(VirdoError, match="HyperAffine is for object 0"):
        VirdoLatentProblem(model, obj_idx=1, theta_o=theta_o, points=pts, force_N=U, affine=aff)


def test_batched_evaluation_matches_one_evaluation_per_code(model: VirdoModel) -> None:
    """``evaluate_many`` (a cold start's ranking of the training codes, one batched pass) gives each code's
    residuals as ``evaluate`` does, free-space terms included. Tolerance 1e-5 of the largest |s|: the batched
    products sum in another order than the single ones (float32), nothing more."""
    rng = np.random.default_rng(7)
    theta_o = round_sdf(model.config.object_net.hidden)
    pts = rng.uniform(-0.6, 0.6, (90, 3))
    free = rng.uniform(-0.6, 0.6, (30, 3))
    cases: list[tuple[dict, int]] = [({"force_N": U, "free_points": free, "free_weight": 0.5}, K)]
    if not model.linear_head:
        cases.append(({"estimate_force": True}, K + 3))
    for kw, d in cases:
        prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, **kw)
        cs = rng.normal(0, 0.5, (6, d))
        if d > K:
            cs[:, K:] = U
        many = prob.evaluate_many(cs)
        one = np.stack([prob.evaluate(c) for c in cs])
        assert many.shape == (6, prob.num_data + prob.n_free)
        assert np.abs(one[0] - one[1]).max() > 1e-4  # the codes differ in their residuals
        assert np.allclose(many, one, atol=1e-5 * np.abs(one).max())
        assert prob.evaluate_many(np.zeros((0, d))).shape == (0, prob.num_data + prob.n_free)


def test_joint_force_jacobian_and_free_space_terms_match_autodiff(model: VirdoModel) -> None:
    rng = np.random.default_rng(1)
    theta_o = round_sdf(model.config.object_net.hidden)
    pts = rng.uniform(-0.6, 0.6, (150, 3))
    free = rng.uniform(-0.6, 0.6, (80, 3))
    if model.linear_head:
        with pytest.raises(InferenceError, match="paper head only"):
            VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, estimate_force=True)
        return
    prob = VirdoLatentProblem(
        model, obj_idx=0, theta_o=theta_o, points=pts, estimate_force=True, free_points=free, free_weight=0.5
    )
    assert prob.dim == K + 3
    v = np.r_[rng.normal(0, 0.3, K), U].astype(np.float32)
    r, J = prob.linearize(v)
    r_ad, J_ad = LatentProblem.linearize(prob, v)  # torch.func.jacfwd of the differentiable residuals
    assert np.allclose(r, r_ad, atol=1e-6)
    assert np.allclose(J, J_ad, atol=1e-4 * np.abs(J_ad).max())
    assert np.abs(J[:, K:]).max() > 1e-4  # the force columns are live
    # free-space terms are one-sided: zero where the model says "outside", min(s, 0)·w inside
    fixed = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=np.r_[pts, free], force_N=U)
    s_all = fixed.evaluate(v[:K])
    s_free = s_all[len(pts) :]
    assert np.any(s_free < 0)
    assert np.any(s_free > 0)
    assert np.allclose(r[len(pts) :], 0.5 * np.minimum(s_free, 0), atol=1e-6)
    assert np.all(J[len(pts) :][s_free > 0] == 0)


def test_recovers_known_codes_within_covariance_chi2(model: VirdoModel) -> None:
    """Warm-started (as the estimator does, from a prediction near the truth), the error of c is χ²_k in the
    metric of the reported covariance. Cold starts reach an equally good minimum (the partial view leaves c
    only locally identifiable, so a cold start may end in another minimum of the same cost)."""
    rng = np.random.default_rng(2)
    theta_o = round_sdf(model.config.object_net.hidden)
    sigma = 5e-4  # small enough that the error stays in the range where the Laplace approximation holds
    solver = LevenbergMarquardtSolver(LMConfig(noise_sigma=sigma, max_iterations=30))
    prior = LatentPrior.isotropic(np.zeros(K), 3.0)
    stats = []
    cold_gap = []
    for _ in range(50):
        c_true = rng.normal(0, 0.1, K)
        pts = level_set_points(model, theta_o, c_true, 300, sigma, rng)
        prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, force_N=U, prior=prior)
        res = solver.solve(prob, init=c_true + rng.normal(0, 0.02, K))
        assert res.ok, res.message
        e = res.c - c_true
        stats.append(float(e @ np.linalg.solve(res.covariance, e)))
        assert abs(res.noise_sigma / sigma - 1) < 0.2  # the fitted noise level is the one generated
        cold = solver.solve(prob, init=np.zeros(K))
        assert cold.ok
        cold_gap.append(cold.cost - res.cost)
    stats_a = np.array(stats)
    # χ²_k: the median of the Mahalanobis errors is χ²_k's median, and its 90 % / 99 % quantiles hold about
    # that share of the frames (ReLU kinks make the Laplace approximation imperfect: with σ = 2e-3 the
    # covariance comes out ~1.5× too small, see the filter's measurement_inflation)
    assert 0.7 * chi2.median(K) < np.median(stats_a) < 1.4 * chi2.median(K)
    assert np.mean(stats_a < chi2.ppf(0.99, K)) >= 0.9
    assert np.mean(stats_a < chi2.ppf(0.9, K)) >= 0.75
    # the share of cold starts that land in an equally good minimum is a property of the random model: 0.80
    # (paper head) and 0.84 (linear head) here with the isotropic force scale, 0.9 with the old per-axis one
    assert np.mean(np.array(cold_gap) < 2.0) >= 0.75


def test_warm_start_needs_no_more_iterations_on_a_model_sequence(model: VirdoModel) -> None:
    rng = np.random.default_rng(3)
    theta_o = round_sdf(model.config.object_net.hidden)
    solver = LevenbergMarquardtSolver(LMConfig(noise_sigma=2e-3, max_iterations=30))
    t = np.linspace(0, 0.25, 12)  # a smooth sequence: 30 Hz frames of a slow motion
    codes = np.stack([0.1 * np.sin(2 * np.pi * t + ph) for ph in range(K)], axis=1)
    prev = np.zeros(K)
    warm, cold = [], []
    for c_true in codes:
        pts = level_set_points(model, theta_o, c_true, 250, 2e-3, rng)
        prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, force_N=U)
        rc = solver.solve(prob, init=np.zeros(K))
        rw = solver.solve(prob, init=prev)
        assert rc.ok
        assert rw.ok
        cold.append(rc.iterations)
        warm.append(rw.iterations)
        prev = rw.c
    w_a, c_a = np.array(warm[1:]), np.array(cold[1:])
    # in total and typically fewer; frame by frame no more in most frames (the ReLU landscape of this
    # random-weight D occasionally sends a warm start through a longer path)
    assert w_a.sum() < c_a.sum()
    assert np.median(w_a) <= np.median(c_a)
    assert np.mean(w_a <= c_a) >= 0.8


def test_adam_baseline_lowers_the_paper_loss(model: VirdoModel) -> None:
    rng = np.random.default_rng(4)
    theta_o = round_sdf(model.config.object_net.hidden)
    c_true = rng.normal(0, 0.1, K)
    pts = level_set_points(model, theta_o, c_true, 300, 1e-3, rng)
    prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, force_N=U)
    res = AdamSolver(AdamConfig()).solve(prob)
    assert res.iterations == 60
    assert res.status is SolveStatus.MAX_ITERATIONS
    start = np.abs(prob.evaluate(np.zeros(K))).mean()
    assert res.residual < 0.5 * start


def test_bad_problem_input_is_a_clear_error(model: VirdoModel) -> None:
    theta_o = round_sdf(model.config.object_net.hidden)
    with pytest.raises(VirdoError, match=r"observed points must be \(N, 3\)"):
        VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=np.zeros((5, 2)), force_N=U)
    with pytest.raises(VirdoError, match="force_N is required"):
        VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=np.zeros((5, 3)))
    with pytest.raises(VirdoError, match="force_N must be 3 finite"):
        VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=np.zeros((5, 3)), force_N=[np.nan, 0, 0])


def test_residual_near_is_first_order_accurate(model: VirdoModel) -> None:
    rng = np.random.default_rng(6)
    theta_o = round_sdf(model.config.object_net.hidden)
    c = rng.normal(0, 0.1, K)
    pts = level_set_points(model, theta_o, c, 200, 1e-3, rng)
    prob = VirdoLatentProblem(model, obj_idx=0, theta_o=theta_o, points=pts, force_N=U)
    exact0 = float(np.abs(prob.evaluate(c)).mean())
    assert prob.residual_near(c) == pytest.approx(exact0, rel=1e-5)  # no linearisation yet: exact
    prob.linearize(c)
    dc = rng.normal(0, 1e-3, K)
    exact = float(np.abs(prob.evaluate(c + dc)).mean())
    assert prob.residual_near(c + dc) == pytest.approx(exact, rel=0.05)


def test_pattern_cache_follows_a_walk_of_the_code_through_many_relu_patterns(model: VirdoModel) -> None:
    """θ_d and its tangents through the pattern cache (rank updates of flipped units, refreshes) equal the
    hyper-network's own value and torch.func.jacfwd's Jacobian at every step of a random walk of c that flips
    Ψ_d's ReLU units on and off — small steps (few flips: rank updates) and jumps (many: full products), more
    steps than the refresh period, and force changes in between (the linear head's folded layer changes).
    Tolerance: float32 products over 16-wide hidden layers, relative 1e-5 of each target's largest entry, at
    least 10× the round-off of either path on any CPU."""
    aff = HyperAffine.of(model, 0)
    rng = np.random.default_rng(7)
    c = rng.normal(0, 0.5, K)
    flips_seen = full_seen = 0
    prev_active = None
    for step in range(80):
        c = c + rng.normal(0, 0.02 if step % 10 else 1.0, K)
        # the force changes now and then (the linear head's folded layer changes) and, from step 60, every
        # step: the paper head then makes a new b a frame, at the address the last one freed
        u = U if step < 40 else -2.0 * U if step < 60 else (1.0 + 0.1 * (step % 3)) * U
        A, b = aff.pre_activation(u)
        lasts = aff.lasts_for(u)
        v = torch.as_tensor(c, dtype=torch.float32)
        active = (torch.addmv(b, A, v) > 0).numpy()
        if prev_active is not None:
            n = int((active != prev_active).sum())
            flips_seen += 0 < n <= 8
            full_seen += n > 8
        prev_active = active
        with torch.no_grad():
            th, dth = aff.theta_and_tangents(A, b, v, lasts)
            ref = aff.theta_at(A, b, v, lasts)
        jac = torch.func.jacfwd(
            lambda x: torch.cat([t.reshape(-1) for t in aff.theta_at(A, b, x, lasts).tensors()])  # noqa: B023
        )(v)
        got = torch.cat([t.reshape(-1) for t in th.tensors()])
        want = torch.cat([t.reshape(-1) for t in ref.tensors()])
        assert torch.allclose(got, want, atol=1e-5 * float(want.abs().max()))
        got_j = torch.cat([t.reshape(K, -1) for t in dth.tensors()], dim=1).t()
        assert torch.allclose(got_j, jac, atol=1e-5 * float(jac.abs().max()))
    assert flips_seen >= 10  # the walk flipped a few units at a time,
    assert full_seen >= 2  # and many
    if model.linear_head:  # (A, b) are the same for every force: the cache lived through the walk
        assert aff._pattern.rank_updates >= 10


def test_pattern_cache_follows_a_new_force_every_frame(model: VirdoModel) -> None:
    """Frame after frame, each with its own force, the previous frame's (A, b) dropped before the next is made (as
    the estimator's problems are): θ_d through the cache equals the hyper-network's every time — the paper head
    makes a new b for every force, which must drop the cached state (the cache holds the (A, b) it was made for
    and compares identity: an id() could be reused by the next tensor once the last is freed)."""
    aff = HyperAffine.of(model, 0)
    rng = np.random.default_rng(3)
    v = torch.as_tensor(rng.normal(0, 0.5, K), dtype=torch.float32)
    for i in range(40):
        u = U * (1.0 + 0.5 * (i % 4))
        A, b = aff.pre_activation(u)
        lasts = aff.lasts_for(u)
        with torch.no_grad():
            got = torch.cat([t.reshape(-1) for t in aff.theta_and_tangents(A, b, v, lasts)[0].tensors()])
            want = torch.cat([t.reshape(-1) for t in aff.theta_at(A, b, v, lasts).tensors()])
        assert torch.allclose(got, want, atol=1e-5 * float(want.abs().max())), i
        del A, b, lasts, got, want
