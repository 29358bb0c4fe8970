"""The costate critic (solvers/dslc.py, ``critic="costate"``): known answers of the reference
path (finite differences, the discounted discrete Riccati solution), policies, options, and the
compiled kernel against the reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from conftest import kernel_unavailable
from solvers.dslc import local_jacobian_t, slot_table
from solvers.registry import make_controller
from workbench import AttackSpec, Problem, Reference
from workbench.certificates.team import stacked
from workbench.controller import Observation
from workbench.errors import ConfigError
from workbench.policy import load_policy
from workbench.problem import Costs, Limits, Timing
from workbench.simulator import simulate

WIDE = Limits(defence_bound=(100, 100), attack_bound=(100, 100))


def _obs(problem, x, t=0.0, step=0):
    c = problem.coupling(t)
    return Observation(t, step, x, c.gather(x), problem.model_parameters(t), c, problem.beta)


def _controller(problem, name="dslc", seed=0, **opts):
    c = make_controller(name, critic="costate", **opts)
    c.reset(problem, np.random.default_rng(seed))
    return c


# ----------------------------------------------------------------------------- options
def test_costate_options_validated():
    with pytest.raises(ConfigError, match=r"critic: must be one of value, costate"):
        make_controller("dslc", critic="dhp")
    with pytest.raises(ConfigError, match="gamma"):
        make_controller("dslc", critic="costate", gamma=0.0)
    with pytest.raises(ConfigError, match="gamma"):
        make_controller("drhrl", critic="costate", gamma=1.5)
    for key in ("feature_scale", "init_scale"):
        with pytest.raises(ConfigError, match=key):
            make_controller("dslc", critic="costate", **{key: 0.0})
    with pytest.raises(ConfigError, match="critic_features: the costate critic takes tanh, linear"):
        make_controller("dslc", critic="costate", critic_features="quadratic")
    with pytest.raises(ConfigError, match="integrator"):
        make_controller("dslc", critic="costate", integrator="rk4")
    with pytest.raises(ConfigError, match="bias"):
        make_controller("dslc", critic="costate", bias=1)
    assert make_controller("dslc").settings.critic_features == "quadratic"
    assert make_controller("dslc", critic="costate").settings.critic_features == "tanh"
    f = make_controller("frozen", critic="costate", init_scale=0.5, feature_scale=1.5, bias=False)
    assert (f.critic, f.init_scale, f.feature_scale, f.bias) == ("costate", 0.5, 1.5, False)
    with pytest.raises(ConfigError, match="controller.frozen.gamma: unknown option"):
        make_controller("frozen", critic="costate", gamma=0.9)


def test_manifest_and_summary_record_the_critic():
    p = Problem(robots=2, timing=Timing(duration=0.2))
    c = make_controller("dslc", critic="costate", gamma=0.9, init_scale=0.3, bias=False)
    simulate(p, c, np.random.default_rng(0))
    m = c.manifest()
    assert (m["critic"], m["gamma"], m["feature_scale"], m["bias"], m["init_scale"]) == ("costate", 0.9, 2.0, False, 0.3)
    assert m["ignored"] == [] and "discount" in m["cost"]
    v = make_controller("dslc")
    v.reset(p, np.random.default_rng(0))
    assert v.manifest()["critic"] == "value" and set(v.manifest()["ignored"]) == {"gamma", "feature_scale", "bias"}
    assert np.isfinite(c.summary()["critic_td_rms"]) and c.summary()["learning_updates"] > 0


# ----------------------------------------------------------------------------- initial weights
def test_random_init_draws_weights_and_biases_in_range_in_the_documented_order():
    p = Problem(robots=3)
    n, h = p.neighbourhood_dim, 0.5
    c = _controller(p, init="random", init_scale=h, seed=4)
    rng = np.random.default_rng(4)
    want = [rng.uniform(-h, h, s) for s in ((3, n, n), (3, n), (3, n, 2), (3, 2), (3, n, 2), (3, 2))]
    for got, w in zip((c.Wc, c.bc, c.Ws, c.bs, c.Wa, c.ba), want):
        np.testing.assert_array_equal(got, w)
    d = _controller(p, name="drhrl", init="random", init_scale=h, seed=4)  # same critic and actor, no attacker
    for got, w in zip((d.Wc, d.bc, d.Ws, d.bs), want):
        np.testing.assert_array_equal(got, w)
    assert not d.Wa.any() and not d.ba.any()
    e = _controller(p, init="random", init_scale=h, seed=4, bias=False)
    assert not (e.bc.any() or e.bs.any() or e.ba.any()) and np.abs(e.Wc).max() <= h


@pytest.mark.parametrize("features", ["tanh", "linear"])
def test_certificate_start_is_twice_the_penalty_and_the_gain_near_the_origin(features):
    """lambda(z) ~ 2 S z with S = the terminal penalty's P on the own block, and u ~ K z with
    the certificate's gain: to first order in z (tanh(z/s) = z/s + O(z^3))."""
    p = Problem(robots=3, limits=WIDE)
    c = _controller(p, critic_features=features, actor_features=features, attacker_features=features)
    value = make_controller("dslc", actor_features="linear", attacker_features="linear")
    value.reset(p, np.random.default_rng(0))
    z = np.random.default_rng(1).normal(size=(3, p.neighbourhood_dim)) * 1e-4
    S = np.zeros((3, p.neighbourhood_dim, p.neighbourhood_dim))
    S[:, :4, :4] = c.P
    rel = 1e-7 if features == "tanh" else 1e-13   # third-order term of tanh at |z / s| ~ 1e-4
    np.testing.assert_allclose(c._costate(z), 2 * np.einsum("mab,mb->ma", S, z), rtol=rel, atol=0)
    obs = _obs(p, z[:, :4])
    obs = Observation(obs.t, 0, z[:, :4], z, obs.params, obs.coupling, obs.beta)
    np.testing.assert_allclose(c.attack_action(z), value.attack_action(z), rtol=rel, atol=1e-18)
    c.learn(False), value.learn(False)
    np.testing.assert_allclose(c.feedback(obs), value.feedback(obs), rtol=rel, atol=1e-18)


# ----------------------------------------------------------------------------- finite differences
def _team_step(c, x, u, coupling, params):
    """x^+ [M, NX] of the whole team with every input u [M, NU] held."""
    return c._costate_program(coupling.gather(x), u, params)[0]


def test_critic_target_jacobian_matches_finite_differences_of_the_prediction_step():
    """(dz_i^+/dz_i)' w for random w against central differences of the team's Euler step,
    inputs held, on a 5-robot paper-graph team (robots hearing two neighbours and robots heard
    by two): the blocks of z_i^+ that depend on states outside z_i drop out as documented.
    Central differences with h = 1e-6 on an O(1) smooth map: error ~1e-10; tolerance 1e-7."""
    p = Problem(robots=5, reference=Reference(kind="circle"))
    c = _controller(p, init="random", init_scale=0.3)
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.5, 0.5, (5, 4))
    u = rng.uniform(-0.5, 0.5, (5, 2))
    c0, par = c._at(0.0)
    c1 = c0
    z = c0.gather(x)
    _, A, _ = c._costate_program(z, u, par)
    w = rng.normal(size=(5, p.neighbourhood_dim))
    got = local_jacobian_t(A, w, c0, c1, slot_table(c0, c1))
    m, k = c0.neighbours.shape
    h = 1e-6
    members = np.concatenate([np.arange(m)[:, None], c0.neighbours], axis=1)
    ok = np.concatenate([np.ones((m, 1), bool), c0.mask], axis=1)
    for i in range(m):  # test loop over robots (the known answer, not a hot path)
        want = np.zeros(p.neighbourhood_dim)
        for sp in range(k + 1):
            if not ok[i, sp]:
                continue
            q = members[i, sp]
            for a in range(4):
                dx = np.zeros_like(x)
                dx[q, a] = h
                dz = (c1.gather(_team_step(c, x + dx, u, c0, par)) - c1.gather(_team_step(c, x - dx, u, c0, par)))[i] / (2 * h)
                want[4 * sp + a] = dz @ w[i]
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-7 * max(1.0, np.abs(want).max()))


@pytest.mark.parametrize("name", ["dslc", "drhrl"])
def test_input_gradients_match_finite_differences_of_the_one_step_hamiltonian(name):
    """H(u_s, u_a) = sum_i (u_s,i' R_s u_s,i - beta_i u_a,i' R_a u_a,i) + gamma sum_j lambda_j^+ .
    z_j^+(u_s + beta u_a), lambda^+ held: dH/du_s,i = 2 R_s u_s,i + gamma B_i' G_i^+ and
    dH/du_a,i = beta_i (gamma B_i' G_i^+ - 2 R_a u_a,i).  Boxes inactive.  The step is affine in
    u, so central differences are exact up to rounding (tolerance 1e-8)."""
    p = Problem(robots=4, limits=WIDE, attack=AttackSpec(probability=(0.2, 0.5, 0.9, 0.4)),
                reference=Reference(kind="circle"))
    c = _controller(p, name=name, init="random", init_scale=0.4, gamma=0.9)
    x = np.random.default_rng(3).uniform(-0.5, 0.5, (4, 4))
    c0, par = c._at(0.0)
    c1, par1 = c._at(c.T)
    o = c.costate_terms(x, c0, par, c1, par1, last=False)
    lam, beta = o["lam_next"], p.beta
    us, ua = o["us"], o.get("ua", np.zeros_like(o["us"]))

    def H(us, ua):
        u = us + beta[:, None] * ua if name == "dslc" else us
        zn = c1.gather(_team_step(c, x, u, c0, par))
        cost = np.sum((us @ c.R_s) * us) - (np.sum(beta * np.sum((ua @ c.R_a) * ua, axis=1)) if name == "dslc" else 0)
        return cost + c.gamma * np.sum(lam * zn)

    h = 1e-5
    for which, key in ((0, "dH_s"), (1, "dH_a")):
        if key not in o:
            continue
        fd = np.zeros_like(us)
        for i in range(4):
            for a in range(2):
                d = np.zeros_like(us)
                d[i, a] = h
                args_p, args_m = [us, ua], [us, ua]
                args_p[which], args_m[which] = args_p[which] + d, args_m[which] - d
                fd[i, a] = (H(*args_p) - H(*args_m)) / (2 * h)
        np.testing.assert_allclose(o[key], fd, rtol=1e-8, atol=1e-8)


# ----------------------------------------------------------------------------- Riccati fixed point
def _riccati_case(name, beta=0.5, gamma=0.9):
    """The 2-robot linearised problem and its discounted discrete Riccati solution: team
    x = [x_0, x_1], x^+ = A_d x + B_d v with A_d = I + T A, B_d = T B (the Euler step of the
    linear prediction), per-step cost x' Q_team x + v' R v, discount gamma.  DRHRL: v = u_s,
    R = R_s; DSLC: v = [u_s, u_a], B = [B, beta B], R = diag(R_s, -beta R_a) (the expected game)."""
    p = Problem(robots=2, costs=Costs(preset="consistent"), limits=WIDE, attack=AttackSpec(probability=beta))
    A_n, B = p.linearise(0.0)
    A, Bg = stacked(A_n, B, p.coupling(0.0))
    T = p.timing.step
    Ad, Bd = np.eye(8) + T * A, T * Bg
    perm = [np.eye(8), np.eye(8)[np.r_[4:8, 0:4]]]                  # z_i = perm_i x
    Qs = [P_.T @ p.Q @ P_ for P_ in perm]                             # robot i's state cost in team coordinates
    Rs = np.kron(np.eye(2), p.costs.R_s)
    if name == "dslc":
        Bv = np.hstack([Bd, beta * Bd])
        R = np.block([[Rs, np.zeros((4, 4))], [np.zeros((4, 4)), -beta * np.kron(np.eye(2), p.costs.R_a)]])
    else:
        Bv, R = Bd, Rs
    Qt = sum(Qs)
    P = solve_discrete_are(np.sqrt(gamma) * Ad, np.sqrt(gamma) * Bv, Qt, R)
    K = -np.linalg.solve(R + gamma * Bv.T @ P @ Bv, gamma * Bv.T @ P @ Ad)   # v = K x
    Acl = Ad + Bv @ K
    # each robot's own costate l_i = M_i x: M_i = 2 Q_i + gamma A_d' M_i A_cl (DHP, du/dz not propagated)
    Ms = [np.linalg.solve(np.eye(64) - gamma * np.kron(Acl.T, Ad.T), (2 * Qi).reshape(-1, order="F")).reshape(8, 8, order="F")
          for Qi in Qs]
    return p, perm, P, K, Ms


def _set_fixed_point(c, perm, K, Ms):
    for i in range(2):
        c.Wc[i] = (perm[i] @ Ms[i] @ perm[i].T).T                      # lambda_i(z) = z' W_c = perm M_i perm' z
        c.Ws[i] = (K[2 * i:2 * i + 2] @ perm[i].T).T                 # u_s,i = K_i x = K_i perm' z
        if c.attacker:
            c.Wa[i] = (K[4 + 2 * i:4 + 2 * i + 2] @ perm[i].T).T
    c.bc[:] = c.bs[:] = c.ba[:] = 0.0


@pytest.mark.parametrize("name", ["drhrl", "dslc"])
def test_discounted_riccati_solution_is_the_costate_fixed_point(name):
    """On the linearised 2-robot problem (linear prediction and features, terminal = critic,
    gamma < 1, no box active) the robots' costates sum to 2 P x (P the discounted DARE with
    sqrt(gamma)-scaled A, B) and the weights of (2 P-split critic, Riccati gain) do not move
    under a learning pass from any state: every critic error and input gradient vanishes.
    Tolerance: rounding of O(10) weights through 20 steps (1e-9 relative)."""
    p, perm, P, K, Ms = _riccati_case(name)
    np.testing.assert_allclose(Ms[0] + Ms[1], 2 * P, rtol=1e-9, atol=1e-9 * np.abs(P).max())
    c = _controller(p, name=name, critic_features="linear", actor_features="linear", attacker_features="linear",
                    prediction="linear", terminal="critic", gamma=0.9, eta_c=0.5, eta_s=0.5, eta_a=0.5)
    _set_fixed_point(c, perm, K, Ms)
    W0 = [w.copy() for w in c._current()]
    rng = np.random.default_rng(0)
    for _ in range(3):
        c.learning_pass(0.0, rng.uniform(-1, 1, (2, 4)))
    for w0, w in zip(W0, c._current()):
        np.testing.assert_allclose(w, w0, rtol=0, atol=1e-9 * max(1.0, np.abs(w0).max()))
    assert c.last_td_rms < 1e-9
    # and a perturbed critic is not a fixed point (the check can fail)
    c.Wc[0] *= 1.1
    c.learning_pass(0.0, rng.uniform(-1, 1, (2, 4)))
    assert c.last_td_rms > 1e-3


@pytest.mark.slow
def test_costate_learning_converges_to_the_discounted_riccati_solution():
    """From the certificate start DRHRL's costate learner approaches 2 P x: the relative error of
    the team costate sum falls below a fifth of its start over passes from random states."""
    p, perm, P, K, Ms = _riccati_case("drhrl")
    c = _controller(p, name="drhrl", critic_features="linear", actor_features="linear", prediction="linear",
                    terminal="critic", gamma=0.9, eta_c=0.05, eta_s=0.05)

    def err():
        M = sum(perm[i].T @ c.Wc[i].T @ perm[i] for i in range(2))
        return np.linalg.norm(M - 2 * P) / np.linalg.norm(2 * P)

    rng = np.random.default_rng(0)
    start = err()
    for _ in range(1500):
        c.learning_pass(0.0, rng.uniform(-1, 1, (2, 4)))
    assert err() < 0.2 * start, (start, err())


# ----------------------------------------------------------------------------- policies
def test_costate_policy_round_trip_and_deploys_on_100_robots(tmp_path):
    p = Problem(robots=2, timing=Timing(duration=0.5))
    c = make_controller("dslc", critic="costate", init="random", init_scale=0.2)
    simulate(p, c, np.random.default_rng(0))
    path = tmp_path / "pol.npz"
    c.save(path)
    data = load_policy(path)
    assert data.critic_kind == "costate" and data.feature_scale == 2.0
    np.testing.assert_array_equal(data.critic, c.Wc)
    np.testing.assert_array_equal(data.actor_bias, c.bs)
    d = make_controller("dslc", critic="costate", policy=str(path), learn=False)
    big = Problem(robots=100, timing=Timing(duration=0.2))
    x = np.random.default_rng(1).uniform(-0.3, 0.3, (100, 4))
    d.reset(big, np.random.default_rng(0))
    u = d.act(_obs(big, x))
    idx = data.robot_map(100)
    z = big.coupling(0.0).gather(x)
    want = np.clip(np.einsum("mf,mfk->mk", np.tanh(z / 2.0), data.actor[idx]) + data.actor_bias[idx],
                   -big.limits.defence_box, big.limits.defence_box)
    np.testing.assert_allclose(u, want, rtol=1e-13, atol=1e-13)   # the compiled act: tanh to an ulp or two
    with pytest.raises(ConfigError, match="costate critic"):
        make_controller("dslc", policy=str(path))
    with pytest.raises(ConfigError, match="feature_scale"):
        make_controller("dslc", critic="costate", feature_scale=1.0, policy=str(path))
    # a value policy (no critic_kind member) still reads as a value critic
    v = make_controller("drhrl")
    v.reset(p, np.random.default_rng(0))
    v.save(tmp_path / "value.npz")
    old = load_policy(tmp_path / "value.npz")
    assert old.critic_kind == "value" and old.critic_bias.shape == (2, 0) and not old.actor_bias.any()
    with pytest.raises(ConfigError, match="value critic"):
        make_controller("drhrl", critic="costate", policy=str(tmp_path / "value.npz"))


def test_learned_attack_replays_a_costate_attacker_with_its_bias(tmp_path):
    from workbench.attacks import LearnedAttack

    p = Problem(robots=3)
    c = _controller(p, init="random", init_scale=0.3)
    path = tmp_path / "a.npz"
    c.save(path)
    att = LearnedAttack(load_policy(path))
    att.reset(p, np.random.default_rng(0))
    z = np.random.default_rng(1).uniform(-0.4, 0.4, (3, p.neighbourhood_dim))
    want = np.einsum("mf,mfk->mk", np.tanh(z / 2.0), c.Wa) + c.ba
    np.testing.assert_allclose(att(0.0, z[:, :4], z), want, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("init", ["certificate", "random"])
def test_frozen_costate_equals_dslc_without_learning(init):
    p = Problem(robots=3, timing=Timing(duration=1.0))
    runs = []
    for name, opts in (("frozen", {}), ("dslc", {"learn": False})):
        c = make_controller(name, critic="costate", init=init, init_scale=0.3, **opts)
        runs.append(simulate(p, c, np.random.default_rng(5)))
    np.testing.assert_array_equal(runs[0].u_s, runs[1].u_s)


def test_drift_includes_biases_and_nonfinite_weights_mark_the_run_diverged():
    p = Problem(robots=2, timing=Timing(duration=0.3))
    c = make_controller("dslc", critic="costate", init="zeros", eta_c=0.0, eta_s=0.0, eta_a=0.0)
    simulate(p, c, np.random.default_rng(0))
    assert c.drift() == {"drift_actor": 0.0, "drift_critic": 0.0, "drift_attacker": 0.0}
    c = make_controller("drhrl", critic="costate", init="zeros", eta_c=0.0)
    simulate(p, c, np.random.default_rng(0))
    assert c.drift()["drift_actor"] == 1.0 and c.drift()["drift_critic"] == 0.0   # from zero, any change is the whole norm
    c = make_controller("dslc", critic="costate", init="random")
    c.reset(p, np.random.default_rng(0))
    c.bc[1, 0] = np.nan
    c._check_finite()
    assert c.learner_nonfinite == 1 and not c.weights_finite()
    tr_c = make_controller("dslc", critic="costate", init="random", eta_c=1e200, eta_s=1e200, eta_a=1e200)
    with np.errstate(all="ignore"):
        tr = simulate(p, tr_c, np.random.default_rng(0))
    assert tr.status == "diverged" and tr_c.learner_nonfinite >= 1


# ----------------------------------------------------------------------------- compiled kernel
def _kernel_or_skip(problem):
    from solvers import dslc_kernel

    try:
        dslc_kernel.kernel_for(problem.model)
    except dslc_kernel.KernelUnavailable as exc:
        kernel_unavailable(str(exc))


def _team(m):
    beta = tuple(np.round(np.linspace(0.1, 0.9, m), 3))
    return Problem(robots=m, attack=AttackSpec(probability=beta), reference=Reference(kind="circle"))


def _passes(name, terminal, problem, kernel, build=None, **opts):
    c = make_controller(name, critic="costate", init="random", init_scale=0.3, terminal=terminal, eta_c=0.4,
                        eta_s=0.2, eta_a=0.2, kernel=kernel, retries=1, **opts)
    c.reset(problem, np.random.default_rng(1))
    assert c.kernel_used == kernel
    if build is not None:
        from solvers import dslc_kernel

        name_, source, libs = build
        c._kernel = dslc_kernel.Kernel(dslc_kernel.compile_library(source, libs=libs), name_)
    x0 = np.random.default_rng(2).uniform(-0.6, 0.6, (problem.robots, 4))
    for t0 in (0.0, 0.05, 0.1):   # three windows, weights carried over
        c.learning_pass(t0, x0)
    return [*c._current(), c.last_td_rms, c.last_pass_xmax]


COSTATE_CONFIGS = [("dslc", "penalty", {}), ("drhrl", "penalty", {}), ("dslc", "critic", {}),
                   ("drhrl", "critic", {}),
                   ("dslc", "penalty", {"bias": False, "attacker_features": "linear", "critic_features": "linear"})]


@pytest.mark.parametrize("robots", [2, 6])
@pytest.mark.parametrize("name, terminal, opts", COSTATE_CONFIGS)
def test_costate_kernel_equals_reference(name, terminal, opts, robots):
    """The compiled costate pass computes the reference's: weights, biases, critic error and the
    retry bound agree to 1e-12 relative after three windows (measured: <= 1e-15) on a circle
    reference with per-robot beta.  What separates them is floating-point reassociation (the
    scatter-adds, the slot sums of the Jacobian transpose) and the last bits of sin, cos and tanh
    (libmvec against numpy's own SIMD functions): a few ulp, amplified by 60 steps of O(1) gains."""
    p = _team(robots)
    _kernel_or_skip(p)
    want = _passes(name, terminal, p, "reference", **opts)
    got = _passes(name, terminal, p, "c", **opts)
    for a, b in zip(want, got):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(a).max()))


def test_costate_kernel_builds_agree():
    """Every build of the fallback ladder (block model with and without libmvec, CasADi's code
    robot by robot, baseline ISA) ties to the reference at 1e-12 on a 5-robot team (a block of 8
    partly filled, robots with two neighbours)."""
    from solvers import dslc_kernel

    p = _team(5)
    _kernel_or_skip(p)
    want = _passes("dslc", "penalty", p, "reference")
    tried = 0
    for build in dslc_kernel._variants(p.model):
        try:
            got = _passes("dslc", "penalty", p, "c", build=build)
        except (dslc_kernel.KernelUnavailable, OSError) as exc:   # e.g. no libmvec here
            assert "libmvec" in build[0], exc
            continue
        tried += 1
        for a, b in zip(want, got):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(a).max()), err_msg=build[0])
    assert tried >= 3


def test_costate_kernel_runs_a_closed_loop_like_the_reference():
    """A 2 s closed loop on 4 robots: the applied inputs of the kernel and the reference agree
    to 1e-9 (40 windows of learning feed back into the plant; the per-window agreement is
    ~1e-15, the closed loop amplifies it mildly)."""
    p = Problem(robots=4, attack=AttackSpec(probability=0.5), timing=Timing(duration=2.0))
    _kernel_or_skip(p)
    out = []
    for kernel in ("reference", "c"):
        c = make_controller("dslc", critic="costate", kernel=kernel)
        out.append(simulate(p, c, np.random.default_rng(3)))
        assert c.kernel_used == kernel
    np.testing.assert_allclose(out[1].u_s, out[0].u_s, rtol=0, atol=1e-9)


@pytest.mark.parametrize("robots", [3, 13])
def test_costate_kernel_act_equals_reference(robots):
    """The compiled deployment act (u_s and J = sum_i 1/2 z' lambda_i(z)) against the reference:
    1e-13 (one tanh per feature, libmvec against numpy, then sums of 8 terms)."""
    p = _team(robots)
    _kernel_or_skip(p)
    x = np.random.default_rng(4).uniform(-0.7, 0.7, (robots, 4))
    out = []
    for kernel in ("reference", "c"):
        c = make_controller("dslc", critic="costate", kernel=kernel, init="random", init_scale=0.5, learn=False)
        c.reset(p, np.random.default_rng(1))
        out.append((c.act(_obs(p, x)), c.J_history[-1][1]))
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=1e-13, atol=1e-13)
    assert out[1][1] == pytest.approx(out[0][1], rel=1e-13)


# ----------------------------------------------------------------------------- retry rule and CLI
def test_retry_rule_counts_for_the_costate_learner():
    p = Problem(robots=2, timing=Timing(duration=0.2))
    c = make_controller("drhrl", critic="costate", retries=2, retry_bound=1e-6)
    simulate(p, c, np.random.default_rng(0))
    s = c.summary()
    assert s["learning_retries"] == 2 * s["retries_exhausted"] > 0


def test_cli_critic_flag(tmp_path, capsys):
    import json

    from studies.cli import main

    for cmd in (["run", "--controller", "lqr"], ["run", "--controller", "drmpc"]):
        assert main([*cmd, "--critic", "costate", "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: --critic:") and len(err.splitlines()) == 1
    assert main(["run", "--controller", "dslc", "--critic", "dhp", "--out", str(tmp_path / "y")]) == 2
    assert "critic: must be one of value, costate" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert main(["sweep", "--controllers", "lqr", "--critic", "costate", "--out", str(tmp_path / "s")]) == 2
    assert "--critic" in capsys.readouterr().err
    out = tmp_path / "r"
    assert main(["run", "--controller", "frozen", "--critic", "costate", "--duration", "0.3", "--no-plot", "--quiet",
                 "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["controller_options"] == {"critic": "costate"}
    assert manifest["controller_manifest"]["critic"] == "costate"
    import pandas as pd

    assert pd.read_csv(out / "metrics.csv")["critic"].tolist() == ["costate"]
    pol = tmp_path / "p.npz"
    assert main(["train", "--controller", "drhrl", "--critic", "costate", "--duration", "0.3", "--quiet",
                 "--out", str(pol)]) == 0
    assert load_policy(pol).critic_kind == "costate"
    assert main(["run", "--controller", "drhrl", "--critic", "costate", "--policy", str(pol), "--no-learn",
                 "--robots", "7", "--duration", "0.3", "--no-plot", "--quiet", "--out", str(tmp_path / "d")]) == 0
