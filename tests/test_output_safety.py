"""Output safety of run, train, train-attacker and plot (hostile-input probe, second round):
the files a command writes next to its main output are checked like it before any work; an
output in the way is refused in one line before anything is written; ``--force`` replaces only
files of the same names and never removes another's; the IAE window is checked whatever set
its ends; every count option has an upper bound.

Each refusal checks the exit code 2, one line on stderr naming the field, no traceback, and
that the tree under ``tmp_path`` is byte for byte what it was.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from studies import flags as O
from studies.cli import main
from test_hostile import tree_digest

#: A config whose IAE integral starts at 0, so that half-second runs have a meaningful IAE.
FROM_ZERO = "[metrics]\niae_start = 0.0\n"
SHORT = ["--duration", "0.5"]


@pytest.fixture
def cfg(tmp_path) -> Path:
    path = tmp_path / "from_zero.toml"
    path.write_text(FROM_ZERO)
    return path


def assert_refused(args, field: str, tmp_path: Path, capsys) -> str:
    """Exit code 2, one line on stderr naming ``field``, no traceback, nothing under ``tmp_path``
    changed; returns the line."""
    before = tree_digest(tmp_path)
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and field in lines[0] and "Traceback" not in err, err
    assert tree_digest(tmp_path) == before
    return lines[0]


def ok(args, capsys) -> str:
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert code == 0, err
    return err


# ---------------------------------------------------------------------------- 1: train's curve files
def train_args(cfg, out, *extra):
    return ["train", "--config", cfg, *SHORT, "--quiet", "--out", out, *extra]


def test_train_never_replaces_its_own_config_with_its_curve(tmp_path, capsys):
    config = tmp_path / "p.curve.csv"      # a TOML file, named as train's curve of p.npz would be
    config.write_text(FROM_ZERO)
    for extra in ([], ["--force"]):        # an input is never replaced, --force or not
        assert_refused(train_args(config, tmp_path / "p.npz", *extra), "--out", tmp_path, capsys)
    png = tmp_path / "q.curve.png"
    png.write_text(FROM_ZERO)
    assert_refused(train_args(png, tmp_path / "q.npz", "--force"), "--out", tmp_path, capsys)


@pytest.mark.parametrize("suffix", [".curve.csv", ".curve.png"])
def test_train_keeps_a_foreign_curve_file_unless_forced(suffix, cfg, tmp_path, capsys):
    precious = tmp_path / f"p{suffix}"
    precious.write_bytes(b"precious\n")
    assert_refused(train_args(cfg, tmp_path / "p.npz"), "--out", tmp_path, capsys)
    assert not (tmp_path / "p.npz").exists()
    ok(train_args(cfg, tmp_path / "p.npz", "--force"), capsys)
    assert precious.read_bytes() != b"precious\n"


@pytest.mark.parametrize("suffix", [".curve.csv", ".curve.png"])
def test_train_refuses_a_directory_in_the_way_before_writing(suffix, cfg, tmp_path, capsys):
    (tmp_path / f"p{suffix}").mkdir()
    for extra in ([], ["--force"]):
        assert_refused(train_args(cfg, tmp_path / "p.npz", *extra), "--out", tmp_path, capsys)


def test_train_replaces_its_own_curve_but_not_one_beside_a_foreign_file(cfg, tmp_path, capsys):
    out = tmp_path / "p.npz"
    ok(train_args(cfg, out), capsys)
    ok(train_args(cfg, out, "--episodes", "2"), capsys)  # its own policy and curves: no --force needed
    assert (tmp_path / "p.curve.csv").read_text().count("\n") == 3  # header and two episodes
    # the same curves beside an archive train did not write are not its own
    np.savez(tmp_path / "other.npz", format=np.zeros(1))
    shutil.copy(tmp_path / "p.curve.csv", tmp_path / "other.curve.csv")
    os.unlink(tmp_path / "other.npz")
    assert_refused(train_args(cfg, tmp_path / "other.npz"), "--out", tmp_path, capsys)


# ---------------------------------------------------------------------------- 1: train-attacker's curve
@pytest.fixture
def defender(cfg, tmp_path) -> Path:
    path = tmp_path / "defender.npz"
    code = main([str(a) for a in train_args(cfg, path)])
    assert code == 0
    return path


def attacker_args(cfg, policy, out, *extra):
    return ["train-attacker", "--config", cfg, "--against", "dslc", "--policy", policy, "--no-learn", "--beta", "1",
            *SHORT, "--episodes", "1", "--validation", "0", "--quiet", "--out", out, *extra]


def test_train_attacker_never_replaces_the_defender_policy_with_its_curve(cfg, defender, tmp_path, capsys):
    policy = tmp_path / "A.curve.csv"      # the defender, named as the attacker's curve would be
    shutil.copy(defender, policy)
    for extra in ([], ["--force"]):
        assert_refused(attacker_args(cfg, policy, tmp_path / "A.npz", *extra), "--out",
                       tmp_path, capsys)


def test_train_attacker_curve_is_checked_like_its_output(cfg, defender, tmp_path, capsys):
    out = tmp_path / "A.npz"
    curve = tmp_path / "A.curve.csv"
    curve.write_bytes(b"precious\n")
    assert_refused(attacker_args(cfg, defender, out), "--out", tmp_path, capsys)
    curve.unlink()
    curve.mkdir()
    assert_refused(attacker_args(cfg, defender, out, "--force"), "--out", tmp_path, capsys)
    curve.rmdir()
    ok(attacker_args(cfg, defender, out), capsys)
    ok(attacker_args(cfg, defender, out), capsys)  # its own file and curve are replaced without --force
    assert curve.read_text().splitlines()[0] == "episode,IAE,Jc,status"


# ---------------------------------------------------------------------------- 7: --validation's bound
def test_validation_episodes_are_bounded_like_episodes(tmp_path, capsys):
    """Refused with the range named, before the --out check (a name without .npz, which would be refused
    next): without the bound the command would run 10^11 validation episodes per candidate."""
    from studies.attacker_command import MAX_EPISODES

    for value in ("100001", "99999999999", "-1"):
        line = assert_refused(["train-attacker", "--against", "lqr", "--beta", "1", "--validation", value,
                               "--out", tmp_path / "A.txt"], "--validation", tmp_path, capsys)
        assert f"[0, {MAX_EPISODES}]" in line and MAX_EPISODES == 100_000
    line = assert_refused(["train-attacker", "--against", "lqr", "--beta", "1", "--validation", "100000",
                           "--out", tmp_path / "A.txt"], "--out", tmp_path, capsys)  # the bound itself passes


# ---------------------------------------------------------------------------- 6: run's outputs in the way
RUN_FILES = ("trajectory.csv", "metrics.csv", "manifest.json", "trajectory.png", "signals.png")


@pytest.mark.parametrize("name", RUN_FILES)
def test_run_refuses_an_output_in_the_way_before_anything_is_written(name, cfg, tmp_path, capsys):
    out = tmp_path / "pd"
    (out / name).mkdir(parents=True)
    assert_refused(["run", "--config", str(cfg), *SHORT, "--force", "--out", str(out)], name, tmp_path, capsys)


def test_run_refuses_an_output_in_the_way_of_its_own_folder(cfg, tmp_path, capsys):
    out = tmp_path / "own"
    ok(["run", "--config", cfg, *SHORT, "--quiet", "--out", out], capsys)
    (out / "signals.png").unlink()
    (out / "signals.png").mkdir()
    assert_refused(["run", "--config", str(cfg), *SHORT, "--out", str(out)], "signals.png", tmp_path, capsys)


# ---------------------------------------------------------------------------- 11: --force --no-plot
def test_run_no_plot_keeps_foreign_figures_and_removes_its_own(cfg, tmp_path, capsys):
    """--force: files of the same names are replaced, others kept.  With --no-plot the figures
    are not written, so a foreign trajectory.png is another file and stays (with a note); in a
    folder an earlier run made (its manifest.json) the figures are that run's and go, since they
    would contradict the new data."""
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    for name in ("trajectory.png", "signals.png"):
        (foreign / name).write_bytes(b"my figure")
    err = ok(["run", "--config", cfg, *SHORT, "--quiet", "--force", "--no-plot", "--out", foreign], capsys)
    assert (foreign / "trajectory.png").read_bytes() == b"my figure" == (foreign / "signals.png").read_bytes()
    assert "kept" in err and "trajectory.png" in err
    own = tmp_path / "own"
    ok(["run", "--config", cfg, *SHORT, "--quiet", "--out", own], capsys)
    assert (own / "trajectory.png").is_file()
    ok(["run", "--config", cfg, *SHORT, "--quiet", "--no-plot", "--out", own], capsys)
    assert not (own / "trajectory.png").exists() and not (own / "signals.png").exists()


# ---------------------------------------------------------------------------- 6: plot on a read-only folder
@pytest.fixture
def read_only(tmp_path):
    """A function making a folder unwritable: mode 0o555 for a user, a read-only tmpfs remount
    for root (whom the mode does not stop); skipped where neither is possible."""
    mounted = []

    def make(folder: Path):
        if os.geteuid() != 0:
            folder.chmod(0o555)
            return
        saved = tmp_path / "saved"
        shutil.copytree(folder, saved)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(folder)], capture_output=True)
        if r.returncode != 0:
            pytest.skip("cannot make a read-only folder as root here (mount refused)")
        mounted.append(folder)
        shutil.copytree(saved, folder, dirs_exist_ok=True)
        shutil.rmtree(saved)
        subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True)

    yield make
    for folder in mounted:
        subprocess.run(["umount", str(folder)], check=False)


def test_plot_on_a_read_only_folder_is_one_line(cfg, tmp_path, capsys, read_only):
    out = tmp_path / "run"
    ok(["run", "--config", cfg, *SHORT, "--quiet", "--no-plot", "--out", out], capsys)
    read_only(out)
    try:
        line = assert_refused(["plot", str(out)], "DIR", tmp_path, capsys)
        assert ("read-only file system" if os.geteuid() == 0 else "permission denied") in line
    finally:
        if os.geteuid() != 0:
            out.chmod(0o755)


# ---------------------------------------------------------------------------- 4: the IAE window
def test_iae_window_limit_is_where_evaluate_gives_zero():
    """The check's limit is the metric's: at the limit the IAE integral holds one control
    interval and is > 0 for a non-zero error; half an interval above it the IAE is 0."""
    from workbench import config as wb_config
    from workbench.metrics import MetricSettings, evaluate
    from studies import runner

    cfg = wb_config.load(None, {"timing": {"duration": 1.05}})
    limit = O.iae_window_limit(cfg.problem.timing)
    assert limit == pytest.approx(1.0)
    traj = runner.run(cfg, "lqr").trajectory
    assert evaluate(traj, MetricSettings(iae_start=limit)).iae > 0
    half = limit + cfg.problem.timing.control_interval / 2
    assert evaluate(traj, MetricSettings(iae_start=half)).iae == 0
    O.check_iae_window(limit, cfg.problem.timing)
    with pytest.raises(O.ConfigError, match="metrics.iae_start"):
        O.check_iae_window(half, cfg.problem.timing)


def _iae_base(command, out):
    extra = {"run": [], "train": [], "train-attacker": ["--against", "lqr", "--beta", "1"]}[command]
    return [command, *extra, "--out", str(out)]


@pytest.mark.parametrize("command", ["run", "train", "train-attacker"])
def test_an_iae_start_that_empties_the_window_is_refused_whatever_sets_the_duration(command, tmp_path, capsys):
    base = _iae_base(command, tmp_path / ("o" if command == "run" else "o.npz"))
    late = tmp_path / "late.toml"           # with the default duration (20 s)
    late.write_text("[metrics]\niae_start = 1e300\n")
    assert_refused([*base, "--config", late], "metrics.iae_start", tmp_path, capsys)
    inside = tmp_path / "inside.toml"       # < t_sim = 1 s, but after the last control interval's start
    inside.write_text("[metrics]\niae_start = 0.96\n")
    line = assert_refused([*base, "--config", inside, "--duration", "1"], "metrics.iae_start", tmp_path, capsys)
    assert "[0, 0.95]" in line
    both = tmp_path / "both.toml"           # both ends from the file
    both.write_text("[metrics]\niae_start = 0.5\n[timing]\nduration = 0.5\n")
    assert_refused([*base, "--config", both], "metrics.iae_start", tmp_path, capsys)


def test_the_default_iae_start_with_a_short_run_is_recorded_not_silent(cfg, tmp_path, capsys):
    """The default window starts at 0 (the paper's formula), so a short run's IAE window is never
    empty: no warning, an IAE > 0; a start that leaves it empty is refused, naming the flag, by
    run and train alike (the rule for every value given)."""
    import pandas as pd

    from workbench.io import read_json
    from workbench.policy import load_policy

    ok(["run", "--duration", "1", "--no-plot", "--quiet", "--out", tmp_path / "o"], capsys)
    assert read_json(tmp_path / "o" / "manifest.json")["warnings"] == []
    assert pd.read_csv(tmp_path / "o" / "metrics.csv").IAE[0] > 0
    ok(["train", *SHORT, "--quiet", "--out", tmp_path / "p.npz"], capsys)
    assert not load_policy(tmp_path / "p.npz", "p").meta.get("warnings")
    for command, out in (("run", "r"), ("train", "t.npz")):
        assert main([command, "--duration", "1", "--iae-start", "1", "--quiet", "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--iae-start" in err[0], err
        assert not (tmp_path / out).exists()


def test_lmi_computes_no_metric_and_skips_the_iae_window(tmp_path, capsys):
    out = tmp_path / "c.json"
    ok(["lmi", "--beta", "0.1", "--duration", "0.5", "--quiet", "--out", out], capsys)
    assert out.is_file()


@pytest.mark.parametrize("command", ["run", "train"])
def test_an_attack_policy_the_attack_model_ignores_is_refused(command, tmp_path, capsys):
    policy = tmp_path / "A.npz"
    policy.write_bytes(b"never read")
    out = tmp_path / ("o" if command == "run" else "p.npz")
    extra = ["--controller", "lqr"] if command == "run" else []
    line = assert_refused([command, *extra, "--attack", "linear", "--beta", "0.5", "--attack-policy", policy,
                           *SHORT, "--out", out], "--attack-policy", tmp_path, capsys)
    assert "learned" in line


def test_the_generic_ownership_tests_tell_own_files_from_foreign_ones(tmp_path):
    """``json_written_by``: the JSON file (its own set's manifest) or its set's journal names the
    command; ``first_line_is``: the first line is the command's mark.  Unreadable files are not own."""
    from studies import outputs as Out
    from workbench.io import OutputSet

    own, other, binary = tmp_path / "c.json", tmp_path / "d.json", tmp_path / "e.json"
    own.write_text('{"command": "lmi", "beta": 0.1}\n')
    other.write_text('{"command": "run"}\n')
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff")
    judge = Out.json_written_by("lmi")
    assert judge(own) and not judge(other) and not judge(binary) and not judge(tmp_path / "none.json")
    OutputSet(tmp_path, "lmi", "d.json").begin([])   # an unfinished lmi set over d.json: its own
    assert judge(tmp_path / "d.json")
    csv = tmp_path / "t.csv"
    csv.write_text("beta,feasible\n0.1,True\n")
    assert Out.first_line_is("beta,feasible")(csv) and not Out.first_line_is("beta")(csv)
    assert not Out.first_line_is("beta,feasible")(binary) and not Out.first_line_is("x")(tmp_path / "none.csv")
