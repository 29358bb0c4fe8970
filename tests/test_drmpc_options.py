"""DRMPC's ``ipopt_options`` / ``sqp_options`` are checked where the settings are built, against
IPOPT's and CasADi's own option lists (solvers/drmpc/options.py): a bad option is one
ConfigError naming it, before any solver is built or anything written; good ones reach the
solvers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from solvers.drmpc import DRMPCController
from solvers.drmpc.options import ipopt_documentation, sqpmethod_option_types
from solvers.registry import make_controller
from workbench import Problem, Timing, simulate
from workbench.errors import ConfigError, ConfigTypeError

BAD = [
    # (option table, offending field, words the message must contain)
    ({"ipopt_options": {"foo": 1}}, "ipopt_options.foo", "unknown IPOPT option"),
    ({"ipopt_options": {"max_itr": 3}}, "ipopt_options.max_itr", "did you mean 'max_iter'"),
    ({"ipopt_options": {"max_iter": "abc"}}, "ipopt_options.max_iter", "must be an integer >= 0, got 'abc'"),
    ({"ipopt_options": {"max_iter": -5}}, "ipopt_options.max_iter", "must be an integer >= 0, got -5"),
    ({"ipopt_options": {"max_iter": 5.5}}, "ipopt_options.max_iter", "must be an integer >= 0, got 5.5"),
    ({"ipopt_options": {"tol": -1.0}}, "ipopt_options.tol", "must be a number > 0"),
    ({"ipopt_options": {"print_level": 99}}, "ipopt_options.print_level", "in [0, 12]"),
    ({"ipopt_options": {"mu_strategy": "adaptve"}}, "ipopt_options.mu_strategy", "did you mean 'adaptive'"),
    ({"ipopt_options": {"warm_start_init_point": True}}, "ipopt_options.warm_start_init_point", "'yes' / 'no'"),
    ({"ipopt_options": {"sub": {"a": 1}}}, "ipopt_options.sub", "got a table"),
    ({"ipopt_options": {"max_iter": 50, "foo": 1}}, "ipopt_options.foo", "unknown IPOPT option"),
    ({"sqp_options": {"foo": 1}}, "sqp_options.foo", "unknown sqpmethod option"),
    ({"sqp_options": {"max_itr": 3}}, "sqp_options.max_itr", "did you mean 'max_iter'"),
    ({"sqp_options": {"max_iter": "abc"}}, "sqp_options.max_iter", "must be an integer, got 'abc'"),
    ({"sqp_options": {"max_iter": -5}}, "sqp_options.max_iter", "[0, inf], got -5"),
    ({"sqp_options": {"merit_memory": 0}}, "sqp_options.merit_memory", "[1, inf], got 0"),  # SIGFPE in CasADi
    ({"sqp_options": {"print_header": "yes"}}, "sqp_options.print_header", "must be true or false"),
    ({"sqp_options": {"sub": {"a": 1}}}, "sqp_options.sub", "unknown sqpmethod option"),
    ({"sqp_options": {"qpsol": "foo"}}, "sqp_options.qpsol", "Plugin 'foo' is not found"),
    ({"sqp_options": {"qpsol_options": {"bar": 1}}}, "sqp_options.qpsol_options", "Unknown option: bar"),
    ({"sqp_options": {"hess_lag": "x"}}, "sqp_options.hess_lag", "cannot be set from a configuration"),
]


@pytest.mark.parametrize("options, field, words", BAD, ids=[b[1] + "=" + repr(b[0]) for b in BAD])
def test_bad_solver_option_is_one_error_naming_it(options, field, words, capfd):
    """Each bad option: one ConfigError named ``controller.drmpc.<table>.<option>``, one line,
    and nothing printed by CasADi or IPOPT (IPOPT prints its option documentation on a refusal)."""
    with pytest.raises(ConfigError) as info:
        make_controller("drmpc", solver="ipopt", **options)
    assert info.value.field == f"controller.drmpc.{field}"
    message = str(info.value)
    assert words in message and "\n" not in message
    assert message.startswith(f"controller.drmpc.{field}: ")
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_type_errors_are_config_type_errors():
    for options in ({"ipopt_options": {"max_iter": "abc"}}, {"sqp_options": {"max_iter": "abc"}},
                    {"ipopt_options": {"sub": {}}}):
        with pytest.raises(ConfigTypeError):
            DRMPCController(**options)


def test_option_lists_come_from_the_libraries():
    """IPOPT's parsed documentation and CasADi's sqpmethod option types agree with the values
    the libraries document (IPOPT: max_iter integer, 0 <= max_iter; tol real, 0 < tol;
    mu_strategy monotone / adaptive)."""
    docs = ipopt_documentation()
    assert docs["max_iter"].kind == "integer" and docs["max_iter"].bounds == "0 <= max_iter"
    assert docs["tol"].kind == "real" and docs["tol"].bounds == "0 < tol"
    assert docs["mu_strategy"].values == ("monotone", "adaptive")
    types = sqpmethod_option_types()
    assert types["max_iter"] == "OT_INT" and types["tol_pr"] == "OT_DOUBLE" and types["qpsol_options"] == "OT_DICT"
    assert types["expand"] == "OT_BOOL"          # generic nlpsol options are included


@pytest.mark.parametrize("solver, table", [("ipopt", "ipopt_options"), ("sqp", "sqp_options")])
def test_valid_options_reach_the_solver(solver, table):
    """max_iter = 1 alone makes every solve fail (test_drmpc.py); the table's max_iter = 50
    overrides it, so the same run has no failure, and the table is kept as given."""
    p = Problem(robots=2, timing=Timing(duration=0.25))
    c = make_controller("drmpc", solver=solver, max_iter=1, **{table: {"max_iter": 50}})
    assert getattr(c.settings, table) == {"max_iter": 50}
    traj = simulate(p, c, np.random.default_rng(5))
    assert traj.status == "ok" and c.summary()["solver_failures"] == 0
    assert c.summary()["ipopt_iter_median"] > 1


def test_cli_bad_option_exits_2_in_one_line_and_writes_nothing(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[controller.drmpc]\nsolver = "ipopt"\nipopt_options = {"foo" = 1}\n')
    out = tmp_path / "D"
    r = subprocess.run([sys.executable, "-m", "studies.cli", "run", "--controller", "drmpc", "--config", str(config),
                        "--duration", "1", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: controller.drmpc.ipopt_options.foo: unknown IPOPT option")
    assert r.stdout == "" and not out.exists()
