"""`workbench run` end to end, and its bad-input contract (exit 2, one line, nothing written)."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from studies.cli import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "studies.cli", *args], capture_output=True, text=True)


def test_run_writes_all_outputs(tmp_path):
    out = tmp_path / "run"
    code = main(["run", "--task", "formation", "--robots", "4", "--beta", "0.5", "--controller", "lqr",
                 "--attack", "linear", "--seed", "1", "--duration", "3", "--out", str(out), "--quiet"])
    assert code == 0
    traj = pd.read_csv(out / "trajectory.csv")
    assert list(traj.columns) == ["t", "robot", "px", "py", "theta", "v", "x1", "x2", "x3", "x4",
                                  "us1", "us2", "ua1", "ua2", "beta_t", "r"]
    assert len(traj) == 4 * (60 + 1) and set(traj.robot) == {0, 1, 2, 3}
    metrics = pd.read_csv(out / "metrics.csv", keep_default_na=False, na_values=[""])
    from studies.sweep import RUN_COLUMNS

    assert list(metrics.columns[:len(RUN_COLUMNS)]) == list(RUN_COLUMNS)       # runs.csv's names and order
    row = metrics.loc[0]
    assert (row.controller, row.robots, row.beta, row.seed, row.attack, row.task) == ("lqr", 4, 0.5, 1, "linear",
                                                                                     "formation")
    assert row.status == "ok" and np.isfinite(row.IAE)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["attack"]["probability"] == 0.5 and manifest["seed"] == 1
    assert "numpy" in manifest["versions"] and "git_commit" in manifest
    assert (out / "trajectory.png").stat().st_size > 1000 and (out / "signals.png").stat().st_size > 1000
    assert manifest["warnings"] == []                                            # LQR cannot struggle


def test_summary_prints_dash_for_undefined_values(tmp_path, capsys):
    """A 1 s run never settles: its completion time is undefined and prints '-', never 'nan'."""
    out = tmp_path / "run"
    assert main(["run", "--duration", "1", "--beta", "1", "--attack", "linear", "--no-plot", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "completion - " in printed and "nan" not in printed
    assert np.isnan(pd.read_csv(out / "metrics.csv").loc[0, "completion_time"])


def test_frozen_with_no_learn_is_refused(tmp_path):
    res = run_cli("run", "--controller", "frozen", "--no-learn", "--out", str(tmp_path / "o"))
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "--no-learn" in lines[0] and "frozen never learns" in lines[0]
    assert not (tmp_path / "o").exists()


def test_solver_warnings_in_words():
    from studies.run_command import solver_warnings

    assert solver_warnings({"unconverged_fraction": 0.05, "qp_fallbacks": 0.0}, {}) == []      # 5 % is not above 5 %
    w = solver_warnings({"unconverged_fraction": 0.4, "attacked_solves": 10.0, "qp_fallbacks": 3.0,
                         "solver_failures": float("nan")}, {"terminal_penalty_feasible": False,
                                                              "terminal_penalty_note": "LMI infeasible"})
    assert w[0].startswith("40.0 % of the attacked solves of 10 did not converge")
    assert w[1] == "3 QP solves fell back to the backup QP solver"
    assert w[2] == "no terminal certificate: the terminal penalty is a fallback (LMI infeasible)" and len(w) == 3
    learner = {"terminal_penalty": {"used": True, "feasible": False, "reason": "attack dominates"}}
    assert solver_warnings({"learner_nonfinite": 2}, learner) == [
        "2 learner updates were not finite", "the learner's terminal penalty is not a certificate at this beta "
        "(attack dominates)"]
    assert solver_warnings({}, {"terminal_penalty": {"used": False, "feasible": False}}) == []


def test_progress_wrapper_counts_steps_and_changes_nothing():
    """The bar advances once per control step and the run is bit-identical without it."""
    from studies import runner
    from studies.run_command import ProgressAttack
    from workbench import config as wb_config

    class Bar:
        count = 0

        def update(self, k):
            self.count += k

    cfg = wb_config.from_dict({"robots": 3, "timing": {"duration": 1.0},
                               "attack": {"model": "linear", "probability": 0.5}, "seed": 4})
    plain = runner.run(cfg, "lqr")
    ctrl, attack = runner.build(cfg, "lqr")
    bar = Bar()
    wrapped = runner.run(cfg, "lqr", built=(ctrl, ProgressAttack(attack, bar)))
    assert bar.count == cfg.problem.timing.n_control
    np.testing.assert_array_equal(plain.trajectory.q, wrapped.trajectory.q)
    np.testing.assert_array_equal(plain.trajectory.u_a, wrapped.trajectory.u_a)


@pytest.mark.parametrize("args,field", [
    (["--beta", "1.5"], "attack.probability"),
    (["--robots", "0"], "robots"),
    (["--controller", "pid"], "controller"),
    (["--duration", "-1"], "timing.duration"),
    (["--config", "/nonexistent/file.toml"], "config"),
    (["--attack", "learned"], "attack.policy"),
    (["--task", "affine", "--robots", "7"], "robots"),
    (["--seed", "-3"], "--seed"),
])
def test_run_bad_input(tmp_path, args, field):
    out = tmp_path / "never"
    res = run_cli("run", "--out", str(out), *args)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in res.stderr
    assert not out.exists()


def test_run_bad_toml_and_unknown_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("robots = [1,\n")
    res = run_cli("run", "--config", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "not valid TOML" in res.stderr
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[timing]\nstepsize = 0.1\n")
    res = run_cli("run", "--config", str(unknown), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "timing.stepsize" in res.stderr
    assert not (tmp_path / "o").exists()


def test_unwritable_out_is_reported(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = run_cli("run", "--duration", "1", "--out", str(blocker / "sub"))
    assert res.returncode == 2 and "--out" in res.stderr
