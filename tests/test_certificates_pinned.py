"""The unicycle's certificates are unchanged by the refactoring of the certificate modules:
P, K_s and the margins equal those recorded at commit d395fe4 (``tests/data``), on 2-6 robots,
for both formulations, the block and full structures and the fixed attacker (direct route),
with the bound of that commit (p_max 1e4).  The default is 1e5 since: it moves these feasible
certificates by at most 1.5e-3 relative in P (most by less than 1e-5), and no feasibility."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench import AttackSpec, Problem
from workbench import terminal_penalty as tp
from workbench.graph import Graph
from workbench.problem import Costs

#: The bound P_i <= p_max I at commit d395fe4.
RECORDED_P_MAX = 1e4
CASES = json.loads((Path(__file__).parent / "data" / "certificates_d395fe4.json").read_text())["cases"]


def _id(c):
    return f"{c['formulation']}-{c['robots']}-{c.get('structure', 'block')}-{c.get('attacker', 'worst')}-{c['graph']}"


def _slow(c):
    return c["robots"] == 6 or (c["robots"] == 4 and c.get("structure") == "full")


@pytest.mark.parametrize("case", [pytest.param(c, id=_id(c), marks=[pytest.mark.slow] if _slow(c) else [])
                                  for c in CASES])
def test_certificate_equals_the_recorded_one(case):
    model = "linear" if case.get("attacker") == "fixed" else "none"
    p = Problem(robots=case["robots"], costs=Costs(preset=case["preset"]),
                attack=AttackSpec(probability=case["beta"], model=model), graph=Graph(preset=case["graph"]))
    s = tp.synthesise_problem(p, formulation=case["formulation"], structure=case.get("structure", "block"),
                              attacker=case.get("attacker", "worst"), closed_loop=False, route="direct",
                              p_max=RECORDED_P_MAX)
    assert s.feasible == case["feasible"]
    np.testing.assert_allclose(s.P, np.array(case["P"]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s.K_s, np.array(case["K_s"]), rtol=1e-9, atol=1e-12)
    assert s.tau == pytest.approx(case["tau"], rel=1e-9, abs=1e-15)
    assert s.residuals["lmi_max_eig"] == pytest.approx(case["lmi_max_eig"], rel=1e-9, abs=1e-15)
