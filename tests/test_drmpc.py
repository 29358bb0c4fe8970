"""Tests of the DRMPC back-end (solvers/drmpc.py): LQR agreement, saddle-point property,
closed-loop convergence, attacked runs and solver-failure handling."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.drmpc import DRMPCController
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
    c = DRMPCController(method="exchange", gap_tol=1e-8, best_responses=60)
    c.reset(p, np.random.default_rng(0))
    x = np.array([[0.2, -0.1, 0.1, 0.1], [-0.1, 0.2, -0.1, 0.05]])
    c.act(_observation(p, x))
    rng = np.random.default_rng(1)
    tol = 1e-6
    assert c.summary()["saddle_gap_max"] <= 1e-8
    assert c.summary()["saddle_unconverged"] == 0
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
    p = Problem(robots=robots, timing=Timing(duration=5.0))
    c = make_controller("drmpc")
    traj = simulate(p, c, np.random.default_rng(3))
    assert traj.status == "ok"
    assert np.abs(traj.x[0]).max() > 0.1
    assert np.abs(traj.x[-1]).max() < 0.02
    s = c.summary()
    assert s["solver_failures"] == 0 and s["saddle_gap_max"] == 0.0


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
    assert np.isfinite(s["saddle_gap_max"]) and s["saddle_gap_max"] >= 0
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


def test_options_validated():
    with pytest.raises(ConfigError, match="controller.drmpc.bogus"):
        make_controller("drmpc", bogus=1)
    with pytest.raises(ConfigError, match="controller.drmpc.rounds"):
        make_controller("drmpc", rounds=0)
    with pytest.raises(ConfigError, match="controller.drmpc.model"):
        make_controller("drmpc", model="quadratic")
    with pytest.raises(ConfigError, match="controller.drmpc.method"):
        make_controller("drmpc", method="kkt")
    with pytest.raises(ConfigError, match="controller.drmpc.solver"):
        make_controller("drmpc", solver="fmincon")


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
    assert np.isfinite(s["saddle_gap_max"]) and np.all(c.history()["gap"] >= 0)
    loc, N = c.local, p.timing.horizon_steps
    box_s, box_a = np.tile(p.limits.defence_box, N), np.tile(p.limits.attack_box, N)
    rng = np.random.default_rng(2)
    for i in range(2):
        game, theta, u_s = c.last_games[i], c.last_theta[i], c.us[i].ravel()
        gap = float(c.history()["gap"][-1, i])
        value = float(loc.cost(u_s, game["attack"], theta))
        gamma = max(float(loc.cost(u_s, a, theta)) for a in game["scenarios"])
        assert value == pytest.approx(game["value"], abs=1e-9) and value - gamma == pytest.approx(gap, abs=1e-9)
        fixed = [c.ua[i].ravel(), -c.ua[i].ravel(), np.zeros(2 * N)] + [box_a * rng.choice([-1.0, 1.0], 2 * N) for _ in range(3)]
        for a_f in fixed:
            sol = loc.defence(x0=np.zeros(6 * N), p=np.r_[theta, a_f], lbx=np.r_[-box_s, np.full(4 * N, -np.inf)],
                              ubx=np.r_[box_s, np.full(4 * N, np.inf)], lbg=0.0, ubg=0.0)
            s_f = np.asarray(sol["x"]).ravel()[:2 * N]
            worst_f = max(float(loc.cost(s_f, a, theta)) for a in [a_f, *game["scenarios"]])
            assert value <= worst_f + gap + 1e-6
