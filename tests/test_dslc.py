"""DSLC / DRHRL learner (solvers/dslc.py): known answers and stated properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import kernel_unavailable
from scipy.linalg import solve_continuous_are

from solvers.dslc import BatchProgram, _programs, neighbour_sum
from solvers.lqr import stacked_linearisation
from solvers.registry import make_controller
from workbench import AttackSpec, Problem, Reference, features
from workbench.attacks import LearnedAttack, draw_activation
from workbench.controller import Observation
from workbench.errors import ConfigError
from workbench.policy import load_policy
from workbench.problem import Costs, Limits, Timing
from workbench.simulator import simulate


def _obs(problem, x, t=0.0, step=0):
    c = problem.coupling(t)
    return Observation(t, step, x, c.gather(x), problem.model_parameters(t), c, problem.beta)


def _second_half_jc(traj, problem):
    """J_c = int |x|^2 + 0.5 |u|^2 over the second half of the run (left rectangle rule)."""
    k0 = len(traj.u_s) // 2
    dt = np.diff(traj.t)[k0:]
    u = traj.applied_input[k0:]
    return float(np.sum((np.sum(traj.x[k0:-1] ** 2, axis=(1, 2)) + 0.5 * np.sum(u**2, axis=(1, 2))) * dt))


# ----------------------------------------------------------------------------- options
def test_options_validated_and_registry_variants():
    assert make_controller("drhrl").attacker is False and make_controller("drhrl").name == "drhrl"
    assert make_controller("dslc").attacker is True
    with pytest.raises(ConfigError, match="eta_c"):
        make_controller("dslc", eta_c=-1.0)
    with pytest.raises(ConfigError, match="iterations"):
        make_controller("dslc", iterations=0)
    with pytest.raises(ConfigError, match="unknown option"):
        make_controller("dslc", learning_rate=0.1)
    with pytest.raises(ConfigError, match="policy"):
        make_controller("dslc", policy="/nonexistent/policy.npz")


def test_batch_program_replays_casadi_model_exactly(rng):
    p = Problem(robots=5, reference=Reference(kind="circle"))
    xdot_prog, both = _programs(p.model)
    x_n = rng.normal(size=(5, p.neighbourhood_dim))
    u = rng.normal(size=(5, 2))
    params = p.model_parameters(0.0)
    np.testing.assert_array_equal(xdot_prog(x_n, u, params)[0], p.model.xdot(x_n, u, params))
    xd, g = both(x_n, u, params)
    np.testing.assert_array_equal(g.reshape(5, 2, 4).transpose(0, 2, 1), p.model.g(x_n, params))
    assert isinstance(xdot_prog, BatchProgram)


def test_critic_gradient_matches_features_module(rng):
    p = Problem(robots=4)
    c = make_controller("dslc", init="random")
    c.reset(p, rng)
    x_n = rng.normal(size=(4, p.neighbourhood_dim))
    np.testing.assert_allclose(c._critic_gradient(x_n), features.value_gradient("quadratic", c.Wc, x_n), atol=1e-13)


# ----------------------------------------------------------------------------- batched == per robot
def _reference_pass(ctrl, problem, x0, t0):
    """One learning pass written robot by robot (loops everywhere), Euler prediction, penalty terminal."""
    m, n, T, N = problem.robots, problem.neighbourhood_dim, ctrl.T, ctrl.N
    model = problem.model
    Wc, Ws, Wa = ctrl.Wc.copy(), ctrl.Ws.copy(), ctrl.Wa.copy()
    Q, Rs, Ra, P, beta = problem.Q, problem.costs.R_s, problem.costs.R_a, ctrl.P, problem.beta
    bs, ba = problem.limits.defence_box, problem.limits.attack_box
    x = np.array(x0, float)

    def neighbourhood(x, cp, i):
        parts = [x[i]]
        for s in range(cp.slots):
            parts.append(x[cp.neighbours[i, s]] if cp.mask[i, s] else np.zeros(4))
        return np.concatenate(parts)

    for k in range(N):
        t = t0 + k * T
        cp, params = problem.coupling(t), problem.model_parameters(t)
        xn = [neighbourhood(x, cp, i) for i in range(m)]
        x_next, store = np.zeros_like(x), []
        for i in range(m):
            ps = features.evaluate(ctrl.actor_features, xn[i][None])[0]
            pa = features.evaluate(ctrl.attacker_features, xn[i][None])[0]
            us_raw, ua_raw = ps @ Ws[i], pa @ Wa[i]
            us, ua = np.clip(us_raw, -bs, bs), np.clip(ua_raw, -ba, ba)
            u = us + beta[i] * ua
            x_next[i] = x[i] + T * np.asarray(model.dynamics(xn[i], u, params[i])).ravel()
            g = np.asarray(model.input_matrix(xn[i], params[i]))
            store.append((ps, pa, us_raw, ua_raw, us, ua, g))
        cpn = problem.coupling(t + T)
        xn_next = [neighbourhood(x_next, cpn, i) for i in range(m)]
        for i in range(m):
            ps, pa, us_raw, ua_raw, us, ua, g = store[i]
            rho = 0.5 * T * (xn[i] @ Q @ xn[i] + xn_next[i] @ Q @ xn_next[i]) + T * (us @ Rs @ us - beta[i] * ua @ Ra @ ua)
            phi = features.evaluate("quadratic", xn[i][None])[0]
            if k == N - 1:
                sigma, rho = -phi, rho + x_next[i] @ P[i] @ x_next[i]
            else:
                sigma = features.evaluate("quadratic", xn_next[i][None])[0] - phi
            zeta = rho + sigma @ Wc[i]
            Wc[i] = Wc[i] - ctrl.eta_c * sigma * zeta / (1 + sigma @ sigma) ** 2
        grads = [2 * features.quadratic_matrix(Wc[j][None], n)[0] @ xn[j] for j in range(m)]
        for i in range(m):
            ps, pa, us_raw, ua_raw, us, ua, g = store[i]
            G = np.zeros(4)
            for j in range(m):  # every robot j whose x_{N_j} holds x_i (j = i: own slot)
                if j == i:
                    G += grads[j][:4]
                for s in range(cp.slots):
                    if cp.mask[j, s] and cp.neighbours[j, s] == i:
                        G += grads[j][4 * (s + 1):4 * (s + 2)]
            ts = np.clip(-0.5 * np.linalg.solve(Rs, g.T @ G), -bs, bs)
            ta = np.clip(0.5 * np.linalg.solve(Ra, g.T @ G), -ba, ba)
            Ws[i] = Ws[i] + ctrl.eta_s * np.outer(ps, ts - us_raw)
            Wa[i] = Wa[i] + ctrl.eta_a * np.outer(pa, ta - ua_raw)
        x = x_next
    return Wc, Ws, Wa


@pytest.mark.parametrize("kernel", ["numpy", "auto"])
def test_batched_learning_equals_per_robot_reference(rng, kernel):
    # Paper graph with 4 robots: robot 1 is in N_0 and N_2, so the scatter has two entries.
    p = Problem(robots=4, attack=AttackSpec(probability=(0.1, 0.5, 0.9, 0.3)), reference=Reference(kind="circle"))
    ctrl = make_controller("dslc", init="random", eta_c=0.3, eta_s=0.2, eta_a=0.2, kernel=kernel)
    ctrl.reset(p, rng)
    x0 = rng.uniform(-0.6, 0.6, (4, 4))
    expected = _reference_pass(ctrl, p, x0, 0.0)
    ctrl.learning_pass(0.0, x0)
    for got, want in zip((ctrl.Wc, ctrl.Ws, ctrl.Wa), expected):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_neighbour_sum_counts_every_robot_that_hears_i():
    p = Problem(robots=4)  # N_0 = {1}, N_1 = {0}, N_2 = {1}, N_3 = {2}
    c = p.coupling(0.0)
    grad = np.arange(4 * 8, dtype=float).reshape(4, 8)
    G = neighbour_sum(grad, c)
    np.testing.assert_array_equal(G[1], grad[1, :4] + grad[0, 4:] + grad[2, 4:])
    np.testing.assert_array_equal(G[3], grad[3, :4])


# ----------------------------------------------------------------------------- known answer
@pytest.mark.parametrize("variant", ["drhrl", "dslc"])
def test_critic_converges_near_riccati_value(variant):
    """Linearised 2-robot line problem, large boxes (clipping inactive), linear policies,
    bootstrapped terminal (infinite-horizon integral RL).  Compared quantity: the team value
    J_1 + J_2 as a quadratic form x' S x in x = [x_1, x_2]; the known answer is the central
    Riccati P of A'P + PA + sum_i Q_i - P B (R_s^-1 - beta R_a^-1) B' P = 0 (DSLC, the game with
    the expected attack) or with beta = 0 (DRHRL, LQR), sum_i Q_i = 2 I_8.  Tolerance: relative
    Frobenius error below 20 % after 900 passes from random states (the certificate start is
    ~ 160 % off; 1500 passes reach ~ 9 %)."""
    beta = 0.5
    attacker = variant == "dslc"
    p = Problem(robots=2, costs=Costs(preset="consistent"), limits=Limits(defence_bound=(100, 100), attack_bound=(100, 100)),
                attack=AttackSpec(probability=beta))
    c = make_controller(variant, eta_c=10.0, eta_s=0.05, eta_a=0.05, actor_features="linear", attacker_features="linear",
                        prediction="linear", terminal="critic", init="certificate")
    rng = np.random.default_rng(0)
    c.reset(p, rng)
    A_n, B = p.linearise(0.0)
    A, Bg = stacked_linearisation(A_n, B, p.coupling(0.0))
    S_inv = np.linalg.inv(p.costs.R_s) - (beta * np.linalg.inv(p.costs.R_a) if attacker else 0.0)
    P_star = solve_continuous_are(A, Bg, 2 * np.eye(8), np.kron(np.eye(2), np.linalg.inv(S_inv)))
    back = np.r_[4:8, 0:4]  # x_N of robot 1 is [x_2, x_1]

    def team_value():
        S = features.quadratic_matrix(c.Wc, 8)
        return S[0] + S[1][np.ix_(back, back)]

    start = np.linalg.norm(team_value() - P_star) / np.linalg.norm(P_star)
    for _ in range(900):
        c.learning_pass(0.0, rng.uniform(-0.5, 0.5, (2, 4)))
    err = np.linalg.norm(team_value() - P_star) / np.linalg.norm(P_star)
    assert err < 0.2 and err < start, (start, err)


# ----------------------------------------------------------------------------- closed loop
def _problem(m=2, beta=0.5, duration=20.0, attack="linear", **kw):
    return Problem(robots=m, attack=AttackSpec(model=attack, probability=beta), timing=Timing(duration=duration), **kw)


def test_learning_lowers_running_cost_second_half():
    """beta = 0.5 against the paper's linear attacker: J_c over t in [10, 20] s with learning
    is below that of the frozen initial (lqr) weights, same initial state and activations.
    (Measured: 6.5e-8 vs 1.25e-7; the state-proportional attack has died out by then, so both
    are small.  Against the bounded signal attack learning does not lower it: 3.3670 vs 3.3661.)"""
    p = _problem()
    rng = np.random.default_rng(3)
    q0 = p.initial_state(rng)
    act = draw_activation(rng, p.beta, p.timing.n_control)
    jc = {}
    for learn in (True, False):
        c = make_controller("dslc", learn=learn)
        traj = simulate(p, c, np.random.default_rng(4), initial_state=q0, activation=act)
        assert traj.status == "ok"
        jc[learn] = _second_half_jc(traj, p)
    assert jc[True] < jc[False], jc


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A DSLC policy trained on the 2-robot formation at beta = 0.5 (5 s of online learning)."""
    p = _problem(duration=5.0)
    c = make_controller("dslc")
    traj = simulate(p, c, np.random.default_rng(1))
    assert traj.status == "ok"
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    c.save(path)
    return c, p, path


def test_save_then_load_gives_identical_actions(trained, rng):
    c, p, path = trained
    x = rng.uniform(-0.5, 0.5, (2, 4))
    c.learn(False)
    u_trained = c.act(_obs(p, x))
    d = make_controller("dslc", policy=str(path), learn=False)
    d.reset(p, np.random.default_rng(0))
    np.testing.assert_array_equal(d.act(_obs(p, x)), u_trained)
    e = make_controller("dslc", learn=False)
    e.reset(p, np.random.default_rng(0))
    e.load(path)
    np.testing.assert_array_equal(e.act(_obs(p, x)), u_trained)
    data = load_policy(path)
    assert data.controller == "dslc" and data.task == "formation" and data.neighbourhood == 8
    np.testing.assert_array_equal(data.beta, [0.5, 0.5])
    # The exported attacker, replayed by the attack model, equals the controller's attacker (to
    # rounding: the two evaluate the same features and weights in different orders, 1 ulp apart)
    att = LearnedAttack(data)
    att.reset(p, np.random.default_rng(0))
    x_n = p.coupling(0.0).gather(x)
    np.testing.assert_allclose(np.clip(att(0.0, x, x_n), -p.limits.attack_box, p.limits.attack_box),
                               c.attack_action(x_n), rtol=1e-14, atol=1e-15)


def test_feature_mismatch_is_a_config_error(trained):
    _, _, path = trained
    with pytest.raises(ConfigError, match="actor_features"):
        make_controller("dslc", policy=str(path), actor_features="linear")


@pytest.mark.parametrize("beta", [0.1, 0.5, 1.0])
def test_two_robot_policy_runs_on_100_robots(trained, beta):
    """Deploy without retraining on 100 robots against the policy's own learned attacker:
    the run completes and the error stays bounded (|x| < 10, divergence bound 100)."""
    _, _, path = trained
    p = Problem(robots=100, attack=AttackSpec(model="learned", probability=beta, policy=str(path)), timing=Timing(duration=10.0))
    c = make_controller("dslc", policy=str(path), learn=False)
    traj = simulate(p, c, np.random.default_rng(2))
    assert traj.status == "ok"
    assert np.abs(traj.x).max() < 10.0


def test_nonfinite_weights_mark_run_diverged():
    p = _problem(duration=2.0)
    c = make_controller("dslc", eta_c=1e200, eta_s=1e200, eta_a=1e200)
    with np.errstate(all="ignore"):
        traj = simulate(p, c, np.random.default_rng(0))
    assert traj.status == "diverged"
    assert c.summary()["learner_nonfinite"] >= 1


def test_stability_check_counts_violations():
    p = _problem(duration=2.0, attack="none")
    c = make_controller("drhrl", stability_margin=1e-9, stability_floor=0.0, stability_rate=100.0)
    traj = simulate(p, c, np.random.default_rng(0))
    s = c.summary()
    assert s["stability_checks"] == p.timing.n_control
    # J^b(t) = ~0 after the first step: every later check with J > 0 is a violation.
    assert s["stability_violations"] >= p.timing.n_control - 1
    assert traj.controller["stability_violations"] == s["stability_violations"]


def test_manifest_records_terminal_penalty():
    p = _problem(beta=0.5)
    c = make_controller("dslc")
    c.reset(p, np.random.default_rng(0))
    tp = c.manifest()["terminal_penalty"]
    assert tp["used"] is True and isinstance(tp["feasible"], bool)
    if not tp["feasible"]:
        assert tp["reason"] or tp["note"]


# ----------------------------------------------------------------------------- the paper's claim
def _headline(tmp_path, config=None, labels="dslc-nominal,drhrl-nominal,frozen-nominal,lqr"):
    """The learning-ablation slice of the headline question: 2 robots, the learned attack at beta
    0.5 and 1, 5 seeds, 20 s, IAE from t = 0; IAE per (label, beta) as [5] arrays in seed order."""
    from dataclasses import replace

    import pandas as pd

    from studies import named
    from studies.sweep import run_sweep

    spec = named.resolve("learning-ablation", controllers=labels, config=config)[""]
    spec = replace(spec, robots=(2,), betas=(0.5, 1.0), attacks=("learned",))
    res = run_sweep(spec, tmp_path / "headline", workers=2, progress=False)
    runs = pd.read_csv(res.out / "runs.csv")
    return {(c, b): g.sort_values("seed").IAE.to_numpy() for (c, b), g in runs.groupby(["controller", "beta"])}


def _paired_ci(a, b):
    from scipy import stats

    d = np.asarray(a) - np.asarray(b)
    return d.mean(), stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))


@pytest.mark.slow
def test_dslc_does_not_learn_a_more_robust_policy_than_drhrl_from_nominal(tmp_path):
    """The paper's claim, as the learning-ablation study measures it: both learners start from the
    beta = 0 LQR (``nominal``, no attack knowledge), learn online with the paper's settings,
    and face the attacker trained alongside DSLC.  Measured with the mean-square terminal
    penalty (IAE over seeds 0-4, mean +- 95 % half-width): beta = 0.5: DSLC 16.5 +- 2.1, DRHRL
    20.6 +- 5.4, their frozen start 15.7 +- 0.9 (paired DSLC - DRHRL -4.2 +- 4.6); beta = 1:
    DSLC diverges on 1 of 5 seeds (32.0, 24.5, 33.6, 40.8 on the others), DRHRL 33.5 +- 2.2,
    frozen 34.3 +- 1.4.  DSLC is not better than DRHRL (it diverges at least as often, and where
    both are finite the paired 95 % CI of the difference is not below 0), and neither learner
    is better than its untrained start (the same test against frozen)."""
    iae = _headline(tmp_path)

    def not_better(a, b):
        ok = np.isfinite(a) & np.isfinite(b)
        assert ok.sum() >= 4
        mean, half = _paired_ci(a[ok], b[ok])
        return mean + half >= 0

    for beta in (0.5, 1.0):
        dslc, drhrl, frozen = (iae[(f"{c}-nominal", beta)] for c in ("dslc", "drhrl", "frozen"))
        assert np.isfinite(drhrl).all() and np.isfinite(frozen).all()
        # Not the same learner: a DSLC whose attacker term were lost would equal DRHRL exactly
        # and pass the "not better" checks below trivially.
        assert not np.array_equal(dslc, drhrl), beta
        assert (~np.isfinite(dslc)).sum() >= (~np.isfinite(drhrl)).sum(), beta
        assert not_better(dslc, drhrl), beta
        assert not_better(dslc, frozen) and not_better(drhrl, frozen), beta


@pytest.mark.slow
def test_with_a_learning_critic_drhrl_beats_lqr_and_dslc_fails_at_the_papers_weights(tmp_path):
    """The same slice with the settings that learn (terminal="critic", eta_c = 1).  Measured with
    the mean-square terminal penalty: beta = 0.5: DRHRL 13.0 +- 0.6 against LQR 14.8 +- 0.7 and
    its start 15.7 +- 0.9 (DSLC 13.3 +- 1.5, not different from DRHRL: paired +0.29 +- 1.3);
    beta = 1: DSLC diverges on 5 of 5 seeds, where R_s^-1 - beta R_a^-1 < 0 makes its game
    ill-posed, DRHRL on 2 of 5 (none with the continuous penalty before commit 1ea0142), and
    its median, 22.9, is below LQR's 28.2."""
    tuned = {"terminal": "critic", "eta_c": 1.0}
    iae = _headline(tmp_path, config={"controller": {"dslc": tuned, "drhrl": tuned}})
    from studies.tables import mean_ci

    drhrl, lqr = mean_ci(iae[("drhrl-nominal", 0.5)]), mean_ci(iae[("lqr", 0.5)])
    assert drhrl[0] + drhrl[1] < lqr[0] - lqr[1], (drhrl, lqr)
    assert not np.array_equal(iae[("dslc-nominal", 0.5)], iae[("drhrl-nominal", 0.5)])
    mean, half = _paired_ci(iae[("dslc-nominal", 0.5)], iae[("drhrl-nominal", 0.5)])
    assert abs(mean) <= half
    diverged_dslc, diverged_drhrl = (int(np.isinf(iae[(f"{c}-nominal", 1.0)]).sum()) for c in ("dslc", "drhrl"))
    assert diverged_dslc >= 3 and diverged_drhrl < diverged_dslc
    assert np.median(iae[("drhrl-nominal", 1.0)]) < np.median(iae[("lqr", 1.0)])


# ----------------------------------------------------------------------------- compiled kernel
def _kernel_or_skip(p):
    from solvers import dslc_kernel

    try:
        dslc_kernel.kernel_for(p.model)
    except dslc_kernel.KernelUnavailable as exc:
        kernel_unavailable(f"{exc}")


def _team(m=6):
    beta = (0.1, 0.5, 0.9, 0.3, 1.0, 0.0) * (m // 6 + 1)
    return Problem(robots=m, attack=AttackSpec(probability=beta[:m]), reference=Reference(kind="circle"))


def _three_passes(variant, terminal, attacker_features, p, kernel="c", build=None):
    """(Wc, Ws, Wa, TD rms, u, J) after three passes and an act; ``build`` = a (name, source, libs) of
    :func:`solvers.dslc_kernel._variants` to use instead of the default build."""
    from solvers import dslc_kernel

    x0 = np.random.default_rng(5).uniform(-0.6, 0.6, (p.robots, 4))
    c = make_controller(variant, init="random", terminal=terminal, attacker_features=attacker_features, kernel=kernel)
    c.reset(p, np.random.default_rng(1))
    used = "reference" if kernel == "numpy" else kernel   # "numpy" is accepted for "reference"
    assert c.kernel_used == used and c.manifest()["kernel"]["used"] == used
    if build is not None:
        name, source, libs = build
        c._kernel = dslc_kernel.Kernel(dslc_kernel.compile_library(source, libs=libs), name)
    for t0 in (0.0, 0.05, 0.1):
        c.learning_pass(t0, x0)
    u = c.act(_obs(p, x0, 0.15, 3))
    return c.Wc, c.Ws, c.Wa, c.last_td_rms, u, c.J_history[-1][1]


CONFIGS = [("dslc", "penalty", "tanh"), ("drhrl", "penalty", "tanh"), ("dslc", "critic", "linear")]


@pytest.mark.parametrize("robots", [6, 13])
@pytest.mark.parametrize("variant, terminal, attacker_features", CONFIGS)
def test_c_kernel_equals_numpy_path(variant, terminal, attacker_features, robots):
    """The compiled kernel computes the numpy reference's pass up to floating-point
    reassociation (the neighbour scatter-add, the critic value J) and the last bits of sin, cos
    and tanh (libm or libmvec against numpy's own SIMD functions): weights, TD error and
    actions agree to 1e-12 after three passes (measured: <= 1e-13 relative) on teams with phases
    of a circle reference and per-robot beta; 6 robots fill part of one block of 8, 13 a
    block and part of a second."""
    p = _team(robots)
    _kernel_or_skip(p)
    want = _three_passes(variant, terminal, attacker_features, p, kernel="numpy")
    got = _three_passes(variant, terminal, attacker_features, p)
    for a, b in zip(want, got):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("variant, terminal, attacker_features", CONFIGS)
def test_c_kernel_builds_agree(variant, terminal, attacker_features):
    """Every build of the fallback ladder agrees with numpy to 1e-12, and the builds without
    libmvec are bit-identical to each other: the block model emitted from the SX instruction
    list against CasADi's code robot by robot, and the SIMD clones against the baseline ISA
    (one vector lane computes one robot's scalar operations in the same order)."""
    from solvers import dslc_kernel

    p = _team(13)
    _kernel_or_skip(p)
    want = _three_passes(variant, terminal, attacker_features, p, kernel="numpy")
    exact = {}
    for build in dslc_kernel._variants(p.model):
        try:
            got = _three_passes(variant, terminal, attacker_features, p, build=build)
        except (dslc_kernel.KernelUnavailable, OSError) as exc:  # e.g. no libmvec on this system
            assert "libmvec" in build[0], exc
            continue
        for a, b in zip(want, got):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12, err_msg=build[0])
        if "libmvec" not in build[0]:
            exact[build[0]] = got
    assert len(exact) == 3
    first, *others = exact.values()
    for got in others:
        for a, b in zip(first, got):
            np.testing.assert_array_equal(b, a)


def test_c_kernel_propagates_nan_like_numpy():
    """A NaN weight spreads through the coupling exactly as in the numpy path (the set of
    non-finite weights after a pass is the same), and act returns NaN for the frozen robots."""
    p = _team(13)
    _kernel_or_skip(p)
    x0 = np.random.default_rng(5).uniform(-0.6, 0.6, (p.robots, 4))
    finite = {}
    for kernel in ("numpy", "c"):
        c = make_controller("dslc", init="random", kernel=kernel)
        c.reset(p, np.random.default_rng(1))
        c.Wc[9, 3] = np.nan
        with np.errstate(invalid="ignore"):
            u = c.act(_obs(p, x0))
        finite[kernel] = [np.isfinite(w) for w in (c.Wc, c.Ws, c.Wa)]
        assert np.isnan(u[9]).all() and c.summary()["learner_nonfinite"] >= 1
        assert np.isnan(u).any(axis=1).sum() == c.summary()["learner_nonfinite"]
    for a, b in zip(finite["numpy"], finite["c"]):
        np.testing.assert_array_equal(b, a)


def test_c_kernel_ladder_moves_on(monkeypatch):
    """A build that fails (here: as if there were no libmvec) is recorded once per process and the
    next build of the ladder is used; the controller's note names the build used."""
    from solvers import dslc_kernel

    p = _team()
    _kernel_or_skip(p)
    real, tried = dslc_kernel.compile_library, []

    def no_mvec(source, cc=None, libs=("-lm",)):
        tried.append(libs)
        if "-lmvec" in libs:
            raise dslc_kernel.KernelUnavailable("C compiler 'gcc' failed: cannot find -lmvec")
        return real(source, cc, libs)

    monkeypatch.setattr(dslc_kernel, "compile_library", no_mvec)
    monkeypatch.setattr(dslc_kernel, "_MEMO", {})
    for _ in range(2):
        c = make_controller("dslc", kernel="c")
        c.reset(p, np.random.default_rng(0))
        assert c.kernel_used == "c" and c._kernel.variant == "block model"
        assert c.manifest()["kernel"]["note"].startswith("block model")
    assert sum("-lmvec" in libs for libs in tried) == 2   # two libmvec builds, failed once each


def test_c_kernel_falls_back_with_a_clear_message(monkeypatch):
    from solvers import dslc_kernel

    with pytest.raises(dslc_kernel.KernelUnavailable, match="not found"):
        dslc_kernel.compile_library("int f(void) { return 0; }", cc="/nonexistent/cc")

    def unavailable(model):
        raise dslc_kernel.KernelUnavailable("C compiler 'cc' not found (set $CC or install gcc)")

    monkeypatch.setattr(dslc_kernel, "kernel_for", unavailable)
    p = Problem(robots=2)
    c = make_controller("dslc", kernel="c")
    with pytest.warns(RuntimeWarning, match="kernel = 'c' unavailable, using the numpy reference: C compiler"):
        c.reset(p, np.random.default_rng(0))
    kernel = c.manifest()["kernel"]
    assert kernel == {"requested": "c", "used": "reference", "note": kernel["note"]} and "not found" in kernel["note"]
    auto = make_controller("dslc")  # default "auto": silent fallback, recorded
    auto.reset(p, np.random.default_rng(0))
    assert auto.kernel_used == "reference" and auto.kernel_note.startswith("numpy reference (fallback)")
    with pytest.raises(ConfigError, match="kernel"):
        make_controller("dslc", kernel="numba")


def test_c_kernel_unsupported_configuration_uses_numpy():
    c = make_controller("dslc", integrator="rk4", kernel="c")
    with pytest.warns(RuntimeWarning, match="integrator='rk4'"):
        c.reset(Problem(robots=2), np.random.default_rng(0))
    assert c.kernel_used == "reference"


def test_c_kernel_survives_parameter_cache_eviction():
    """A reference whose speed changes at every grid time gives more than 64 distinct model
    parameters within a few passes, so the parameter caches are cleared while a pass collects
    its steps; the kernel must still read the right arrays (it holds them for the pass):
    the weights after 60 control steps (81 grid times) equal the numpy path's."""
    from workbench.model import error_state

    ref = Reference(kind="segments", speed=1.0, segments=((100.0, 0.0, 0.3),))
    p = Problem(robots=3, reference=ref, timing=Timing(duration=3.0),
                attack=AttackSpec(model="linear", probability=0.5))
    _kernel_or_skip(p)
    out = {}
    for kernel in ("numpy", "c"):
        c = make_controller("dslc", kernel=kernel, init="random")
        c.reset(p, np.random.default_rng(0))
        q = p.initial_state(np.random.default_rng(1))
        for step in range(60):
            t = step * p.timing.control_interval
            coupling = p.coupling(t)
            x = error_state(q, p.reference.sample(t).q, coupling, p.convention)
            c.act(Observation(t, step, x, coupling.gather(x), p.model_parameters(t), coupling, p.beta))
        assert c._param_cache and len(c._param_cache) <= 65
        out[kernel] = (c.Wc.copy(), c.Ws.copy(), c.Wa.copy())
    for a, b in zip(out["numpy"], out["c"]):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)


def test_c_kernel_refuses_a_library_whose_structs_differ_from_their_mirrors(monkeypatch):
    """Both C structs (the pass's workspace and the act's arguments) are checked against their
    ctypes mirrors when a library loads: a mirror with one field more is refused, naming sizes."""
    import ctypes

    from solvers import dslc_kernel

    p = _team(6)
    _kernel_or_skip(p)
    path = Path(dslc_kernel.kernel_for(p.model).path)
    dims = (p.robot.NX, p.robot.NU, p.slots)
    dslc_kernel.Kernel(path, dims=dims)                                      # the mirrors match

    class Longer(ctypes.Structure):
        _fields_ = [*dslc_kernel.ActStruct._fields_, ("extra", ctypes.c_longlong)]

    monkeypatch.setattr(dslc_kernel, "ActStruct", Longer)
    with pytest.raises(dslc_kernel.KernelUnavailable, match="act\\) structs"):
        dslc_kernel.Kernel(path, dims=dims)
