"""The unicycle's certificates are unchanged by the refactoring of the certificate modules:
P, K_s and the margins equal those recorded at commit d395fe4 (``tests/data``), on 2-6 robots,
for both formulations, the block and full structures and the fixed attacker (direct route),
with the bound of that commit (p_max 1e4).  The default is 1e5 since: it moves these feasible
certificates by at most 1.5e-3 relative in P (most by less than 1e-5), and no feasibility.

What "equal" can mean here.  The values come out of an interior-point SDP (Clarabel, through
cvxpy) whose iterates depend on the BLAS kernels and on Clarabel's own CPU dispatch, so a value
recorded on one CPU is reproduced on another only to the accuracy the solver promises, never to
the last bits.  The promise is read from the settings the certificate code hands to Clarabel
(captured in the test, not copied): at status ``optimal`` the relative duality gap and the
feasibility residuals are below ``tol_gap_rel`` / ``tol_feas``; at ``optimal_inaccurate`` only
below Clarabel's ``reduced_tol_*``.  Call the larger of the two relevant tolerances eps.

- X.  An SDP's error bound (Sturm, "Error bounds for linear matrix inequalities", SIAM J.
  Optim. 2000) has exponent 1/2 when the optimum is not strictly complementary (degree of
  singularity 1; the objective max tr X leaves whole faces of near-optimal X here): an iterate
  within eps of optimality and feasibility is within O(sqrt(eps)) ||X|| of the optimal set.
- P = X^-1 (blocks of it).  The relative error of an inverse is at most cond(X) times that of
  X (to first order), so ||P - P_rec||_max <= 2 cond(X) sqrt(eps) ||P_rec||_max: one sqrt(eps)
  for this solve, one for the recorded one (the fixture has no status; a case that reaches full
  accuracy here is taken to have reached it when recorded).  With eps = 1e-10 and cond(X) of
  5-220 this allows 1e-4 to 4e-3 relative; a refactoring error moves P by O(1).
- K_s.  Block continuous: K_s = -R_s^-1 B' P, and the full structure's gain is the same linear
  map of P_global, so the same relative bound holds.  The mean-square K_s is the SDP's own
  structured gain Y X^-1: the objective does not involve Y, so Y ranges over a face of optimal
  solutions and the solver's tolerances do not bound it; its value is not pinned, its
  certifying property is (the recomputed inequality is part of ``feasible``).  (An
  interior-point method converges to the analytic centre of that face, but the gap does not
  measure how close it gets: the spread across CPUs is larger than P's.)
- Margins tau and lambda_max of the recomputed inequality.  They are eigenvalues of a matrix
  L(P) = P A + A' P + Q - P S P (S = B (R_s^-1 + beta R_a^-1) B'), so by Weyl's inequality they
  move by at most ||dL|| <= 2 ||dP|| (||A|| + ||S|| ||P||), times the largest listener weight.

A case whose bound exceeds the values themselves (an inaccurate solve of an ill-conditioned X)
pins nothing but the verdict, and says so by its bound: that is what such a solve guarantees.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench import AttackSpec, Problem
from workbench import terminal_penalty as tp
from workbench.graph import Graph
from workbench.problem import Costs

from pinning import capture_solves, p_accuracy

#: The bound P_i <= p_max I at commit d395fe4.
RECORDED_P_MAX = 1e4
CASES = json.loads((Path(__file__).parent / "data" / "certificates_d395fe4.json").read_text())["cases"]

pytestmark = pytest.mark.pinned


def _id(c):
    return f"{c['formulation']}-{c['robots']}-{c.get('structure', 'block')}-{c.get('attacker', 'worst')}-{c['graph']}"


def _slow(c):
    return c["robots"] == 6 or (c["robots"] == 4 and c.get("structure") == "full")


@pytest.mark.parametrize("case", [pytest.param(c, id=_id(c), marks=[pytest.mark.slow] if _slow(c) else [])
                                  for c in CASES])
def test_certificate_equals_the_recorded_one(case, monkeypatch):
    model = "linear" if case.get("attacker") == "fixed" else "none"
    p = Problem(robots=case["robots"], costs=Costs(preset=case["preset"]),
                attack=AttackSpec(probability=case["beta"], model=model), graph=Graph(preset=case["graph"]))
    solves = capture_solves(monkeypatch)
    s = tp.synthesise_problem(p, formulation=case["formulation"], structure=case.get("structure", "block"),
                              attacker=case.get("attacker", "worst"), closed_loop=False, route="direct",
                              p_max=RECORDED_P_MAX)
    assert s.feasible == case["feasible"]
    assert len(solves) == 1 and solves[0][1] == s.status
    rtol = p_accuracy(s, solves[0])

    P_rec = np.array(case["P"])
    scale_P = np.abs(P_rec).max()
    assert np.abs(s.P - P_rec).max() <= rtol * scale_P

    if case["formulation"] == "continuous":
        K_rec = np.array(case["K_s"])
        assert np.abs(s.K_s - K_rec).max() <= rtol * np.abs(K_rec).max()
    else:
        assert s.K_s.shape == np.shape(case["K_s"]) and np.isfinite(s.K_s).all()

    A_n, B = p.linearise(0.0)
    c = p.costs
    norm_A = np.linalg.norm(A_n, 2, axis=(1, 2)).max()
    norm_S = np.linalg.norm(B, 2, axis=(1, 2)).max() ** 2 * (
        np.linalg.norm(np.linalg.inv(c.R_s), 2) + np.linalg.norm(np.linalg.inv(c.R_a), 2))
    norm_P = np.linalg.norm(P_rec, 2, axis=(1, 2)).max()
    listeners = case["robots"]              # a robot's weight in the team inequality is at most M
    margin_tol = 2 * rtol * norm_P * (norm_A + norm_S * norm_P) * listeners
    assert abs(s.tau - case["tau"]) <= margin_tol
    assert abs(s.residuals["lmi_max_eig"] - case["lmi_max_eig"]) <= margin_tol
