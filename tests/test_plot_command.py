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
                 "--attack", "linear", "--duration", "1", "--iae-start", "0", "--trajectories", "--workers", "1", "--quiet",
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


# ---------------------------------------------------------------------------- hostile folders
def tree(root):
    """{relative path: bytes, or None for a folder} of everything under ``root``."""
    return {str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes()) for p in sorted(root.rglob("*"))}


def refused(capsys, folder, *watch):
    """`plot folder` is one line naming DIR, exit 2, and leaves ``watch`` (default: folder) as it was."""
    watch = watch or (folder,)
    before = [tree(w) for w in watch]
    code = main(["plot", str(folder), "--metric", "IAE"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "DIR: " in err[0] and "Traceback" not in err[0], err
    assert [tree(w) for w in watch] == before
    return err[0]


def _edit_json(path, change):
    import json

    rec = json.loads(path.read_text())
    change(rec)
    path.write_text(json.dumps(rec))


SEED0 = "linear_M2_b1_s0_lqr"


@pytest.mark.parametrize("damage, needle", [
    ("figures_is_a_file", "figures is not a folder"),
    ("figure_is_a_folder", "jp_compare.png is in the way"),
    ("table_companion_is_a_folder", "table_performance.md is in the way"),
    ("metric_holds_text", "column 'IAE' is not numeric"),
    ("robots_holds_text", "column 'robots' is not numeric"),
    ("garbage_row_appended", "has no 'attack' (a damaged row)"),
    ("robots_not_a_team_size", "has robots = 2.5, not a team size"),
    ("trajectories_csv_empty", "is not readable as CSV"),
    ("trajectories_csv_only_t_robot", "is not a run's trajectory.csv"),
    ("curve_npz_corrupt", "is not a J_p curve"),
    ("curve_npz_without_jp", "is not a J_p curve"),
    ("cell_without_attack", "attack is None"),
    ("cell_key_climbs_out", "is not a plain file name"),
    ("cell_key_absolute", "is not a plain file name"),
])
def test_a_damaged_sweep_folder_is_refused_before_anything_is_written(sweep_dir, tmp_path, capsys, damage, needle):
    import shutil

    d = tmp_path / "sw"
    shutil.copytree(sweep_dir, d)
    shutil.rmtree(d / "figures", ignore_errors=True)
    if damage == "figures_is_a_file":
        (d / "figures").write_text("not a folder")
    elif damage == "figure_is_a_folder":
        (d / "figures" / "jp_compare.png").mkdir(parents=True)
    elif damage == "table_companion_is_a_folder":
        (d / "table_performance.md").unlink()
        (d / "table_performance.md").mkdir()
    elif damage in ("metric_holds_text", "robots_holds_text"):
        runs = pd.read_csv(d / "runs.csv", dtype=str, keep_default_na=False)
        runs.loc[3, "IAE" if damage == "metric_holds_text" else "robots"] = "lots"
        runs.to_csv(d / "runs.csv", index=False)
    elif damage == "garbage_row_appended":
        with open(d / "runs.csv", "a") as f:
            f.write("garbage\n")
    elif damage == "robots_not_a_team_size":
        runs = pd.read_csv(d / "runs.csv", dtype=str, keep_default_na=False)
        runs.loc[2, "robots"] = "2.5"
        runs.to_csv(d / "runs.csv", index=False)
    elif damage == "trajectories_csv_empty":
        (d / "trajectories" / f"{SEED0}.csv").write_text("")
    elif damage == "trajectories_csv_only_t_robot":
        (d / "trajectories" / f"{SEED0}.csv").write_text("t,robot\n")
    elif damage == "curve_npz_corrupt":
        (d / "curves").mkdir()
        (d / "curves" / f"{SEED0}.npz").write_bytes(b"PK\x03\x04 not a zip archive")
    elif damage == "curve_npz_without_jp":
        (d / "curves").mkdir()
        np.savez(d / "curves" / f"{SEED0}.npz", t=np.arange(3.0))
    elif damage == "cell_without_attack":
        _edit_json(d / "cells" / f"{SEED0}.json", lambda r: r.pop("attack"))
    else:
        escape = "../../escaped" if damage == "cell_key_climbs_out" else str(tmp_path / "escaped")
        _edit_json(d / "cells" / f"{SEED0}.json", lambda r: r.update(key=escape))
        (tmp_path / "escaped.csv").write_bytes((d / "trajectories" / f"{SEED0}.csv").read_bytes())
    err = refused(capsys, d, tmp_path)
    assert needle in err, err


@pytest.mark.parametrize("where", ["absolute", "parent"])
def test_a_study_naming_a_sweep_outside_dir_is_refused(sweep_dir, tmp_path, capsys, where):
    """study.json's sweeps must stay inside DIR: neither the outside folder nor the inside one
    (checked first) gets a file."""
    import json
    import shutil

    outside, study = tmp_path / "other", tmp_path / "study"
    shutil.copytree(sweep_dir, outside)
    shutil.copytree(sweep_dir, study / "inner")
    name = str(outside) if where == "absolute" else "../other"
    (study / "study.json").write_text(json.dumps({"sweeps": {"inner": {}, name: {}}}))
    err = refused(capsys, study, tmp_path)
    assert "not inside" in err and repr(name) in err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plotrun") / "run"
    assert main(["run", "--robots", "2", "--duration", "0.5", "--no-plot", "--quiet", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("damage, needle", [
    ("empty", "is not readable as CSV"),
    ("no_state_columns", "is not a run's trajectory.csv"),
    ("robot_is_text", "is not a run's trajectory.csv"),
    ("a_row_missing", "expected each of robots 0..1 once"),
    ("another_team", "does not match its manifest"),
    ("png_is_a_folder", "trajectory.png is in the way"),
])
def test_a_damaged_run_folder_is_refused_before_anything_is_written(run_dir, tmp_path, capsys, damage, needle):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    csv = d / "trajectory.csv"
    frame = pd.read_csv(csv)
    if damage == "empty":
        csv.write_text("")
    elif damage == "no_state_columns":
        frame.drop(columns=["x1", "x2"]).to_csv(csv, index=False)
    elif damage == "robot_is_text":
        frame.assign(robot="x").to_csv(csv, index=False)
    elif damage == "a_row_missing":
        frame.iloc[1:].to_csv(csv, index=False)
    elif damage == "another_team":
        frame[frame.robot == 0].to_csv(csv, index=False)
    else:
        (d / "trajectory.png").mkdir()
    err = refused(capsys, d)
    assert needle in err and "trajectory" in err, err


def test_plot_redraws_the_detector_panel_of_a_run(tmp_path):
    """``workbench plot`` of a run with noise and a detector recomputes the detector's statistic
    from the saved poses and inputs, the measured poses rebuilt from the seed: the same
    statistic and alarms as the run's own (trajectory.csv keeps 9 significant digits, so the
    residuals agree to about 1e-6 of their noise; an alarm may differ only where g is that close
    to h), and signals.png gains the panel (one more axes than without a detector)."""
    from matplotlib import image

    from studies import runner
    from studies.plot_command import run_detection, trajectory_from_csv
    from workbench import config as wb_config
    from workbench.io import read_json

    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('robots = 2\nseed = 7\n[timing]\nduration = 2.0\n[attack]\nmodel = "linear"\nprobability = 0.5\n'
                        '[noise]\nprocess = 0.004\nmeasurement = 0.002\n[detector]\nkind = "chi2"\nthreshold = 20.0\n')
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg_file), "--controller", "lqr", "--out", str(out), "--quiet"]) == 0
    drawn = image.imread(out / "signals.png")
    (out / "signals.png").unlink()
    assert main(["plot", str(out)]) == 0
    assert image.imread(out / "signals.png").shape == drawn.shape

    manifest = read_json(out / "manifest.json")
    cfg = wb_config.from_dict(manifest["config"])
    again = run_detection(manifest, trajectory_from_csv(out / "trajectory.csv"), cfg)
    own = runner.run(cfg, "lqr").trajectory.detection
    assert again.threshold == own.threshold == 20.0 and again.kind == "chi2"
    np.testing.assert_allclose(again.statistic, own.statistic, rtol=1e-5, atol=1e-5)
    near = np.abs(own.statistic - own.threshold) < 1e-4
    assert np.array_equal(again.alarm[~near], own.alarm[~near]) and own.alarm.any() and not own.alarm.all()

    # without the detector's record the panel is absent and the figure is shorter
    from studies import plots

    plots.signals_figure(trajectory_from_csv(out / "trajectory.csv"), tmp_path / "plain.png", robot=cfg.problem.robot)
    assert image.imread(tmp_path / "plain.png").shape[0] < drawn.shape[0]
