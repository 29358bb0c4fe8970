"""Terminal-penalty certificates: known answers (Riccati, analytic second moments), independent
recomputation, the sampled-plant checks, presets, structure, CLI."""

from __future__ import annotations

import csv
import itertools
import json

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from workbench import AttackSpec, Problem
from workbench.certificates import checks
from workbench.errors import ConfigError
from workbench.graph import Graph
from workbench.problem import Costs
from workbench import terminal_penalty as tp

T = 0.05


def problem(m=2, preset="paper", beta=0.1, graph="paper"):
    return Problem(robots=m, costs=Costs(preset=preset), attack=AttackSpec(probability=beta), graph=Graph(preset=graph))


def team_of(p):
    A_n, B = p.linearise()
    c = p.costs
    return tp.SampledTeam.build(A_n, B, p.coupling(0.0), c.Q_block, c.R_s, c.R_a, p.beta, p.timing.control_interval)


def strict_loads(text):
    def bad(token):
        raise ValueError(f"non-strict JSON constant {token}")
    return json.loads(text, parse_constant=bad)


# ----------------------------------------------------------------------------- continuous (the paper's)
def riccati_X(p, margin=tp.MARGIN):
    """P_+^-1 of the continuous game Riccati equation of the centralised linearisation, with Q + tau D."""
    A_n, B = p.linearise()
    c = p.coupling(0.0)
    A, Bg = tp.stacked(A_n, B, c)
    m = p.robots
    Qt = np.kron(np.diag(tp.listeners(c)), p.costs.Q_block + margin * np.eye(4))
    P = tp.game_riccati(A, Bg, Qt, np.kron(np.eye(m), p.costs.R_s), np.kron(np.eye(m), p.costs.R_a), np.repeat(p.beta, 2))
    assert P is not None
    return np.linalg.inv(P), P


@pytest.mark.parametrize("preset,beta,m", [("paper", 0.1, 2), ("paper", 0.0, 2), ("consistent", 0.5, 2),
                                           ("consistent", 1.0, 1), ("paper", 0.1, 1)])
def test_continuous_full_structure_matches_game_riccati(preset, beta, m):
    # Comparable quantity: X = P^-1. The stabilising Riccati solution is the least P of the
    # inequality, so max trace(X) over the dense LMI returns X_+ = P_+^-1.
    p = problem(m, preset, beta)
    X_ref, _ = riccati_X(p)
    s = tp.synthesise_problem(p, formulation="continuous", structure="full", closed_loop=False)
    assert s.inequality_holds
    assert np.linalg.norm(s.X - X_ref) / np.linalg.norm(X_ref) < 1e-6


def test_continuous_block_is_more_conservative_than_riccati():
    p = problem(2, "paper", 0.1)
    X_ref, _ = riccati_X(p)
    s = tp.synthesise_problem(p, formulation="continuous")
    assert np.linalg.eigvalsh(X_ref - s.X).min() > -1e-8      # X_block <= X_+  (P_block >= P_+)


@pytest.mark.parametrize("preset,beta,m", [("paper", 0.1, 2), ("consistent", 0.7, 3)])
def test_continuous_certificate_passes_independent_recomputation(preset, beta, m):
    p = problem(m, preset, beta)
    s = tp.synthesise_problem(p, formulation="continuous", closed_loop=False)
    assert s.inequality_holds and s.tau > 0
    A_n, B = p.linearise()
    c = p.coupling(0.0)
    n = p.neighbourhood_dim
    # recompute L_i from scratch, per robot, in the paper's notation
    Tsel = np.hstack([np.eye(4), np.zeros((4, n - 4))])
    Rs, Ra, Q = p.costs.R_s, p.costs.R_a, p.Q
    G = np.zeros((4 * m, 4 * m))
    idx, real = tp.selection(c)
    for i in range(m):
        E = np.zeros((n, 4 * m))
        for slot in range(idx.shape[1]):
            if real[i, slot]:
                E[4 * slot:4 * slot + 4, 4 * idx[i, slot]:4 * idx[i, slot] + 4] = np.eye(4)
        Ks, Ka, P = s.K_s[i], s.K_a[i], s.P[i]
        M_ = Tsel.T @ P @ (A_n[i] + B[i] @ Ks + beta * B[i] @ Ka)
        L = M_ + M_.T + Q + Ks.T @ Rs @ Ks - beta * Ka.T @ Ra @ Ka
        G += E.T @ (L + s.tau * np.eye(n)) @ E
        assert np.linalg.eigvalsh(P).min() > 0
        np.testing.assert_allclose(Ka[:, :4], np.linalg.solve(Ra, B[i].T @ P), atol=1e-12)   # the game's maximiser
    assert np.linalg.eigvalsh(G).max() < 0
    assert np.isclose(np.linalg.eigvalsh(G).max(), s.residuals["lmi_max_eig"], atol=1e-9)
    assert "split_residual" not in s.residuals and "sum_gamma_max_eig" not in s.residuals   # true by construction


def test_continuous_certificate_is_contradicted_by_the_sampled_plant():
    # The case: paper preset, beta 0.1, 2 robots. The continuous inequality holds, the
    # sampled loop with its K_s and worst-case K_a is not mean-square stable (rho = 1.32; the
    # issue's 9.57 is exp(45.2 T), the one-step growth of the always-attacked loop).
    s = tp.synthesise_problem(problem(2, "paper", 0.1), formulation="continuous")
    assert s.inequality_holds and not s.feasible
    rho = s.checks["mean_square_radius"]
    assert rho >= 1 and "sampled plant contradicts" in s.reason
    assert s.residuals["spectral_abscissa_attacked"] == pytest.approx(45.2, abs=0.1)
    assert rho == pytest.approx(1.323, abs=2e-3)


def test_closed_loop_check_catches_high_gain_certificates_on_the_paper_graph():
    # The second case: on the paper graph at beta = 0 the continuous certificate's gain
    # grows with the team (P at its bound from 10 robots on) until the sampled plant rejects it.
    cont = tp.synthesise_problem(problem(10, "paper", 0.0), formulation="continuous")
    assert cont.inequality_holds and not cont.feasible
    assert not cont.checks["closed_loop_ok"] and cont.checks["closed_loop_rate"] > cont.checks["closed_loop_bound"]
    assert cont.checks["mean_square_radius"] > 1
    ms = tp.synthesise_problem(problem(10, "paper", 0.0))
    assert ms.feasible and ms.checks["closed_loop_ok"] and ms.checks["mean_square_radius"] < 1


# ----------------------------------------------------------------------------- sampling
def test_discretisation_is_the_exact_zero_order_hold_and_keeps_the_graph_pattern():
    p = problem(4, "consistent", 0.5)
    A_n, B = p.linearise()
    A, Bg = tp.stacked(A_n, B, p.coupling(0.0))
    Ad, Bd = tp.discretise(A, Bg, T)
    np.testing.assert_allclose(Ad, expm(A * T), atol=1e-14)
    # B_d = int_0^T e^{As} ds B by the trapezoidal rule on a fine grid
    s = np.linspace(0, T, 2001)
    ref = np.trapezoid(np.array([expm(A * si) @ Bg for si in s]), s, axis=0)
    np.testing.assert_allclose(Bd, ref, atol=1e-9)
    Ads, Bds = tp.discretise(*tp.stacked_sparse(A_n, B, p.coupling(0.0)), T)
    np.testing.assert_allclose(Ads.toarray(), Ad, atol=1e-15)
    np.testing.assert_allclose(Bds.toarray(), Bd, atol=1e-15)
    adj, _ = p.graph.matrices(4)
    allowed = (adj != 0) | np.eye(4, dtype=bool)
    assert np.all(np.abs(Bd).reshape(4, 4, 4, 2).max(axis=(1, 3))[~allowed] == 0)   # robot i's input moves its listeners


# ----------------------------------------------------------------------------- mean-square: known answers
def sampled_game_P(p, margin=tp.MARGIN):
    team = team_of(p)
    m = p.robots
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    Qt = T * (tp._blockdiag(team.Q_blocks) + margin * np.kron(np.diag(team.d), np.eye(4)))
    return tp.game_riccati_discrete(Ad, Bd, Qt, T * np.kron(np.eye(m), p.costs.R_s),
                                    T * np.kron(np.eye(m), p.costs.R_a), p.beta)


@pytest.mark.parametrize("beta", [0.0, 0.3, 1.0])
def test_single_robot_mean_square_lmi_equals_the_sampled_game_riccati(beta):
    # One robot: block and full structures coincide, and the least certificate is the
    # stabilising solution of the sampled game's Riccati recursion (value iteration).
    p = problem(1, "consistent", beta)
    P_ref = sampled_game_P(p)
    assert P_ref is not None
    s = tp.synthesise_problem(p, structure="full", closed_loop=False)
    assert s.inequality_holds, s.reason
    assert np.linalg.norm(s.P_global - P_ref) / np.linalg.norm(P_ref) < 1e-6
    # the block structure has the same feasible set for one robot and another objective (max the
    # smallest eigenvalue of X); X_+ = P_+^-1 is the greatest X, so it maximises that one too
    s = tp.synthesise_problem(p, closed_loop=False)
    assert s.inequality_holds and np.linalg.norm(s.P[0] - P_ref) / np.linalg.norm(P_ref) < 1e-6
    if beta == 0.0:   # and without attack it is the discrete LQR of the sampled system
        team = team_of(p)
        P_dare = solve_discrete_are(team.Ad.toarray(), team.Bd.toarray(),
                                    T * (p.costs.Q_block + tp.MARGIN * np.eye(4)), T * p.costs.R_s)
        np.testing.assert_allclose(P_ref, P_dare, rtol=1e-8, atol=1e-12)


def test_two_robot_full_mean_square_lmi_equals_the_sampled_game_riccati():
    p = problem(2, "consistent", 0.5)
    P_ref = sampled_game_P(p)
    s = tp.synthesise_problem(p, structure="full", closed_loop=False)
    assert s.inequality_holds
    assert np.linalg.norm(s.P_global - P_ref) / np.linalg.norm(P_ref) < 1e-6
    block = tp.synthesise_problem(p)
    assert np.linalg.eigvalsh(tp._blockdiag(block.P) - P_ref).min() > -1e-8     # the distributed one is larger


def test_mean_square_certificate_by_enumerating_the_activations():
    # Independent of the derivation: E V(x+) by summing over the 2^M activation patterns, the
    # worst-case attack K_a* x as the maximiser (zero gradient, concave), and condition (1).
    p = problem(2, "consistent", 0.4)
    s = tp.synthesise_problem(p, closed_loop=False)
    assert s.feasible
    team = team_of(p)
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    P = tp._blockdiag(s.P)
    Ks, Ka = s.K_s_global, s.extra["K_a_full_information"]
    Qbar, Rs, Ra = tp._blockdiag(team.Q_blocks), p.costs.R_s, p.costs.R_a
    D = np.kron(np.diag(team.d), np.eye(4))
    rng = np.random.default_rng(3)

    def expected(x, a):
        val = 0.0
        for pat in itertools.product([0, 1], repeat=2):
            pr = np.prod([0.4 if b else 0.6 for b in pat])
            u = Ks @ x + np.repeat(pat, 2) * a
            xn = Ad @ x + Bd @ u
            stage = T * (x @ Qbar @ x + (Ks @ x) @ np.kron(np.eye(2), Rs) @ (Ks @ x)
                         - sum(pat[i] * a[2 * i:2 * i + 2] @ Ra @ a[2 * i:2 * i + 2] for i in range(2)))
            val += pr * (xn @ P @ xn + stage)
        return val - x @ P @ x

    for _ in range(20):
        x = rng.standard_normal(8)
        a = Ka @ x
        f0 = expected(x, a)
        assert f0 <= -T * s.tau * (x @ D @ x) * (1 - 1e-6)
        for _ in range(5):   # a* is the maximiser: any other attack does less
            assert expected(x, a + 0.3 * rng.standard_normal(4)) < f0


def test_mean_square_radius_and_monte_carlo_on_a_scalar_known_answer():
    # x+ = (a + d k) x, d ~ Bernoulli(b): E x+^2 = ((a + b k)^2 + b (1 - b) k^2) E x^2.
    a, k, b = 0.9, -0.5, 0.3
    rho = checks.mean_square_radius(np.array([[a]]), np.array([[1.0, 0.0]]), np.zeros((2, 1)),
                                    np.array([[k], [0.0]]), np.array([b]))
    assert rho == pytest.approx((a + b * k) ** 2 + b * (1 - b) * k ** 2, rel=1e-12)
    mc = checks.mc_decay_rate(np.array([[a]]), np.array([[1.0, 0.0]]), np.zeros((2, 1)), np.array([[k], [0.0]]),
                              np.array([b]), np.random.default_rng(5))
    assert mc["mc_decay_low"] <= rho <= mc["mc_decay_high"] and mc["mc_paths"] == 10_000


def test_monte_carlo_of_a_block_weight_from_a_block_start_agrees_with_the_second_moment_recursion():
    # the large-team form: E V(x_k) with V = x' blockdiag(W_i) x, x_0 ~ N(0, blockdiag(S_i));
    # exactly E V(x_k) = tr(W L^k(S)), L the second-moment operator.  Distinct beta_i and a strong
    # attack gain make the activation noise visible: the noise-free value lies outside the interval.
    p = problem(4, "consistent", 0.5, "chain")
    s = tp.synthesise_problem(p, closed_loop=False)
    team = team_of(p)
    beta = np.array([0.05, 0.5, 0.15, 0.3])
    K_a = 4.0 * s.K_a_global
    S_blocks = np.linalg.inv(s.P)                                                       # [M, 4, 4]

    def exact(b):
        apply, _ = checks.second_moment_operator(team.Ad, team.Bd, s.K_s_global, K_a, b)
        S, W = tp._blockdiag(S_blocks), tp._blockdiag(s.P)
        v0 = np.trace(W @ S)
        for _ in range(checks.MC_STEPS):
            S = apply(S)
        return (np.trace(W @ S) / v0) ** (1 / checks.MC_STEPS)

    mc = checks.mc_decay_rate(team.Ad, team.Bd, s.K_s_global, K_a, beta, np.random.default_rng(3),
                              start=S_blocks, weight=s.P)
    assert mc["mc_decay_low"] <= exact(beta) <= mc["mc_decay_high"]
    # the same mean closed loop without the activation noise: beta in {0, 1} has none, so put
    # the mean beta_i K_a,i into K_s and leave no attacked robot
    Fbar_gain = s.K_s_global + np.repeat(beta, 2)[:, None] * K_a
    apply0, _ = checks.second_moment_operator(team.Ad, team.Bd, Fbar_gain, K_a, np.zeros(4))
    S, W = tp._blockdiag(S_blocks), tp._blockdiag(s.P)
    v0 = np.trace(W @ S)
    for _ in range(checks.MC_STEPS):
        S = apply0(S)
    noise_free = (np.trace(W @ S) / v0) ** (1 / checks.MC_STEPS)
    assert not mc["mc_decay_low"] <= noise_free <= mc["mc_decay_high"]
    # and draw for draw equal to the plain per-path, per-robot formula x+ = (F + sum_i eps_i B_i K_a,i) x
    assert mc["mc_decay_rate"] == pytest.approx(
        reference_mc_rate(team, s.K_s_global, K_a, beta, np.random.default_rng(3), S_blocks, s.P, mc["mc_paths"]),
        rel=1e-10)


def reference_mc_rate(team, K_s, K_a, beta, rng, S_blocks, W, paths):
    """The Monte-Carlo rate of ``checks.mc_decay_rate`` (block start, block weight) in its plainest
    form, drawing the same numbers in the same order: dense matrices, one robot at a time."""
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    m, nx, nu = len(beta), team.nx, team.nu
    F = Ad + Bd @ (K_s + np.repeat(beta, nu)[:, None] * K_a)
    w, V = np.linalg.eigh((S_blocks + np.swapaxes(S_blocks, 1, 2)) / 2)
    draw = rng.standard_normal((paths, m, nx))
    x = np.concatenate([draw[:, i] @ (V[i] * np.sqrt(np.clip(w[i], 0, None))).T for i in range(m)], axis=1)

    def size(x):
        return sum(np.einsum("pa,ab,pb->p", x[:, nx * i:nx * i + nx], W[i], x[:, nx * i:nx * i + nx]) for i in range(m))

    n0 = size(x)
    for _ in range(checks.MC_STEPS):
        eps = (rng.random((paths, m)) < beta[None, :]) - beta[None, :]
        x_next = x @ F.T
        for i in range(m):
            cols = slice(nu * i, nu * i + nu)
            x_next += eps[:, i:i + 1] * (x @ K_a[cols].T @ Bd[:, cols].T)
        x = x_next
    return float(np.exp(np.log(size(x).mean() / n0.mean()) / checks.MC_STEPS))


def test_radius_by_arnoldi_equals_the_kronecker_matrix():
    p = problem(8, "consistent", 0.5)       # N = 32 > DENSE_RADIUS_MAX: the matrix-free route
    s = tp.synthesise_problem(p, closed_loop=False)
    team = team_of(p)
    Ad, Bd = team.Ad.toarray(), team.Bd.toarray()
    F = Ad + Bd @ (s.K_s_global + np.repeat(p.beta, 2)[:, None] * s.K_a_global)
    L = np.kron(F, F)
    for i in range(8):
        G = Bd[:, 2 * i:2 * i + 2] @ s.K_a_global[2 * i:2 * i + 2]
        L += 0.25 * np.kron(G, G)
    assert s.checks["mean_square_radius"] == pytest.approx(np.abs(np.linalg.eigvals(L)).max(), rel=1e-8)


@pytest.mark.parametrize("preset,beta,m,graph", [("consistent", 0.0, 2, "paper"), ("consistent", 0.3, 2, "paper"),
                                                 ("consistent", 0.7, 3, "chain"), ("consistent", 1.0, 2, "paper"),
                                                 ("paper", 0.0, 4, "paper"), ("consistent", 0.5, 4, "ring")])
def test_feasible_certificates_are_mean_square_stable_and_monte_carlo_agrees(preset, beta, m, graph):
    s = tp.synthesise_problem(problem(m, preset, beta, graph))
    assert s.feasible, s.reason
    c = s.checks
    assert c["mean_square_radius"] < 1
    assert c.get("mean_square_radius_full_attacker", 0.0) < 1
    assert c["mc_agrees"] and c["mc_decay_low"] - 1e-8 <= c["mean_square_radius"] <= c["mc_decay_high"] + 1e-8
    assert c["closed_loop_ok"] and c["closed_loop_rate"] <= c["closed_loop_bound"]
    assert s.residuals["lmi_max_eig"] < 0 and s.tau > 0


def test_mean_square_gains_have_the_graph_structure():
    p = problem(4, "consistent", 0.5, "chain")
    s = tp.synthesise_problem(p, closed_loop=False)
    adj, _ = p.graph.matrices(4)
    allowed = (adj != 0) | np.eye(4, dtype=bool)
    blocks = np.abs(s.K_s_global.reshape(4, 2, 4, 4)).max(axis=(1, 3))
    assert np.all(blocks[~allowed] == 0.0)
    assert s.residuals["defence_gain_truncation"] == 0.0
    assert 0 < s.residuals["attack_gain_truncation"] < 0.2     # the full-information attacker, restricted


# ----------------------------------------------------------------------------- why not
@pytest.mark.parametrize("beta", [0.2, 0.3, 0.5, 1.0])
def test_paper_preset_attack_dominance(beta):
    for formulation in tp.FORMULATIONS:
        s = tp.synthesise_problem(problem(2, "paper", beta), formulation=formulation)
        assert not s.feasible and s.status == "structural"
        assert "R_s^-1 - beta R_a^-1 is not positive definite" in s.reason and "0.5 I" in s.reason


def test_paper_preset_sampled_attack_is_unbounded_at_0_1():
    # Sampled time: the held attack's effect is quadratic in a (T^2 |a|^2_P) while its cost is
    # T |a|^2_R_a; at R_a = 0.1 I the game's own value makes the attacker's problem convex.
    s = tp.synthesise_problem(problem(2, "paper", 0.1))
    assert not s.feasible and s.status == "structural" and "sampled plant the worst-case attack is unbounded" in s.reason
    team = team_of(problem(2, "paper", 0.1))
    assert sampled_game_P(problem(2, "paper", 0.1)) is None
    assert tp.sampled_attack_reason(team) != ""


def test_consistent_preset_feasible_for_every_beta():
    for beta in np.round(np.arange(0, 1.0001, 0.2), 10):
        s = tp.synthesise_problem(problem(2, "consistent", float(beta)))
        assert s.feasible, (beta, s.reason)


def test_structural_reason_needs_nonpositive_N():
    assert tp.attack_dominance_reason(0.5 * np.eye(2), 0.1 * np.eye(2), [0.1]) == ""
    assert tp.attack_dominance_reason(0.5 * np.eye(2), 0.1 * np.eye(2), [0.2]) != ""


def test_unstabilisable_mode_is_explained():
    A = np.zeros((2, 2))
    B = np.array([[1.0], [0.0]])
    assert "not stabilisable" in tp.stabilisability_reason(A, B)


def test_fixed_attacker_mode_is_labelled():
    for formulation in tp.FORMULATIONS:
        s = tp.synthesise_problem(problem(2, "consistent", 0.3), attacker="fixed", formulation=formulation,
                                  closed_loop=False)
        assert "FIXED" in s.attacker


# ----------------------------------------------------------------------------- entry point
def test_terminal_penalty_entry_point_and_cache():
    p = problem(2, "consistent", 0.5)
    t1 = tp.terminal_penalty(p)
    assert t1 is tp.terminal_penalty(p)
    assert t1.P.shape == (2, 4, 4) and t1.feasible and t1.details["mode"] == "direct"
    assert t1.details["formulation"] == "mean-square" and t1.details["mean_square_radius"] < 1
    assert t1.K_s.shape == (2, 2, 8) and t1.K_a.shape == (2, 2, 8)
    bad = tp.terminal_penalty(problem(2, "paper", 0.5))
    assert not bad.feasible and "not positive definite" in bad.reason and "defence-only" in bad.note
    assert np.all(np.linalg.eigvalsh(bad.P) > 0) and bad.K_a is None and bad.K_s.shape == (2, 2, 8)


def test_terminal_penalty_units_are_those_of_the_horizon_cost():
    # x'Px bounds the integrated stage cost: as T -> 0 the sampled certificate of one robot
    # tends to the continuous one (both least solutions of their game Riccati equations).
    p = problem(1, "consistent", 0.3)
    cont = tp.synthesise_problem(p, formulation="continuous", structure="full", closed_loop=False).P_global
    fine = p.replace(timing=p.timing.__class__(step=0.005, control_interval=0.005, horizon=1.0))
    ms = tp.synthesise_problem(fine, structure="full", closed_loop=False).P_global
    coarse = tp.synthesise_problem(p, structure="full", closed_loop=False).P_global
    assert np.linalg.norm(ms - cont) < 0.2 * np.linalg.norm(coarse - cont)


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("formulation", tp.FORMULATIONS)
@pytest.mark.parametrize("structure", tp.STRUCTURES)
@pytest.mark.parametrize("suffix", [".json", ".csv"])
def test_cli_every_combination_writes_strict_output(tmp_path, formulation, structure, suffix):
    from studies.cli import main
    from studies.lmi_command import CSV_COLUMNS

    out = tmp_path / f"p{suffix}"
    beta = "0.1" if suffix == ".json" else "0:0.1:0.1"
    args = ["lmi", "--robots", "2", "--beta", beta, "--formulation", formulation, "--structure", structure,
            "--quiet", "--out", str(out)]
    assert main(args) == 0
    text = out.read_text()
    if suffix == ".json":
        d = strict_loads(text)
        assert d["formulation"] == formulation and d["structure"] == structure
        assert isinstance(d["feasible"], bool) and np.array(d["P"]).shape == (2, 4, 4)
    else:
        rows = list(csv.DictReader(text.splitlines()))
        assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 2
        for r in rows:
            strict_loads(json.dumps(r))
            assert r["feasible"] in ("True", "False") and r["formulation"] == formulation


def test_cli_records_the_checks(tmp_path):
    from studies.cli import main

    out = tmp_path / "p.json"
    assert main(["lmi", "--robots", "2", "--preset", "consistent", "--beta", "0.5", "--quiet", "--out", str(out)]) == 0
    d = strict_loads(out.read_text())
    assert d["feasible"] is True and d["checks"]["mean_square_radius"] < 1
    for key in ("mc_decay_rate", "mc_decay_low", "mc_decay_high", "closed_loop_ok", "closed_loop_rate"):
        assert key in d["checks"]
    csv_out = tmp_path / "s.csv"
    assert main(["lmi", "--robots", "2", "--beta", "0:1:0.5", "--quiet", "--out", str(csv_out)]) == 0
    rows = list(csv.DictReader(csv_out.open()))
    assert [r["feasible"] for r in rows] == ["True", "False", "False"]
    assert float(rows[0]["mean_square_radius"]) < 1 and rows[1]["mean_square_radius"] == ""


@pytest.mark.parametrize("bad", [["--formulation", "discrete"], ["--structure", "full", "--robots", "6"],
                                 ["--beta", "0:1:0"], ["--beta", "1:0:0.1"], ["--beta", "1.5"],
                                 ["--robots", "2000"], ["--robots", "100", "--route", "direct"],
                                 ["--route", "decomposed", "--structure", "full"],
                                 ["--route", "decomposed", "--formulation", "continuous"]])
def test_cli_bad_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, bad):
    from studies.cli import main

    target = tmp_path / ("bad.csv" if any(":" in a for a in bad) else "bad.json")
    args = ["lmi", "--robots", "2", *bad, "--quiet", "--out", str(target)]
    assert main(args) == 2
    assert not target.exists()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err


@pytest.mark.parametrize("text,expected", [("0.1", [0.1]), ("0:1:0.1", [round(0.1 * k, 12) for k in range(11)]),
                                           ("0:0.3:0.1", [0.0, 0.1, 0.2, 0.3]), ("0.5:0.5:0.1", [0.5])])
def test_parse_range(text, expected):
    from studies.lmi_command import parse_range
    assert parse_range(text, "--beta") == expected


@pytest.mark.parametrize("text", ["0:1:0", "1:0:0.1", "a", "0:1", "0:1:-0.1", "nan"])
def test_parse_range_rejects(text):
    from studies.lmi_command import parse_range
    with pytest.raises(ConfigError):
        parse_range(text, "--beta")


def test_strict_json_converter():
    from studies.lmi_command import strict

    doc = strict({"a": np.bool_(True), "b": np.float64("nan"), "c": [np.inf, 1.0], "d": np.arange(2)})
    assert json.dumps(doc, allow_nan=False) == '{"a": true, "b": null, "c": [null, 1.0], "d": [0, 1]}'


# ----------------------------------------------------------------------------- large teams
def test_chordal_decomposition_known_answer():
    # min t s.t. A + t I >= 0 for a banded A: t* = -lambda_min(A), solved through the cliques
    import scipy.sparse as sp
    from workbench.certificates import large, sdp

    rng = np.random.default_rng(0)
    n = 60
    A = sp.diags([rng.standard_normal(n - k) for k in (0, 1, 2)], [0, -1, -2]).toarray()
    A = A + np.tril(A, -1).T
    i, j = np.tril_indices(n)
    keep = A[i, j] != 0
    i, j = i[keep], j[keep]
    L = sdp.SparseLMI(n, i, j, sp.csr_matrix(((i == j).astype(float), (np.arange(len(i)), np.zeros(len(i), int))),
                                             shape=(len(i), 1)), A[i, j])
    cliques = large.elimination_order_and_cliques(i, j, n)
    assert 1 < len(cliques) and max(len(c) for c in cliques) <= 4          # the band's cliques, not one cone
    status, x, info = large.chordal_sdp(L, np.array([1.0]), sp.csr_matrix((0, 1)), np.zeros(0), [])
    assert status == "optimal" and x[0] == pytest.approx(-np.linalg.eigvalsh(A).min(), abs=1e-6)
    assert info["cliques"] == len(cliques)


def test_sparse_full_team_checks_agree_with_the_dense_ones():
    from workbench.certificates import large

    p = problem(6, "consistent", 0.5)
    s = tp.synthesise_problem(p, closed_loop=False)
    team = team_of(p)
    tau = large.largest_margin(team, s.P, s.K_s_global)
    assert tau == pytest.approx(-s.residuals["lmi_max_eig"], rel=2e-3)
    J, nx = large.joint_form(team, s.P, s.K_s_global)
    assert large.negative_definite(J) == (np.linalg.eigvalsh(J.toarray()).max() < 0)
    assert not large.negative_definite(J + 1.01 * abs(np.linalg.eigvalsh(J.toarray()).max()) * np.eye(J.shape[0]))
    bound = large.radius_bound(team, s.P, s.K_s_global, s.K_a_global)
    assert s.checks["mean_square_radius"] <= bound * (1 + 1e-6)


def test_decomposed_route_certifies_on_the_full_team():
    # 24 robots > DIRECT_MAX: the auto route decomposes, then checks on the full team; the dense
    # recomputation of condition (1) agrees and the penalty is what the back-ends get.
    from workbench.certificates import mean_square as ms

    p = problem(24, "paper", 0.0, "chain")
    s = tp.synthesise_problem(p)
    assert s.residuals["route"] == "decomposed" and s.feasible, s.reason
    res, _ = ms.verify(team_of(p), s.P, s.K_s_global.toarray())
    assert res["lmi_max_eig"] < 0 and res["lmi_max_eig"] == pytest.approx(s.residuals["lmi_max_eig"], rel=2e-3)
    assert s.checks["mean_square_radius"] < 1 and s.checks["closed_loop_ok"]
    direct = tp.synthesise_problem(p, route="direct", closed_loop=False)
    assert direct.feasible
    # the decomposition is exact: the same optimum up to the solvers' accuracy (or stage 2's re-solve)
    assert np.linalg.eigvalsh(s.P).max() == pytest.approx(np.linalg.eigvalsh(direct.P).max(), rel=0.05)


def test_terminal_penalty_beyond_the_largest_certified_team_is_robot_local():
    t = tp.terminal_penalty(problem(tp.LARGE_MAX + 1, "consistent", 0.5, "chain"))
    assert t.P.shape == (tp.LARGE_MAX + 1, 4, 4) and not t.feasible and "LARGE_MAX" in t.reason
    assert np.all(np.linalg.eigvalsh(t.P) > 0) and t.K_s is None


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["paper", "chain"])
def test_hundred_robot_certificate_passes_the_full_team_check(graph):
    p = problem(100, "paper", 0.0, graph)
    s = tp.synthesise_problem(p)
    assert s.feasible, s.reason
    assert s.residuals["lmi_max_eig"] < 0 and s.checks["mean_square_radius"] < 1 and s.checks["closed_loop_ok"]
