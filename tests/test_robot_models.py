"""Robot models: the unicycle's numbers are unchanged by the move to ``workbench.robots``, and the
kinematic unicycle passes the model tests the 4-state one passes.

``tests/data/unicycle_before.npz`` holds trajectories recorded on the code before the robot
models were introduced (the commit is stored in the file; the capture script replays ``RUNS``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from workbench import AttackSpec, Problem, Timing, simulate
from solvers import make_controller

BEFORE = Path(__file__).parent / "data" / "unicycle_before.npz"

RUNS = [
    # name, controller, options, robots, attack model, beta
    ("lqr_2", "lqr", {}, 2, "none", 0.0),
    ("lqr_3_linear", "lqr", {}, 3, "linear", 0.5),
    ("dslc_2_c", "dslc", {"kernel": "c"}, 2, "none", 0.0),
    ("dslc_3_linear_c", "dslc", {"kernel": "c"}, 3, "linear", 0.5),
    ("dslc_3_linear_numpy", "dslc", {"kernel": "numpy"}, 3, "linear", 0.5),
    ("drhrl_2_linear_c", "drhrl", {"kernel": "c"}, 2, "linear", 0.5),
    ("drhrl_2_numpy", "drhrl", {"kernel": "numpy"}, 2, "none", 0.0),
    ("frozen_3_linear", "frozen", {}, 3, "linear", 0.5),
    ("drmpc_2_c", "drmpc", {"kernel": "c"}, 2, "linear", 0.5),
    ("drmpc_2_casadi", "drmpc", {"kernel": "casadi"}, 2, "none", 0.0),
]
FIELDS = ("t", "q", "x", "x_n", "q_ref", "u_s", "u_a", "beta_t", "r")


@pytest.fixture(scope="module")
def before():
    with np.load(BEFORE) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("spec", RUNS, ids=[r[0] for r in RUNS])
def test_unicycle_trajectories_unchanged(spec, before, request):
    name, controller, options, robots, attack, beta = spec
    if options.get("kernel") == "c":
        request.getfixturevalue("compiler")
    problem = Problem(robots=robots, timing=Timing(duration=1.0), attack=AttackSpec(model=attack, probability=beta))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)   # kernel="c" warns if it falls back
        traj = simulate(problem, make_controller(controller, **options), np.random.default_rng(3))
    assert traj.status == "ok"
    for f in FIELDS:
        old, new = before[f"{name}/{f}"], np.asarray(getattr(traj, f))
        assert new.shape == old.shape, f
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-12, err_msg=f"{name}: {f}")
