"""The large-team certificate route: the direct Clarabel build against the cvxpy reference, the
clique cover (exact on tree-like graphs, a restriction on rings), other robot models, limits."""

from __future__ import annotations

import numpy as np
import pytest

from workbench import AttackSpec, Problem
from workbench import terminal_penalty as tp
from workbench.certificates import large
from workbench.certificates import mean_square as ms
from workbench.graph import Graph
from workbench.problem import Costs

TIGHT = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9}


def problem(m, graph="chain", beta=0.0, preset="paper", robot="unicycle"):
    return Problem(robots=m, costs=Costs(preset=preset), attack=AttackSpec(probability=beta), graph=Graph(preset=graph),
                   robot_kind=robot)


def team_of(p):
    A_n, B = p.linearise()
    c = p.costs
    return ms.SampledTeam.build(A_n, B, p.coupling(0.0), c.Q_block, c.R_s, c.R_a, p.beta, p.timing.control_interval)


def objective(X) -> float:
    """The block structure's objective, t + w mean tr X_i / NX with t = min_i lambda_min(X_i)."""
    nx = X.shape[1]
    return float(np.linalg.eigvalsh(X).min() + ms.TRACE_WEIGHT * np.trace(X, axis1=1, axis2=2).mean() / nx)


@pytest.mark.parametrize("graph,beta,preset", [("chain", 0.0, "paper"), ("paper", 0.3, "consistent")])
def test_direct_clarabel_build_equals_the_cvxpy_reference(graph, beta, preset):
    # the same LMI (2) and objective: once as one cvxpy cone (Clarabel decomposes it), once
    # built for Clarabel directly over the cliques of its chordal extension (exact: Agler)
    team = team_of(problem(5, graph, beta, preset))
    ref = ms.solve(team, margin=tp.MARGIN, p_max=tp.P_MAX)
    sol, info = large.solve_decomposed(team, margin=tp.MARGIN, p_max=tp.P_MAX, solver_options=TIGHT)
    assert info["cut_pairs"] == 0 and info["cliques"] > 1
    assert objective(sol.X) == pytest.approx(objective(ref.X), rel=1e-5)


def test_clique_cover_is_exact_on_tree_graphs_and_a_restriction_on_a_ring():
    for graph in ("chain", "paper"):
        prob = ms.build_lmi(team_of(problem(8, graph)), margin=tp.MARGIN)
        assert large.clique_cover(prob.lmi, prob.row_robot, team_of(problem(8, graph)).coupling)[1] == 0
    team = team_of(problem(8, "ring"))
    prob = ms.build_lmi(team, margin=tp.MARGIN)
    cliques, cut = large.clique_cover(prob.lmi, prob.row_robot, team.coupling)
    exact = large.elimination_order_and_cliques(prob.lmi.i, prob.lmi.j, prob.lmi.size)
    assert cut > 0 and max(map(len, cliques)) < max(map(len, exact))            # no fill across the ring
    nz = prob.nz
    A, b, cones, q = large._bounded_blocks(prob.X_params, np.bincount(prob.roles), nz + 1, nz, lower=True,
                                           bound=1.0 / tp.P_MAX, q_sign=-1.0, nx=team.nx, m=team.robots)
    st_cover, x_cover, _ = large.chordal_sdp(prob.lmi, q, A, b, cones, solver_options=TIGHT, cliques=cliques)
    st_exact, x_exact, _ = large.chordal_sdp(prob.lmi, q, A, b, cones, solver_options=TIGHT)
    assert st_cover == "optimal" and st_exact in ("optimal", "optimal_inaccurate")
    # a restriction: the cover's solution satisfies the undecomposed LMI (up to the solver's
    # feasibility tolerance), so its cliques sum to L(z) >= 0
    L = prob.lmi.dense(x_cover[:nz])
    assert np.linalg.eigvalsh(L).min() >= -1e-8 * np.abs(L).max()
    # and on this ring not a costly one: the optima agree to the solvers' accuracy (measured 1e-6
    # relative, on either side; the objectives are of order 0.04)
    X_cover, X_exact = prob.unpack(x_cover[:nz])[0], prob.unpack(x_exact[:nz])[0]
    assert objective(X_cover) == pytest.approx(objective(X_exact), rel=1e-4)


def test_ring_certificate_by_the_cover_passes_the_full_team_check():
    p = problem(10, "ring")
    s = tp.synthesise_problem(p, closed_loop=False, route="decomposed")
    assert s.feasible and s.residuals["route"] == "decomposed", s.reason
    assert "sufficient" in s.residuals["decomposition"]
    res, _ = ms.verify(team_of(p), s.P, s.K_s_global.toarray())     # dense recomputation, no decomposition
    assert res["lmi_max_eig"] < 0 and s.checks["mean_square_radius"] < 1


@pytest.mark.parametrize("beta,preset", [(0.0, "paper"), (0.3, "consistent")])
def test_kinematic_robot_certifies_through_the_decomposed_route(beta, preset):
    p = problem(4, "ring", beta, preset, robot="kinematic-unicycle")
    s = tp.synthesise_problem(p, route="decomposed")
    assert s.P.shape == (4, 3, 3) and s.K_s.shape[1] == 2
    assert s.feasible and s.inequality_holds, s.reason
    assert s.checks["mean_square_radius"] < 1 and s.checks["closed_loop_ok"]
    res, _ = ms.verify(team_of(p), s.P, s.K_s_global.toarray())
    assert res["lmi_max_eig"] < 0


def test_kinematic_robot_certifies_through_the_continuous_formulation():
    p = problem(4, "paper", 0.1, "consistent", robot="kinematic-unicycle")
    s = tp.synthesise_problem(p, formulation="continuous")
    assert s.P.shape == (4, 3, 3) and s.Gamma.shape == (4, 6, 6)
    assert s.feasible and s.inequality_holds, s.reason
    assert s.checks["mean_square_radius"] < 1 and s.checks["closed_loop_ok"]
    # the continuous inequality recomputed from the returned matrices, without the solver
    A_n, B = p.linearise()
    res = tp.verify(A_n, B, p.coupling(0.0), np.kron(np.eye(2), p.costs.Q_block), p.costs.R_s, p.costs.R_a, p.beta,
                    s.P, s.K_s, s.K_a, s.tau, s.Gamma)
    assert res["lmi_max_eig"] < 0 and res["min_eig_P"] > 0


def test_kinematic_learners_above_the_direct_route_get_a_certificate_not_robot_local_penalties():
    p = problem(tp.DIRECT_MAX + 2, "chain", robot="kinematic-unicycle")
    t = tp.terminal_penalty(p)
    assert t.details["mode"] == "decomposed" and t.feasible, t.reason
    assert t.P.shape == (tp.DIRECT_MAX + 2, 3, 3) and t.K_s is not None


@pytest.mark.parametrize("bad", [["--robots", "1001", "--route", "decomposed"], ["--robots", "61", "--route", "direct"],
                                 ["--robot", "kinematic-unicycle", "--robots", "9", "--structure", "full"]])
def test_too_large_team_for_the_route_is_one_line_exit_2_nothing_written(tmp_path, capsys, bad):
    from studies.cli import main

    target = tmp_path / "P.json"
    assert main(["lmi", "--beta", "0", *bad, "--quiet", "--out", str(target)]) == 2
    assert not target.exists()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "robots" in err


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_bad_p_max_is_one_line_exit_2_nothing_written(tmp_path, capsys, value):
    from studies.cli import main

    target = tmp_path / "P.json"
    assert main(["lmi", "--beta", "0", "--p-max", value, "--quiet", "--out", str(target)]) == 2
    assert not target.exists()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--p-max" in err


def test_p_max_bounds_the_certificate_and_a_failure_names_it():
    # the objective minimises max_i lambda_max(P_i), so a bound below the optimum is infeasible
    p = problem(tp.DIRECT_MAX + 10, "chain")
    s = tp.synthesise_problem(p, closed_loop=False)
    lam = s.residuals["max_eig_P"]
    assert s.feasible and lam <= tp.P_MAX
    loose = tp.synthesise_problem(p, closed_loop=False, p_max=1.5 * lam)
    assert loose.feasible and loose.residuals["max_eig_P"] <= 1.5 * lam
    tight = tp.synthesise_problem(p, closed_loop=False, p_max=0.5 * lam)
    assert not tight.feasible and f"p_max = {0.5 * lam:g}" in tight.reason


@pytest.mark.parametrize("p_max", [5.0, 8.0])
def test_no_certificate_exceeds_the_bound_it_was_asked_for(p_max):
    # a solver stopping on a numerical error can leave a P that passes the full-team check but
    # exceeds p_max (it did at 4 robots of the attacked paper graph: lambda_max 13.7 for p_max 5)
    s = tp.synthesise_problem(problem(4, "paper", beta=0.5, preset="consistent"), route="decomposed", p_max=p_max,
                              closed_loop=False)
    assert not s.feasible or s.residuals["max_eig_P"] <= p_max * (1 + 1e-5)
    if not s.feasible:
        assert f"p_max = {p_max:g}" in s.reason


def test_direct_route_failure_names_a_non_default_p_max_and_the_api_rejects_a_bad_one():
    p = problem(2, "chain")
    s = tp.synthesise_problem(p, closed_loop=False, p_max=1.0)   # below min eig P = 1.1 of the default
    assert not s.feasible and "p_max = 1" in s.reason
    # an infeasible status whose canned words mention p_max I still gets the value named
    s = tp.synthesise_problem(problem(2, "paper", preset="consistent"), closed_loop=False, p_max=1e-3)
    assert s.status == "infeasible" and "p_max = 0.001" in s.reason
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="p_max"):
            tp.synthesise_problem(p, closed_loop=False, p_max=bad)


def test_the_back_ends_penalty_takes_the_problems_terminal_bound(tmp_path, capsys):
    from studies.cli import main

    assert tp.terminal_penalty(problem(2, "chain")).feasible
    tight = Problem(robots=2, costs=Costs(terminal_bound=1.0), graph=Graph(preset="chain"))
    t = tp.terminal_penalty(tight)
    assert not t.feasible and "p_max = 1" in t.reason
    bad = tmp_path / "bad.toml"
    bad.write_text("[costs]\nterminal_bound = 0\n")
    target = tmp_path / "P.json"
    assert main(["lmi", "--beta", "0", "--config", str(bad), "--quiet", "--out", str(target)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "costs.terminal_bound" in err and not target.exists()


def test_a_radius_bound_at_or_above_one_is_reported_as_not_verified_not_as_contradicted():
    # above EXACT_RADIUS_MAX states only a bound c on the radius is computed: c >= 1 decides
    # nothing, so the certificate is refused as unverified (attacked paper graph, 42 robots)
    s = tp.synthesise_problem(problem(42, "paper", beta=0.5, preset="consistent"), closed_loop=False)
    c = s.checks
    assert s.inequality_holds and c["mean_square_radius_is_bound"] and c["mean_square_radius"] >= 1
    assert not s.feasible and "not verified" in s.reason and "contradicts" not in s.reason


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["paper", "chain", "ring"])
def test_thousand_robot_certificate_passes_the_full_team_check(graph):
    # at the default bound, also the ring (its block-diagonal P needs lambda_max 1.17e4, above
    # the former default 1e4: docs/measurements.md section 4)
    s = tp.synthesise_problem(problem(1000, graph), closed_loop=False)
    assert s.feasible, s.reason
    assert s.residuals["lmi_max_eig"] < 0 and s.residuals["max_eig_P"] <= tp.P_MAX


@pytest.mark.parametrize("name", ["c.json", "c.csv"])
def test_lmi_never_writes_over_its_own_config(tmp_path, capsys, name):
    from studies.cli import main

    config = tmp_path / name
    config.write_text("robots = 2\n")
    beta = "0:0.1:0.1" if name.endswith(".csv") else "0.1"
    assert main(["lmi", "--config", str(config), "--beta", beta, "--out", str(config), "--force", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err and "--config" in err
    assert config.read_text() == "robots = 2\n"
