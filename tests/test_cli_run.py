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
    metrics = pd.read_csv(out / "metrics.csv")
    assert metrics.loc[0, "status"] == "ok" and np.isfinite(metrics.loc[0, "iae"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["attack"]["probability"] == 0.5 and manifest["seed"] == 1
    assert "numpy" in manifest["versions"] and "git_commit" in manifest
    assert (out / "trajectory.png").stat().st_size > 1000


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
