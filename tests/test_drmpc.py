"""Tests of the DRMPC back-end (solvers/drmpc/): LQR agreement, saddle-point property, the
honest ascent gap (a lower bound on the true gap, found by a multi-start ascent) on games with
a known solution, closed-loop convergence, attacked runs and solver-failure handling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import kernel_unavailable

from solvers.drmpc import DRMPCController
from solvers.drmpc.game import TIE
from solvers.registry import make_controller
from workbench import AttackSpec, Costs, Limits, Observation, Problem, Timing, simulate
from workbench.errors import ConfigError
from workbench.terminal_penalty import terminal_penalty


def _observation(problem, x, t=0.0, step=0):
    coupling = problem.coupling(t)
    return Observation(t, step, x, coupling.gather(x), problem.model_parameters(t), coupling, problem.beta)


def _rk4_zoh(A, B, T):
    """RK4 step of x' = A x + B u with u held: x+ = Phi x + Gamma u."""
    M = T * A
    I = np.eye(A.shape[0])
    Phi = I + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24
    Gamma = T * (I + M / 2 + M @ M / 6 + M @ M @ M / 24) @ B
    return Phi, Gamma


def _finite_horizon_lqr(Phi, Gamma, Q, R, P, T, N, x0):
    """Riccati recursion of sum_k T (x'Qx + u'Ru) + x_N' P x_N: open-loop inputs [N, 2] and cost."""
    S = P
    gains = []
    for _ in range(N):
        K = np.linalg.solve(T * R + Gamma.T @ S @ Gamma, Gamma.T @ S @ Phi)
        S = T * Q + Phi.T @ S @ (Phi - Gamma @ K)
        gains.append(K)
    gains.reverse()
    x, us = x0.copy(), []
    for K in gains:
        u = -K @ x
        us.append(u)
        x = Phi @ x + Gamma @ u
    return np.array(us), float(x0 @ S @ x0)


def _single_robot(**kw):
    return Problem(robots=1, timing=Timing(duration=1.0), limits=Limits(attack_bound=(0.0, 0.0)), **kw)


@pytest.mark.parametrize("model, x0, rtol", [
    # The linear prediction model: the local NLP *is* the LQ problem; agreement to IPOPT's tolerance.
    ("linear", np.array([0.3, -0.2, 0.1, 0.2]), 1e-6),
    # The nonlinear error model near the origin: differs from its linearisation by O(|x0|).
    ("nonlinear", np.array([3e-3, -2e-3, 1e-3, 2e-3]), 2e-2),
])
def test_local_problem_matches_finite_horizon_lqr(model, x0, rtol):
    """beta = 0, zero attack box: the local problem is the finite-horizon LQ problem on the
    RK4/ZOH discretisation of the linearisation, with the same terminal penalty P; its optimal
    open-loop inputs follow from the discrete Riccati recursion."""
    p = _single_robot()
    c = DRMPCController(model=model)
    c.reset(p, np.random.default_rng(0))
    c.act(_observation(p, x0[None, :]))
    A, B = p.linearise(0.0)
    Phi, Gamma = _rk4_zoh(A[0][:, :4], B[0], p.timing.step)
    P = terminal_penalty(p).P[0]
    u_ref, J_ref = _finite_horizon_lqr(Phi, Gamma, p.Q, p.costs.R_s, P, p.timing.step, p.timing.horizon_steps, x0)
    scale = np.abs(u_ref).max()
    assert np.abs(u_ref).max() < p.limits.defence_box.min()  # the box is inactive
    np.testing.assert_allclose(c.us[0], u_ref, atol=rtol * scale)
    J = float(c.local.cost(c.us[0].ravel(), c.ua[0].ravel(), c.last_theta[0]))
    assert J == pytest.approx(J_ref, rel=rtol)
    assert c.summary()["solver_failures"] == 0


def test_saddle_point_gap_on_two_robots():
    """Perturbing the returned attack never raises J by more than tol; perturbing the defence
    never lowers it.  Instance where the local game has a saddle point (attack weight 5, beta
    0.2: the inner maximisation is concave); best responses from a cold start reach it."""
    p = Problem(robots=2, costs=Costs(preset="consistent", attack_weight=5.0),
                attack=AttackSpec(model="linear", probability=0.2), timing=Timing(duration=1.0))
    c = DRMPCController(method="exchange", gap_tol=1e-8, gap_rtol=0.0, best_responses=60)
    c.reset(p, np.random.default_rng(0))
    x = np.array([[0.2, -0.1, 0.1, 0.1], [-0.1, 0.2, -0.1, 0.05]])
    c.act(_observation(p, x))
    rng = np.random.default_rng(1)
    tol = 1e-6
    assert c.summary()["ascent_gap_max"] <= 1e-8
    assert c.summary()["unconverged_fraction"] == 0 and c.summary()["attacked_solves"] == 2
    box_s, box_a = np.tile(p.limits.defence_box, p.timing.horizon_steps), np.tile(p.limits.attack_box, p.timing.horizon_steps)
    for i in range(2):
        s, a, theta = c.us[i].ravel(), c.ua[i].ravel(), c.last_theta[i]
        J0 = float(c.local.cost(s, a, theta))
        for scale in (1e-3, 1e-2, 1e-1):
            for _ in range(20):
                da = np.clip(a + scale * rng.standard_normal(a.size), -box_a, box_a)
                ds = np.clip(s + scale * rng.standard_normal(s.size), -box_s, box_s)
                assert float(c.local.cost(s, da, theta)) <= J0 + tol
                assert float(c.local.cost(ds, a, theta)) >= J0 - tol


@pytest.mark.parametrize("robots", [2, 4])
def test_formation_reaches_reference_without_attack(robots):
    # 7 s: with the mean-square terminal penalty the 4-robot team is at 0.043 after 5 s, 0.012 after 7 s.
    p = Problem(robots=robots, timing=Timing(duration=7.0))
    c = make_controller("drmpc")
    traj = simulate(p, c, np.random.default_rng(3))
    assert traj.status == "ok"
    assert np.abs(traj.x[0]).max() > 0.1
    assert np.abs(traj.x[-1]).max() < 0.02
    s = c.summary()
    assert s["solver_failures"] == 0 and s["attacked_solves"] == 0
    # Nothing was attacked, so solve quality under attack is undefined (an empty cell), not 0.
    assert all(math.isnan(s[k]) for k in ("unconverged_fraction", "ascent_gap_median", "ascent_gap_max"))


@pytest.mark.parametrize("options", [{}, {"method": "exchange", "scenarios": 2, "game_iterations": 4}])
def test_attacked_cell_runs(options):
    """beta = 0.5, the paper's linear attack: the run completes and every solve is recorded."""
    p = Problem(robots=2, timing=Timing(duration=0.25), attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc", **options)
    traj = simulate(p, c, np.random.default_rng(4))
    assert traj.status == "ok"
    h = c.history()
    assert h["time"].shape == (p.timing.n_control, 2)
    s = c.summary()
    assert np.isfinite(s["ascent_gap_max"]) and s["ascent_gap_max"] >= 0
    assert s["attacked_solves"] == 2 * p.timing.n_control and 0 <= s["unconverged_fraction"] <= 1
    assert s["solve_ms_median"] > 0 and s["ipopt_iter_median"] >= 1


@pytest.mark.parametrize("solver, iterations", [("auto", 2), ("sqp", 1), ("ipopt", 1)])
def test_forced_solver_failure_is_recorded_and_handled(solver, iterations):
    """max_iter = 1: every solve fails; each is recorded, the shifted previous plan (zeros at
    the start) is applied, and the run continues.  "auto" retries a failed sqpmethod defence
    solve once with IPOPT (1 + 1 iterations)."""
    p = Problem(robots=2, timing=Timing(duration=0.25))
    c = make_controller("drmpc", max_iter=1, solver=solver)
    traj = simulate(p, c, np.random.default_rng(5))
    n = p.timing.n_control
    assert traj.status == "ok" and traj.u_s.shape == (n, 2, 2)
    assert c.summary()["solver_failures"] == n * 2
    assert len(c.failures) == n * 2
    f = c.failures[0]
    assert f["status"] == "Maximum_Iterations_Exceeded" and f["iterations"] == iterations and f["time_ms"] > 0
    np.testing.assert_array_equal(traj.u_s, 0.0)


@pytest.mark.parametrize("option, value", [("bogus", 1), ("rounds", 0), ("model", "quadratic"), ("method", "kkt"),
                                           ("solver", "fmincon"), ("kernel", "fortran"), ("ascent_starts", -1),
                                           ("ascent_starts", 2.5), ("gap_rtol", -0.1), ("gap_rtol", float("nan")),
                                           ("gap_tol", 0.0), ("scenarios", 0), ("warm_start", 1)])
def test_options_validated(option, value):
    with pytest.raises(ConfigError, match=f"controller.drmpc.{option}"):
        make_controller("drmpc", **{option: value})


def test_scenario_method_gap_bounds_suboptimality_at_paper_weights():
    """Default method (one epigraph NLP over the carried scenarios + re-maximisation), paper
    weights, beta = 0.5, linear attack (no saddle point).  Recorded gap = value - gamma >= 0,
    with value = J(s, a*) attained by the returned worst attack and gamma = max_j J(s, a_j)
    over the scenarios the epigraph used.  Stated property: for any fixed attack a_f and the
    defender's best response s_f to it, value <= max_{a in {a_f, a_1..a_S}} J(s_f, a) + gap
    (gamma minimises the scenario maximum over u_s, so gamma <= that maximum at s_f): the
    min-max defence is never worse than a best response to a fixed attack by more than the
    recorded gap."""
    p = Problem(robots=2, timing=Timing(duration=0.25), attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc")
    traj = simulate(p, c, np.random.default_rng(6))
    assert traj.status == "ok"
    s = c.summary()
    assert s["solver_failures"] == 0
    assert np.isfinite(s["ascent_gap_max"]) and np.all(c.history()["gap"] >= 0)
    loc, N = c.local, p.timing.horizon_steps
    box_s, box_a = np.tile(p.limits.defence_box, N), np.tile(p.limits.attack_box, N)
    rng = np.random.default_rng(2)
    for i in range(2):
        game, theta, u_s = c.last_games[i], c.last_theta[i], c.us[i].ravel()
        gap = float(c.history()["gap"][-1, i])
        value = float(loc.cost(u_s, game.attack, theta))
        gamma = max(float(loc.cost(u_s, a, theta)) for a in game.scenarios)
        # The returned attack attains the value up to the tie rule (game.TIE: when nothing beats
        # the scenarios, the first active one is returned).
        tie = TIE * max(1.0, abs(game.value))
        assert game.value - tie <= value <= game.value + 1e-9
        assert game.gamma == pytest.approx(gamma, abs=1e-9) and game.value - gamma == pytest.approx(gap, abs=1e-9)
        fixed = [c.ua[i].ravel(), -c.ua[i].ravel(), np.zeros(2 * N)] + [box_a * rng.choice([-1.0, 1.0], 2 * N) for _ in range(3)]
        for a_f in fixed:
            sol = loc.defence(x0=np.zeros(6 * N), p=np.r_[theta, a_f], lbx=np.r_[-box_s, np.full(4 * N, -np.inf)],
                              ubx=np.r_[box_s, np.full(4 * N, np.inf)], lbg=0.0, ubg=0.0)
            s_f = np.asarray(sol["x"]).ravel()[:2 * N]
            worst_f = max(float(loc.cost(s_f, a, theta)) for a in [a_f, *game.scenarios])
            assert game.value <= worst_f + gap + 1e-6


# ----------------------------------------------------------------------------- epigraph SQP
def _attacked_instance(robots, kernel="auto"):
    """A DRMPC controller after one attacked step, its local problem and robot 0's theta."""
    p = Problem(robots=robots, attack=AttackSpec(model="linear", probability=0.5), timing=Timing(duration=1.0))
    c = DRMPCController(kernel=kernel)
    c.reset(p, np.random.default_rng(0))
    x = np.random.default_rng(robots).uniform(-0.4, 0.4, size=(robots, 4))
    c.act(_observation(p, x))
    return p, c, c.local, c.last_theta[robots - 1]


@pytest.mark.parametrize("robots", [1, 2, 6])
@pytest.mark.parametrize("kernel", ["auto", "casadi"])
def test_scenario_derivatives_match_casadi_ad(robots, kernel):
    """Costs, both gradients and the exact Hessian in u_s of the SQP's scenario model equal
    CasADi's AD of the single-shooting cost J(u_s, u_a, theta) (the NLPs' own expression),
    for 0, 1 and 2 neighbour slots, compiled kernel and numpy reference alike."""
    import casadi as ca

    p, c, loc, theta = _attacked_instance(robots, kernel)
    N = c.N
    us, ua, th = ca.SX.sym("us", 2 * N), ca.SX.sym("ua", 2 * N), ca.SX.sym("th", loc.layout.size)
    J = loc.cost(us, ua, th)
    ref = ca.Function("ref", [us, ua, th], [J, ca.gradient(J, us), ca.gradient(J, ua), ca.hessian(J, us)[0]]).expand()
    rng = np.random.default_rng(5)
    s = 0.5 * rng.standard_normal(2 * N)
    A = rng.uniform(-1.0, 1.0, size=(3, 2 * N))
    d = loc.scenario_model.derivatives(s, A, theta)
    for j in range(3):
        J_ref, gs, ga, H = (np.asarray(v) for v in ref(s, A[j], theta))
        assert d["J"][j] == pytest.approx(J_ref.item(), rel=1e-12)
        np.testing.assert_allclose(d["dJ_ds"][j], gs.ravel(), rtol=0, atol=1e-12 * max(1.0, np.abs(gs).max()))
        np.testing.assert_allclose(d["dJ_da"][j], ga.ravel(), rtol=0, atol=1e-12 * max(1.0, np.abs(ga).max()))
        np.testing.assert_allclose(d["H"][j], H, rtol=0, atol=1e-11 * np.abs(H).max())
    J_only, X = loc.scenario_model.costs(s, A, theta)
    np.testing.assert_array_equal(J_only, d["J"])
    np.testing.assert_allclose(X[0].T, np.asarray(loc.rollout(s, A[0], theta)), atol=1e-13)


def test_compiled_kernel_equals_reference_path():
    p, c, loc, theta = _attacked_instance(2)
    model = loc.scenario_model
    if model.kernel != "c":
        kernel_unavailable(f"{model.kernel_note}")
    rng = np.random.default_rng(6)
    s, A = 0.5 * rng.standard_normal(2 * c.N), rng.uniform(-1, 1, size=(2, 2 * c.N))
    fast = model.derivatives(s, A, theta)
    model.kernel = "reference"
    try:
        slow = model.derivatives(s, A, theta)
    finally:
        model.kernel = "c"
    for key in ("J", "dJ_ds", "dJ_da", "H", "X"):
        np.testing.assert_allclose(fast[key], slow[key], rtol=1e-12, atol=1e-13)


def test_weighted_lagrangian_hessian_equals_reference_path():
    """The SQP's one-call Lagrangian evaluation (compiled: Hessians only where mu_j > 0, the sum
    sum_j mu_j H_j formed in C) equals the reference path's per-scenario Hessians weighted in
    numpy, and its first-order outputs equal the plain kernel's, to 1e-12."""
    p, c, loc, theta = _attacked_instance(2)
    model, sqp = loc.scenario_model, loc.sqp
    if model.kernel != "c":
        kernel_unavailable(f"{model.kernel_note}")
    rng = np.random.default_rng(7)
    ctx = model.context(theta)
    s, A = 0.5 * rng.standard_normal(2 * c.N), rng.uniform(-1, 1, size=(4, 2 * c.N))
    mu = np.array([0.6, 0.0, 0.4, 0.0])
    fast, H_fast = sqp._evaluate(s, A, ctx, mu)
    model.kernel = "reference"
    try:
        slow, H_slow = sqp._evaluate(s, A, ctx, mu)
    finally:
        model.kernel = "c"
    np.testing.assert_allclose(H_fast, H_slow, rtol=0, atol=1e-12 * np.abs(H_slow).max())
    assert np.abs(H_fast).max() > 0
    plain = model.derivatives(s, A, ctx)
    np.testing.assert_allclose(H_fast, np.tensordot(mu, plain["H"], axes=1), rtol=0, atol=1e-12 * np.abs(H_slow).max())
    for key in ("J", "X", "dJ_ds", "dJ_da"):
        np.testing.assert_allclose(fast[key], slow[key], rtol=1e-12, atol=1e-13, err_msg=key)


@pytest.mark.parametrize("robots", [1, 3])
def test_compiled_ascent_equals_the_batched_reference(robots):
    """The multi-start ascent run start by start in C (``drmpc_ascent``) ends at the points and
    costs of the batched numpy loop over the same starts (the S given columns, then the same
    random corners: the generator is rewound), to 1e-12; J never decreases from a start."""
    p, c, loc, theta = _attacked_instance(robots)
    model, game = loc.scenario_model, c.game
    if model.kernel != "c":
        kernel_unavailable(f"{model.kernel_note}")
    rng = np.random.default_rng(8)
    s = 0.5 * rng.standard_normal(2 * c.N)
    U0 = c.box_a[:, None] * rng.uniform(-1, 1, size=(2 * c.N, 3))
    state = game.rng.bit_generator.state
    fast = game._ascent(game.attack_costs(theta), s, U0)
    game.rng.bit_generator.state = state
    model.kernel = "reference"
    try:
        game._costs = None
        slow = game._ascent(game.attack_costs(theta), s, U0)
    finally:
        model.kernel = "c"
        game._costs = None
    assert fast[0].shape == slow[0].shape == (2 * c.N, 3 + c.settings.ascent_starts)
    np.testing.assert_allclose(fast[0], slow[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast[1], slow[1], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fast[2], slow[2], rtol=1e-12, atol=0)
    assert np.all(fast[1][:3] >= fast[2])                  # the ascent never lowers J
    assert np.all(np.abs(fast[0]) <= c.box_a[:, None])     # inside the attack box


#: ``EpigraphSQP.solve`` accepts a stalled line search when the predicted decrease is below
#: this times max(1, |phi|): the level it treats as rounding.
SQP_ROUNDING_LEVEL = 1e-6


@pytest.mark.pinned
def test_early_epigraph_stop_is_charged_to_the_gap():
    """In a game the epigraph SQP stops once its predicted decrease is below epigraph_fraction
    of the gap tolerance.  Against the same SQP run to 1e-12 from the same start (4 corner
    scenarios, 6 instances): its value exceeds the exact one by at most the residual it reports
    (to within its superlinear convergence: a factor 2) plus the level below which the SQP
    itself treats a predicted decrease as rounding (its stall rule, ``SQP_ROUNDING_LEVEL``
    times max(1, |phi|)), the residual is within the fraction, and the defences agree to the
    gap tolerance's order; the game's recorded tolerance is the full tolerance less that
    residual.

    Why the floor: near a solution with two scenarios almost tied, the QP's prediction depends
    on the multiplier estimate carried from the previous iteration, and which iterate the SQP
    stops on depends on rounding (BLAS and DAQP's own CPU dispatch); the predicted decrease is
    then a few times 1e-8 off the true excess (first order in the tie), far above rounding
    but below the SQP's stall level, so the factor 2 alone is not a guarantee there."""
    p, c, loc, theta = _attacked_instance(3)
    game, sqp, cfg = c.game, loc.sqp, c.settings
    lb, ub = game.bounds_s[0][:2 * c.N], game.bounds_s[1][:2 * c.N]
    f = 1e-2
    rng = np.random.default_rng(0)
    saved = 0
    for _ in range(6):
        A = game.box_a * np.sign(rng.standard_normal((4, 2 * c.N)))
        s0 = 0.3 * rng.standard_normal(2 * c.N)
        exact = sqp.solve(s0, A, theta, lb, ub, max_iter=100, tol=1e-12)
        early = sqp.solve(s0, A, theta, lb, ub, max_iter=100, tol=cfg.tol, gap_tol=(f * cfg.gap_tol, f * cfg.gap_rtol))
        assert exact.ok and early.ok
        gap_tol = game.tolerance(float(early.J.max()))
        assert early.decrease <= f * gap_tol
        scale = max(1.0, abs(float(exact.J.max())))
        assert -1e-12 * scale <= early.J.max() - exact.J.max() <= 2 * early.decrease + SQP_ROUNDING_LEVEL * scale
        np.testing.assert_allclose(early.s, exact.s, atol=1e-2)
        saved += exact.iterations - early.iterations
    assert saved > 0
    g = c.last_games[-1]
    f = cfg.epigraph_fraction
    floor = (1 - f) * game.tolerance(g.gamma) - cfg.tol * max(1.0, abs(g.gamma))
    assert floor <= g.tolerance <= game.tolerance(g.gamma)


def test_epigraph_sqp_matches_ipopt_epigraph():
    """The SQP's defence minimises the scenario maximum: its value equals IPOPT's solution of
    the multiple-shooting epigraph NLP (same scenarios; IPOPT at the controller's tol 1e-8,
    status checked) to 1e-7 relative, the returned stationarity measure (predicted decrease) is below
    the tolerance it was given, and no random feasible perturbation does better."""
    p, c, loc, theta = _attacked_instance(2)
    N = c.N
    rng = np.random.default_rng(7)
    A = np.stack([c.box_a * rng.choice([-1.0, 1.0], 2 * N) for _ in range(2)])
    lb, ub = c.bounds_s[0][:2 * N], c.bounds_s[1][:2 * N]
    r = loc.sqp.solve(np.zeros(2 * N), A, theta, lb, ub, max_iter=50, tol=1e-12)
    assert r.ok and r.decrease <= 1e-12 * max(1.0, r.J.max())
    S = 2
    nlp = loc.epigraph(S)
    lbx, ubx = c.game._epi_bounds(S)
    sol = nlp(x0=np.zeros(2 * N + 4 * N * S + 1), p=np.r_[theta, A.ravel()], lbx=lbx, ubx=ubx,
              lbg=np.r_[np.zeros(4 * N * S), np.full(S, -np.inf)], ubg=0.0)
    assert nlp.stats()["success"]
    gamma_ipopt = float(np.asarray(sol["x"]).ravel()[-1])
    gamma_sqp = max(float(loc.cost(r.s, a, theta)) for a in A)
    assert gamma_sqp == pytest.approx(gamma_ipopt, rel=1e-7)
    assert np.all(r.s >= lb) and np.all(r.s <= ub)
    # no defence in the box does better against both scenarios: random feasible perturbations
    for _ in range(50):
        trial = np.clip(r.s + 0.05 * rng.standard_normal(2 * N), lb, ub)
        assert max(float(loc.cost(trial, a, theta)) for a in A) >= gamma_sqp - 1e-9


def test_nlp_solver_keeps_the_ipopt_epigraph():
    """solver="nlp" is the previous default (IPOPT epigraph, sqpmethod defence): same game,
    same recorded fields."""
    p = Problem(robots=2, timing=Timing(duration=0.25), attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc", solver="nlp")
    traj = simulate(p, c, np.random.default_rng(4))
    s = c.summary()
    assert traj.status == "ok" and s["solver_failures"] == 0
    # the NLP path: no SQP residual recorded, no SQP built, the manifest says which formulation
    assert s["epigraph_residual_max"] == 0.0 and not c.local.has_sqp
    assert c.manifest()["formulation"].startswith("scenario epigraph (one NLP per round)")
    auto = make_controller("drmpc")
    simulate(p, auto, np.random.default_rng(4))
    assert auto.local.has_sqp and auto.manifest()["formulation"].startswith("scenario epigraph by condensed")
    assert auto.summary()["epigraph_residual_max"] > 0.0


def test_unfinished_sqp_is_retried_with_ipopt(monkeypatch):
    """An SQP solve that stops unconverged (here: forced) is redone by IPOPT on the
    multiple-shooting epigraph NLP over the same scenarios; the step then counts as solved,
    with IPOPT's iterations added, and the min-max bookkeeping (gap >= 0) is unchanged."""
    import dataclasses

    from solvers.drmpc import sqp

    real = sqp.EpigraphSQP.solve
    calls = {"n": 0}

    def unfinished(self, *args, **kwargs):
        calls["n"] += 1
        out = real(self, *args, **{**kwargs, "max_iter": 1})
        return dataclasses.replace(out, ok=False, status="Maximum_Iterations_Exceeded")

    monkeypatch.setattr(sqp.EpigraphSQP, "solve", unfinished)
    p = Problem(robots=2, timing=Timing(duration=0.15), attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc")
    traj = simulate(p, c, np.random.default_rng(4))
    assert calls["n"] > 0 and traj.status == "ok"
    s = c.summary()
    assert s["solver_failures"] == 0 and np.all(c.history()["gap"] >= 0)
    assert s["ipopt_iter_median"] > 1     # one SQP iteration + IPOPT's own


def test_attacked_forced_failure_is_recorded():
    """max_iter = 1 under attack: the SQP and its IPOPT retry both stop at the limit; every
    (robot, step) is a recorded failure and the shifted previous plan (zeros) is applied."""
    p = Problem(robots=2, timing=Timing(duration=0.15), attack=AttackSpec(model="linear", probability=0.5))
    c = make_controller("drmpc", max_iter=1)
    traj = simulate(p, c, np.random.default_rng(5))
    n = p.timing.n_control
    assert traj.status == "ok" and c.summary()["solver_failures"] == n * 2
    np.testing.assert_array_equal(traj.u_s, 0.0)


def test_compiled_and_reference_kernels_give_the_same_closed_loop():
    """Three robots (predictions exchanged), attacked: the compiled kernel and the reference
    evaluation (CasADi + numpy) give the same inputs and the same exchanged predictions for
    every robot (each robot's own, not one robot's copied to all).

    Tolerance 1e-6 relative (it was 1e-7 with one scenario pair per step): the evaluations
    agree to 1e-12 (test_compiled_kernel_equals_reference_path), but with 3-6 active
    scenarios the epigraph's minimiser is flat, so two runs agree on s only to the SQP's
    stopping test (QP optimality residual 1e-7 of the cost scale): measured 2.8e-7 relative,
    also with tol = 1e-12; their ascent gaps agree to 3e-7 (costs 1-10 here)."""
    p = Problem(robots=3, timing=Timing(duration=0.2), attack=AttackSpec(model="linear", probability=0.5))
    runs = {}
    for kernel in ("auto", "casadi"):
        c = make_controller("drmpc", kernel=kernel)
        traj = simulate(p, c, np.random.default_rng(9))
        runs[kernel] = (traj.u_s, c.plan_x.copy(), c.local.kernel_used, c.history()["gap"])
    if runs["auto"][2] != "c":
        kernel_unavailable("no compiled kernel")
    assert runs["casadi"][2] == "reference"
    np.testing.assert_allclose(runs["auto"][0], runs["casadi"][0], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(runs["auto"][1], runs["casadi"][1], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(runs["auto"][3], runs["casadi"][3], rtol=0, atol=1e-6)
    plans = runs["casadi"][1]
    assert not np.allclose(plans[0], plans[1])   # distinct robots, distinct predictions


# ----------------------------------------------------------------------------- honest min-max
def _quadratic_game(p, x0, beta):
    """J(s, a) = z'Hz/2 + g'z + c, z = [s (2N), a (2N)], of one robot with the linear model:
    the RK4/ZOH prediction x = Fx x0 + Sx (s + beta a), written out independently of the NLP."""
    T, N = p.timing.step, p.timing.horizon_steps
    A, B = p.linearise(0.0)
    Phi, Gamma = _rk4_zoh(A[0][:, :4], B[0], T)
    Fx, Sx = np.zeros((4 * (N + 1), 4)), np.zeros((4 * (N + 1), 2 * N))
    Fx[:4] = np.eye(4)
    for k in range(N):
        Fx[4 * k + 4:4 * k + 8] = Phi @ Fx[4 * k:4 * k + 4]
        Sx[4 * k + 4:4 * k + 8] = Phi @ Sx[4 * k:4 * k + 4]
        Sx[4 * k + 4:4 * k + 8, 2 * k:2 * k + 2] = Gamma
    Qbar = np.zeros((4 * (N + 1),) * 2)
    for k in range(N):
        Qbar[4 * k:4 * k + 4, 4 * k:4 * k + 4] = T * p.Q[:4, :4]
    Qbar[4 * N:, 4 * N:] = terminal_penalty(p).P[0]
    W, w, c = Sx.T @ Qbar @ Sx, Sx.T @ Qbar @ Fx @ x0, float(x0 @ Fx.T @ Qbar @ Fx @ x0)
    Rs, Ra = T * np.kron(np.eye(N), p.costs.R_s), T * np.kron(np.eye(N), p.costs.R_a)
    H = 2 * np.block([[W + Rs, beta * W], [beta * W, beta ** 2 * W - beta * Ra]])
    return H, 2 * np.r_[w, beta * w], c


def _attack_value(H, g, c, s):
    """a -> J(s, a) as (Hessian, linear term, constant) of the attack's quadratic at defence s."""
    n = len(s)
    return H[n:, n:], g[n:] + H[n:, :n] @ s, 0.5 * s @ H[:n, :n] @ s + g[:n] @ s + c


def _box_qp_max(H, g, c, box):
    """Exact max of a'Ha/2 + g'a + c over |a| <= box by enumerating the faces of the box: every
    local maximiser is the stationary point of a face on which H is negative definite."""
    import itertools

    best, arg = -np.inf, None
    for pattern in itertools.product((-1, 0, 1), repeat=len(g)):
        pattern = np.array(pattern)
        free, fixed = np.flatnonzero(pattern == 0), np.flatnonzero(pattern != 0)
        a = np.zeros(len(g))
        a[fixed] = pattern[fixed] * box[fixed]
        if free.size:
            Hff = H[np.ix_(free, free)]
            if np.linalg.eigvalsh(Hff)[-1] >= 0:
                continue
            a[free] = -np.linalg.solve(Hff, g[free] + H[np.ix_(free, fixed)] @ a[fixed])
            if np.any(np.abs(a[free]) > box[free]):
                continue
        value = 0.5 * a @ H @ a + g @ a + c
        if value > best:
            best, arg = value, a
    return best, arg


def test_closed_form_game_is_the_local_problem():
    """Precondition of the tests below: the written-out quadratic equals the NLP's cost."""
    p = Problem(robots=1, attack=AttackSpec(model="linear", probability=1.0), timing=Timing(horizon=0.15, duration=1.0))
    x0 = np.array([0.3, -0.2, 0.1, 0.2])
    c = DRMPCController(model="linear")
    c.reset(p, np.random.default_rng(0))
    c.act(_observation(p, x0[None]))
    H, g, c0 = _quadratic_game(p, x0, 1.0)
    rng = np.random.default_rng(1)
    for _ in range(5):
        z = rng.uniform(-1, 1, len(g))
        n = len(g) // 2
        assert 0.5 * z @ H @ z + g @ z + c0 == pytest.approx(float(c.local.cost(z[:n], z[n:], c.last_theta[0])), rel=1e-12)


@pytest.mark.parametrize("tight", [False, True])
def test_known_saddle_point_is_bracketed_and_the_maximiser_found(tight):
    """Linear model, one robot, consistent weights with attack weight 5 at beta 0.2: J is
    strictly convex in u_s and strictly concave in u_a, the saddle point (s*, a*) is the
    stationary point of the quadratic (both inside their boxes) and J* = J(s*, a*).  DRMPC's
    guaranteed value gamma is at most J* (to the SQP's tolerance, 1e-8 of max(1, J)), the
    defence's true worst case V(s) = max_a J(s, a) (closed form: concave, interior) is at least
    J*, the reported ascent gap is at most the true gap V(s) - gamma (a lower bound), and the
    attack returned is the maximiser a*(s).  With a tight tolerance the defence approaches s*."""
    p = Problem(robots=1, costs=Costs(preset="consistent", attack_weight=5.0),
                attack=AttackSpec(model="linear", probability=0.2), timing=Timing(duration=1.0))
    x0 = np.array([0.3, -0.2, 0.1, 0.2])
    H, g, c0 = _quadratic_game(p, x0, 0.2)
    n = len(g) // 2
    assert np.linalg.eigvalsh(H[n:, n:])[-1] < 0 < np.linalg.eigvalsh(H[:n, :n])[0]   # convex-concave
    z = -np.linalg.solve(H, g)
    s_star, a_star = z[:n], z[n:]
    J_star = 0.5 * z @ H @ z + g @ z + c0
    assert np.all(np.abs(s_star) < np.tile(p.limits.defence_box, n // 2))
    assert np.all(np.abs(a_star) < np.tile(p.limits.attack_box, n // 2))
    opts = {"gap_rtol": 1e-9, "gap_tol": 1e-12, "refinements": 40} if tight else {}
    c = DRMPCController(model="linear", **opts)
    c.reset(p, np.random.default_rng(0))
    c.act(_observation(p, x0[None]))
    s, game = c.us[0].ravel(), c.last_games[0]
    Haa, ga, ca_ = _attack_value(H, g, c0, s)
    a_s = -np.linalg.solve(Haa, ga)                       # a*(s), interior
    V = 0.5 * a_s @ Haa @ a_s + ga @ a_s + ca_
    sqp_tol = 1e-8 * max(1.0, J_star)
    assert game.gamma <= J_star + sqp_tol and J_star <= V + 1e-12
    assert game.gap <= V - game.gamma + 1e-12              # the reported gap is a lower bound
    assert game.value == pytest.approx(V, rel=1e-9)        # the maximum was found
    # The returned attack is the maximiser, up to the tie rule (when nothing beats the scenarios
    # the first active one is returned: its cost is within TIE of the maximum, so it is within
    # sqrt(2 TIE V / curvature) of a*(s)).
    a_ret = c.ua[0].ravel()
    J_ret = 0.5 * a_ret @ Haa @ a_ret + ga @ a_ret + ca_
    assert J_ret >= V - TIE * max(1.0, V)
    curvature = -np.linalg.eigvalsh(Haa)[-1]
    np.testing.assert_allclose(a_ret, a_s, atol=max(1e-5, np.sqrt(2 * TIE * max(1.0, V) / curvature)))
    assert not c.history()["unconverged"][0, 0]
    if tight:
        assert V - J_star <= 1e-7 * J_star                 # the defence concedes J* (to 1e-7)
        np.testing.assert_allclose(s, s_star, atol=1e-3)


def test_multi_start_finds_the_maximiser_a_single_ascent_misses():
    """Paper weights, beta 1, linear model, one robot, a 3-step horizon: J(s, .) is indefinite
    in u_a (convex along the directions the state feels, concave along the last steps), so the
    maximum over the box has several local maximisers.  Its exact value comes from enumerating
    the 3^6 faces of the box.  From the corner opposite the maximiser one ascent stops at a
    local maximum (its gap would be reported small); ``ascent_starts`` random corners find the
    exact maximiser, and the controller's own solve reports V equal to the exact value."""
    p = Problem(robots=1, attack=AttackSpec(model="linear", probability=1.0), timing=Timing(horizon=0.15, duration=1.0))
    x0 = np.array([0.48, 0.43, -0.62, -0.34])
    s = np.array([-0.3, -0.45, 0.73, 1.15, -0.66, -0.24])
    H, g, c0 = _quadratic_game(p, x0, 1.0)
    values = {}
    for K in (0, 16):
        c = DRMPCController(model="linear", ascent_starts=K)
        c.reset(p, np.random.default_rng(0))
        c.act(_observation(p, x0[None]))
        box = c.box_a
        V, a_max = _box_qp_max(*_attack_value(H, g, c0, s), box)
        start = -np.sign(a_max) * box
        U, J, _ = c.game._ascent(c.game.attack_costs(c.last_theta[0]), s, start[:, None])
        values[K] = float(J.max())
        assert values[K] <= V + 1e-12                      # an ascent never exceeds the maximum
    assert values[0] < V - 1e-3 * V                        # a single ascent: a local maximum only
    assert values[16] == pytest.approx(V, rel=1e-12)       # the multi-start: the maximiser
    # The controller's own solve at its defence: the value it reports is the exact maximum.
    s_c, game = c.us[0].ravel(), c.last_games[0]
    V_c, _ = _box_qp_max(*_attack_value(H, g, c0, s_c), box)
    assert game.value == pytest.approx(V_c, rel=1e-12) and game.gap <= V_c - game.gamma + 1e-12


def test_unconverged_fraction_agrees_with_the_records():
    """Per-solve records give the summary: attacked solves are those of robots with beta_i > 0
    (here robot 0 only), unconverged = failed or gap above its tolerance, and the fraction
    and gap statistics are over attacked solves.  No refinements, so that both outcomes occur
    (measured: 90 % unconverged)."""
    p = Problem(robots=2, timing=Timing(duration=0.5), attack=AttackSpec(model="linear", probability=(1.0, 0.0)))
    c = make_controller("drmpc", refinements=0)
    traj = simulate(p, c, np.random.default_rng(3))
    assert traj.status == "ok"
    h, s = c.history(), c.summary()
    attacked = h["attacked"]
    assert attacked[:, 0].all() and not attacked[:, 1].any()
    unconverged = h["failed"] | ~(h["gap"] <= h["gap_tolerance"])
    assert np.array_equal(h["unconverged"][attacked], unconverged[attacked])
    assert np.isnan(h["gap"][:, 1]).all() and not h["unconverged"][:, 1].any()
    assert s["attacked_solves"] == attacked.sum() == p.timing.n_control
    assert s["unconverged_fraction"] == pytest.approx(unconverged[attacked].mean())
    assert 0 < s["unconverged_fraction"] < 1                 # both outcomes present
    assert s["ascent_gap_median"] == pytest.approx(np.median(h["gap"][attacked]))
    assert s["ascent_gap_max"] == pytest.approx(np.max(h["gap"][attacked]))
    # The tolerance, less the epigraph SQP's residual charged to the gap (at most
    # epigraph_fraction of it, or tol times the cost scale; the residual recorded per solve
    # bounds the last round's).
    full = c.settings.gap_tol + c.settings.gap_rtol * np.maximum(h["gamma"][attacked], 0.0)
    tol = h["gap_tolerance"][attacked]
    floor = (1 - c.settings.epigraph_fraction) * full - c.settings.tol * np.maximum(1.0, np.abs(h["gamma"][attacked]))
    assert np.all(tol <= full) and np.all(tol >= floor)
    assert np.all(tol >= full - h["epigraph_residual"][attacked] - 1e-15)


def test_random_starts_come_from_the_reset_generator():
    """Same generator seed: identical runs (bytes), whatever the global numpy RNG does; the
    ascent's starts are drawn from the generator given to reset."""
    p = Problem(robots=2, timing=Timing(duration=0.25), attack=AttackSpec(model="linear", probability=0.5))
    runs = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)
        c = make_controller("drmpc")
        traj = simulate(p, c, np.random.default_rng(11))
        runs.append((traj.u_s.tobytes(), c.history()["gap"].tobytes()))
    assert runs[0] == runs[1]
    c = make_controller("drmpc")
    c.reset(p, np.random.default_rng(5))
    assert c.game.rng is c.rng


def test_convexified_hessian_matches_the_full_eigendecomposition():
    """The SQP's convexification (only the eigenpairs below the floor, dsyevx) equals the
    construction with the full eigendecomposition: negative eigenvalues scaled by
    NEGATIVE_CURVATURE, all floored at 1e-8 ||H||_inf."""
    from solvers.drmpc.sqp import MIN_CURVATURE, NEGATIVE_CURVATURE, _convexify

    rng = np.random.default_rng(0)
    for k in range(20):
        X = rng.standard_normal((40, 40))
        w, V = np.linalg.eigh(X @ X.T)
        w[:3] = (-1.0, -0.1, 1e-12) if k % 2 else w[:3]
        H = (V * w) @ V.T if k % 2 else X + X.T
        w, V = np.linalg.eigh(H)
        floor = MIN_CURVATURE * max(np.abs(H).sum(axis=1).max(), 1.0)
        reference = (V * np.maximum(np.where(w < 0, NEGATIVE_CURVATURE * np.abs(w), w), floor)) @ V.T
        np.testing.assert_allclose(_convexify(H), reference, rtol=0, atol=1e-10 * np.abs(reference).max())
    pd = X @ X.T + np.eye(40)
    assert _convexify(pd) is pd


def test_sqp_warm_multipliers_reach_the_same_defence():
    """The epigraph SQP from warm scenario multipliers (those of a previous solve) and from
    none reach the same scenario maximum, to the SQP's stopping test (QP optimality residual
    1e-7 of the cost scale; measured 1.4e-8); the warm start is a start only."""
    p, c, loc, theta = _attacked_instance(2)
    N = c.N
    rng = np.random.default_rng(8)
    A = np.stack([c.box_a * rng.choice([-1.0, 1.0], 2 * N) for _ in range(4)])
    lb, ub = c.bounds_s[0][:2 * N], c.bounds_s[1][:2 * N]
    cold = loc.sqp.solve(np.zeros(2 * N), A, theta, lb, ub, max_iter=100, tol=1e-10)
    warm = loc.sqp.solve(np.zeros(2 * N), A, theta, lb, ub, max_iter=100, tol=1e-10, mu0=cold.mu)
    assert cold.ok and warm.ok and np.isclose(cold.mu.sum(), 1.0)
    assert warm.J.max() == pytest.approx(cold.J.max(), rel=1e-7)


def test_run_counters_do_not_carry_over_between_runs():
    """The QP solvers are cached per thread and shape; a run's summary must count its own
    fallbacks only, so that a cell's numbers do not depend on what its worker ran before."""
    p = Problem(robots=2, timing=Timing(duration=0.5), attack=AttackSpec(model="linear", probability=1.0))
    summaries = []
    for _ in range(3):
        c = make_controller("drmpc")
        simulate(p, c, np.random.default_rng(5))
        summaries.append(c.summary())
    for key in ("qp_fallbacks", "solver_failures", "attacked_solves", "unconverged_fraction"):
        assert summaries[0][key] == summaries[1][key] == summaries[2][key], key
