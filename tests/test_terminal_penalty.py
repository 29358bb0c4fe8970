"""Terminal-penalty LMI: Riccati agreement, independent verification, presets, structure, CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from workbench import AttackSpec, Problem
from workbench.errors import ConfigError
from workbench.graph import Graph
from workbench.problem import Costs
from workbench import terminal_penalty as tp


def problem(m=2, preset="paper", beta=0.1, graph="paper"):
    return Problem(robots=m, costs=Costs(preset=preset), attack=AttackSpec(probability=beta), graph=Graph(preset=graph))


def riccati_X(p, margin=tp.MARGIN):
    """P_+^-1 of the game Riccati equation of the centralised linearisation, with Q + tau D."""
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
def test_full_structure_matches_game_riccati(preset, beta, m):
    # Comparable quantity: X = P^-1. The stabilising Riccati solution is the least P of the
    # inequality, so max trace(X) over the dense LMI returns X_+ = P_+^-1.
    p = problem(m, preset, beta)
    X_ref, _ = riccati_X(p)
    s = tp.synthesise_problem(p, structure="full")
    assert s.feasible
    assert np.linalg.norm(s.X - X_ref) / np.linalg.norm(X_ref) < 1e-6


def test_single_robot_block_equals_riccati():
    # one robot: block-diagonal X is the full X, so the distributed certificate is the Riccati one
    p = problem(1, "consistent", 0.3)
    X_ref, P_ref = riccati_X(p)
    s = tp.synthesise_problem(p)
    assert s.feasible
    assert np.linalg.norm(np.linalg.inv(s.P[0]) - X_ref) / np.linalg.norm(X_ref) < 1e-6


def test_block_certificate_is_more_conservative():
    p = problem(2, "paper", 0.1)
    X_ref, _ = riccati_X(p)
    s = tp.synthesise_problem(p)
    assert np.linalg.eigvalsh(X_ref - s.X).min() > -1e-8      # X_block <= X_+  (P_block >= P_+)


@pytest.mark.parametrize("preset,beta,m", [("paper", 0.1, 2), ("consistent", 0.7, 3), ("consistent", 0.4, 4)])
def test_certificate_passes_independent_recomputation(preset, beta, m):
    p = problem(m, preset, beta)
    s = tp.synthesise_problem(p)
    assert s.feasible and s.tau > 0
    A_n, B = p.linearise()
    c = p.coupling(0.0)
    n = p.neighbourhood_dim
    # recompute L_i from scratch, per robot, in the paper's notation
    T = np.hstack([np.eye(4), np.zeros((4, n - 4))])
    Rs, Ra, Q = p.costs.R_s, p.costs.R_a, p.Q
    G = np.zeros((4 * m, 4 * m))
    Gam = np.zeros((4 * m, 4 * m))
    idx, real = tp.selection(c)
    for i in range(m):
        E = np.zeros((n, 4 * m))
        for slot in range(idx.shape[1]):
            if real[i, slot]:
                E[4 * slot:4 * slot + 4, 4 * idx[i, slot]:4 * idx[i, slot] + 4] = np.eye(4)
        Ks, Ka, P = s.K_s[i], s.K_a[i], s.P[i]
        M_ = T.T @ P @ (A_n[i] + B[i] @ Ks + beta * B[i] @ Ka)
        Qs = Q + Ks.T @ Rs @ Ks - beta * Ka.T @ Ra @ Ka
        L = M_ + M_.T + Qs
        assert np.linalg.eigvalsh(L + s.tau * np.eye(n) - s.Gamma[i]).max() <= 1e-9
        G += E.T @ (L + s.tau * np.eye(n)) @ E
        Gam += E.T @ s.Gamma[i] @ E
        assert np.linalg.eigvalsh(P).min() > 0
        # the attacker is the game's maximiser, not a weak one
        np.testing.assert_allclose(Ka[:, :4], np.linalg.solve(Ra, B[i].T @ P), atol=1e-12)
    assert np.linalg.eigvalsh(Gam).max() <= 1e-9
    assert np.linalg.eigvalsh(G).max() < 0
    assert np.isclose(np.linalg.eigvalsh(G).max(), s.residuals["lmi_max_eig"], atol=1e-9)
    assert s.residuals["min_eig_Qstar"] > 0
    assert s.residuals["spectral_abscissa"] < 0


@pytest.mark.parametrize("beta", [0.2, 0.3, 0.5, 1.0])
def test_paper_preset_structurally_infeasible(beta):
    s = tp.synthesise_problem(problem(2, "paper", beta))
    assert not s.feasible and s.status == "structural"
    assert "R_s^-1 - beta R_a^-1 is not positive definite" in s.reason and "0.5 I" in s.reason and "0.1 I" in s.reason


def test_paper_preset_feasible_at_0_1():
    s = tp.synthesise_problem(problem(2, "paper", 0.1))
    assert s.feasible and s.reason == ""


def test_consistent_preset_feasible_for_every_beta():
    for beta in np.round(np.arange(0, 1.0001, 0.1), 10):
        s = tp.synthesise_problem(problem(2, "consistent", float(beta)))
        assert s.feasible, (beta, s.reason)
        assert s.residuals["lmi_max_eig"] < 0 and s.residuals["min_eig_Qstar"] > 0


@pytest.mark.parametrize("graph,m", [("paper", 4), ("chain", 4), ("ring", 4)])
def test_gain_has_zero_blocks_off_the_graph(graph, m):
    p = problem(m, "consistent", 0.5, graph)
    s = tp.synthesise_problem(p)
    assert s.feasible
    adj, _ = p.graph.matrices(m)
    allowed = (adj != 0) | np.eye(m, dtype=bool)
    for K in (s.K_s_global, tp.globalise_gain(s.K_s, p.coupling(0.0))):
        blocks = np.abs(K.reshape(m, 2, m, 4)).max(axis=(1, 3))
        assert np.all(blocks[~allowed] == 0.0)
    assert s.residuals["lmi_max_eig_sdp_gain"] < 0          # the SDP's own structured gain certifies too


def test_fixed_attacker_mode_is_labelled():
    s = tp.synthesise_problem(problem(2, "consistent", 0.3), attacker="fixed")
    assert "FIXED" in s.attacker


def test_structural_reason_needs_nonpositive_N():
    assert tp.attack_dominance_reason(0.5 * np.eye(2), 0.1 * np.eye(2), [0.1]) == ""
    assert tp.attack_dominance_reason(0.5 * np.eye(2), 0.1 * np.eye(2), [0.2]) != ""


def test_unstabilisable_mode_is_explained():
    A = np.zeros((2, 2))
    B = np.array([[1.0], [0.0]])
    assert "not stabilisable" in tp.stabilisability_reason(A, B)


def test_terminal_penalty_entry_point_and_cache():
    p = problem(2, "paper", 0.1)
    t1 = tp.terminal_penalty(p)
    assert t1 is tp.terminal_penalty(p)
    assert t1.P.shape == (2, 4, 4) and t1.feasible and t1.details["mode"] == "direct"
    bad = tp.terminal_penalty(problem(2, "paper", 0.5))
    assert not bad.feasible and "not positive definite" in bad.reason and "defence-only" in bad.note
    assert np.all(np.linalg.eigvalsh(bad.P) > 0)


def test_terminal_penalty_large_team_returns_with_note():
    t = tp.terminal_penalty(problem(150, "consistent", 0.5))
    assert t.P.shape == (150, 4, 4) and t.details["mode"] == "representative"
    assert "representative" in t.note or "mapped" in t.note
    assert np.all(np.linalg.eigvalsh(t.P) > 0)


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


def test_cli_single_and_sweep(tmp_path):
    from studies.cli import main
    out = tmp_path / "p.json"
    assert main(["lmi", "--task", "formation", "--robots", "2", "--beta", "0.1", "--quiet", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["feasible"] is True and np.array(d["P"]).shape == (2, 4, 4) and "lmi_max_eig" in d["residuals"]
    csv_out = tmp_path / "s.csv"
    assert main(["lmi", "--robots", "2", "--beta", "0:1:0.5", "--quiet", "--out", str(csv_out)]) == 0
    rows = list(csv.DictReader(csv_out.open()))
    assert list(rows[0]) == ["beta", "feasible", "reason", "min_eig_P", "lmi_max_eig", "solve_ms"]
    assert [r["feasible"] for r in rows] == ["True", "False", "False"]
    for bad in (["--beta", "0:1:0"], ["--beta", "1:0:0.1"], ["--beta", "1.5"]):
        target = tmp_path / "bad.csv"
        assert main(["lmi", *bad, "--quiet", "--out", str(target)]) == 2
        assert not target.exists()
