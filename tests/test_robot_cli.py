"""The robot model from the command line: ``--robot`` on every problem command, and policies
that carry their robot kind across commands."""

from __future__ import annotations

import json

import pytest

from studies.cli import main


def _one_line(capsys, field):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and "Traceback" not in err[0], err
    return err[0]


def test_kinematic_run_writes_its_own_columns(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--robot", "kinematic-unicycle", "--robots", "3", "--controller", "lqr", "--duration", "0.5",
                 "--no-plot", "--quiet", "--out", str(out)]) == 0
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["t", "robot", "px", "py", "theta"]
    assert "x3" in header and "x4" not in header and "v" not in header
    assert json.loads((out / "manifest.json").read_text())["config"]["robot"]["kind"] == "kinematic-unicycle"


def test_a_policy_is_deployed_only_on_its_robot_kind(tmp_path, capsys):
    pol = tmp_path / "k.npz"
    assert main(["train", "--robot", "kinematic-unicycle", "--controller", "dslc", "--duration", "0.5",
                 "--out", str(pol)]) == 0
    capsys.readouterr()
    out = tmp_path / "dep"
    assert main(["run", "--controller", "dslc", "--policy", str(pol), "--no-plot", "--quiet", "--duration", "0.5",
                 "--out", str(out)]) == 2
    assert "kinematic-unicycle" in _one_line(capsys, "--policy")
    assert not out.exists()
    assert main(["run", "--robot", "kinematic-unicycle", "--robots", "4", "--controller", "dslc", "--policy", str(pol),
                 "--no-learn", "--no-plot", "--quiet", "--duration", "0.5", "--out", str(out)]) == 0


def test_a_misspelt_robot_gets_a_suggestion(tmp_path, capsys):
    assert main(["run", "--robot", "kinematic", "--out", str(tmp_path / "x")]) == 2
    assert "did you mean 'kinematic-unicycle'" in _one_line(capsys, "--robot")


@pytest.mark.parametrize("kind", ["unicycle", "kinematic-unicycle"])
def test_lmi_certifies_each_robot_at_beta_0(tmp_path, kind):
    out = tmp_path / "P.json"
    assert main(["lmi", "--robot", kind, "--robots", "2", "--beta", "0", "--quiet", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["robot"] == kind and doc["feasible"] is True and doc["checks"]["mean_square_radius"] < 1


def test_a_sweep_runs_the_kinematic_robot(tmp_path):
    import csv

    out = tmp_path / "sw"
    assert main(["sweep", "--robot", "kinematic-unicycle", "--controllers", "lqr,frozen", "--robots", "2",
                 "--beta", "0,0.5", "--attack", "linear", "--duration", "0.5", "--iae-start", "0", "--workers", "1", "--quiet",
                 "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len(rows) == 4 and {r["status"] for r in rows} == {"ok"}
    assert json.loads((out / "sweep.json").read_text())["spec"]["config"]["robot"]["kind"] == "kinematic-unicycle"
