"""`workbench plot DIR`: comparison figures and table companions from a sweep folder, the run
figures from a run folder, a study folder's sweeps, and one line for a folder that is none."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from studies.cli import main

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plot") / "sw"
    assert main(["sweep", "--controllers", "lqr,frozen", "--robots", "2,3", "--beta", "0,1", "--seeds", "2",
                 "--attack", "linear", "--duration", "1", "--trajectories", "--workers", "1", "--quiet",
                 "--out", str(out)]) == 0
    return out


def test_plot_sweep_writes_the_comparison_figures_and_tables(sweep_dir, capsys):
    assert main(["plot", str(sweep_dir), "--metric", "IAE"]) == 0
    printed = capsys.readouterr().out.split()
    names = {p.split("/")[-1] for p in printed}
    assert {"IAE_vs_beta.png", "IAE_vs_robots.png", "jp_compare.png", "table_performance.md",
            "table_performance.tex"} <= names
    for name in ("IAE_vs_beta.png", "IAE_vs_robots.png", "jp_compare.png"):
        assert (sweep_dir / "figures" / name).read_bytes()[:8] == PNG
    md = (sweep_dir / "table_performance.md").read_text()
    perf = pd.read_csv(sweep_dir / "table_performance.csv")
    assert f"{perf.IAE_mean_M2[0]:.4g} ± " in md and "div M=3" in md


def test_jp_panels_are_the_cost_to_go_of_each_controller(sweep_dir):
    from studies.plot_command import jp_panels

    panels = dict(jp_panels(sweep_dir))
    assert len(panels) == 2 * 2                                             # (M, beta) of seed 0
    lines = panels["linear attack, M = 2, beta = 1"]
    assert list(lines) == ["lqr", "frozen"]
    traj = pd.read_csv(sweep_dir / "trajectories" / "linear_M2_b1_s0_lqr.csv")
    r = traj.groupby("t", sort=True)["r"].sum().to_numpy()[:-1]            # the last sample has no input
    t, jp = lines["lqr"]
    np.testing.assert_allclose(jp, np.concatenate([[0.0], np.cumsum(r * np.diff(t))]), rtol=1e-7, atol=1e-12)


def test_plot_run_folder_redraws_its_figures(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--task", "containment", "--duration", "1", "--no-plot", "--quiet", "--out", str(out)]) == 0
    assert not (out / "trajectory.png").exists()
    assert main(["plot", str(out)]) == 0
    assert (out / "trajectory.png").read_bytes()[:8] == PNG and (out / "signals.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("kind", ["unicycle", "kinematic-unicycle"])
def test_trajectory_from_csv_round_trips(tmp_path, kind):
    from studies import runner
    from studies.plot_command import trajectory_from_csv
    from workbench import config as wb_config

    cfg = wb_config.from_dict({"robots": 2, "robot": {"kind": kind}, "timing": {"duration": 0.5},
                               "attack": {"model": "linear", "probability": 0.5}})
    traj = runner.run(cfg, "lqr").trajectory
    traj.to_csv(tmp_path / "t.csv")
    back = trajectory_from_csv(tmp_path / "t.csv")
    for name in ("t", "q", "x", "u_s", "u_a", "beta_t", "r"):
        np.testing.assert_allclose(getattr(back, name), getattr(traj, name), rtol=1e-8, atol=1e-12)


def test_plot_refuses_a_folder_that_is_none(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "DIR" in err[0] and "not a run, sweep or study folder" in err[0]
    assert main(["plot", str(tmp_path / "missing")]) == 2


@pytest.mark.parametrize("make", ["bad_manifest", "manifest_without_config", "empty_study", "foreign_csv"])
def test_a_damaged_folder_is_one_line_and_gets_no_figures(tmp_path, capsys, make):
    from studies.cli import main

    d = tmp_path / make
    d.mkdir()
    if make == "bad_manifest":
        (d / "manifest.json").write_text("{bad")
        (d / "trajectory.csv").write_text("")
    elif make == "manifest_without_config":
        (d / "manifest.json").write_text("{}")
        (d / "trajectory.csv").write_text("")
    elif make == "empty_study":
        (d / "study.json").write_text("{}")
    else:
        (d / "runs.csv").write_text("a,b\n1,2\n")
    before = sorted(p.name for p in d.iterdir())
    assert main(["plot", str(d)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "DIR" in err[0] and "Traceback" not in err[0]
    assert sorted(p.name for p in d.iterdir()) == before


def test_a_misspelt_metric_is_refused_with_a_suggestion(tmp_path, capsys):
    from studies.cli import main

    (tmp_path / "runs.csv").write_text("controller,attack,beta,robots,IAE\nlqr,none,0,2,1.0\n")
    assert main(["plot", str(tmp_path), "--metric", "IEA"]) == 2
    assert "did you mean 'IAE'" in capsys.readouterr().err
    assert not (tmp_path / "figures").exists()


def test_signals_panels_follow_the_robot_model(tmp_path):
    """One input panel per channel, labelled with the model's names and units."""
    from studies import plots, runner
    from workbench import config as wb_config

    cfg = wb_config.from_dict({"robots": 2, "robot": {"kind": "kinematic-unicycle"}, "timing": {"duration": 0.5}})
    traj = runner.run(cfg, "lqr").trajectory
    fig = plots.signals_figure(traj, tmp_path / "s.png", robot=cfg.problem.robot)
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert len(fig.axes) == 2 + cfg.problem.robot.NU
    assert "speed channel u_2 [m/s]" in labels and "[m, rad]" in labels[0]
