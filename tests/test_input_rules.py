"""Input rules found by a hostile-input probe: output files that belong to another command or are
the command's own input, configuration tables that name nothing, flags a controller has no
option for, reference segments, the IAE window, and stale figures."""

import json

import numpy as np
import pytest

from studies.cli import main
from workbench.errors import ConfigError


def _cli(capsys, *args):
    code = main(list(args))
    err = capsys.readouterr().err.strip()
    return code, err


def _train(out, *extra):
    return ["train", "--robots", "2", "--duration", "0.4", "--quiet", "--out", str(out), *extra]


def _foreign_policy(path):
    """A valid policy archive that `train` did not write (no ``command`` in its meta)."""
    from studies import runner
    from workbench import config

    cfg = config.load(None, {"robots": 2, "timing": {"duration": 0.2}})
    res = runner.run(cfg, "dslc", {})
    res.controller.policy_data().save(path)


def test_train_replaces_its_own_policy_but_not_another_commands(tmp_path, capsys):
    own = tmp_path / "own.npz"
    assert _cli(capsys, *_train(own))[0] == 0
    assert json.loads(str(np.load(own)["meta"]))["command"] == "train"
    assert _cli(capsys, *_train(own))[0] == 0                                    # its own file: replaced
    foreign = tmp_path / "foreign.npz"
    _foreign_policy(foreign)
    before = foreign.read_bytes()
    code, err = _cli(capsys, *_train(foreign))
    assert code == 2 and err.count("\n") == 0 and "--out" in err and "--force" in err
    assert foreign.read_bytes() == before and not (tmp_path / "foreign.curve.csv").exists()
    assert _cli(capsys, *_train(foreign), "--force")[0] == 0                     # --force replaces it


def test_train_never_overwrites_its_own_input_policy(tmp_path, capsys):
    pol = tmp_path / "p.npz"
    assert _cli(capsys, *_train(pol))[0] == 0
    before = pol.read_bytes()
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[controller.dslc]\npolicy = "{pol}"\n')
    for extra in ((), ("--force",)):
        code, err = _cli(capsys, *_train(pol, "--config", str(cfg), *extra))
        assert code == 2 and "controller.dslc.policy input" in err and err.count("\n") == 0
    assert pol.read_bytes() == before


@pytest.mark.parametrize("table, field", [("[controller.dslcc]\niterations = 5\n", "controller.dslcc"),
                                          ("[controller.drmpc]\nbar = 1\n", "controller.drmpc.bar"),
                                          ("[controller.dslc]\neta_c = -1\n", "controller.dslc.eta_c")])
def test_every_controller_table_is_checked_even_when_unused(tmp_path, capsys, table, field):
    cfg = tmp_path / "c.toml"
    cfg.write_text(table)
    out = tmp_path / "run"
    code, err = _cli(capsys, "run", "--controller", "lqr", "--config", str(cfg), "--duration", "0.2",
                     "--out", str(out), "--quiet")
    assert code == 2 and err.startswith(f"error: {field}") and err.count("\n") == 0 and not out.exists()


@pytest.mark.parametrize("flags, field", [(("--no-learn",), "--no-learn"), (("--init", "zeros"), "--init")])
def test_learner_flags_on_a_non_learner_name_the_flag(tmp_path, capsys, flags, field):
    out = tmp_path / "run"
    code, err = _cli(capsys, "run", "--controller", "lqr", *flags, "--duration", "0.2", "--out", str(out))
    assert code == 2 and err.startswith(f"error: {field}:") and err.count("\n") == 0 and not out.exists()


def test_segments_reference_default_and_infinite_last_segment():
    from workbench.reference import Reference

    assert Reference(kind="segments").rates(100.0) == (0.0, 0.0)                  # the default is valid
    ref = Reference(kind="segments", segments=((1.0, 0.2, 0.0), (float("inf"), 0.0, 0.0)))
    assert ref.rates(0.5) == (0.2, 0.0) and ref.rates(5.0) == (0.0, 0.0)
    with pytest.raises(ConfigError, match=r"segments\[0\]: duration must be > 0 and finite"):
        Reference(kind="segments", segments=((float("inf"), 0.2, 0.0), (1.0, 0.0, 0.0)))
    with pytest.raises(ConfigError, match=r"segments\[0\]: yaw_rate and acceleration must be finite"):
        Reference(kind="segments", segments=((1.0, float("nan"), 0.0),))


def test_iae_window_past_the_duration_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[metrics]\niae_start = 3.0\n")
    out = tmp_path / "run"
    code, err = _cli(capsys, "run", "--config", str(cfg), "--duration", "2", "--out", str(out))
    assert code == 2 and err.startswith("error: metrics.iae_start:") and not out.exists()
    assert _cli(capsys, "run", "--config", str(cfg), "--duration", "4", "--out", str(out), "--quiet",
                "--no-plot")[0] == 0


def test_no_plot_rerun_removes_the_figures_of_the_earlier_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert _cli(capsys, "run", "--duration", "0.5", "--out", str(out), "--quiet")[0] == 0
    assert (out / "trajectory.png").exists() and (out / "signals.png").exists()
    assert _cli(capsys, "run", "--duration", "0.5", "--seed", "1", "--out", str(out), "--quiet",
                "--no-plot")[0] == 0
    assert not (out / "trajectory.png").exists() and not (out / "signals.png").exists()


def _attacker(out, *extra):
    return ["train-attacker", "--against", "lqr", "--beta", "0.5", "--episodes", "1", "--duration", "0.4",
            "--validation", "0", "--quiet", "--out", str(out), *extra]


def test_train_and_train_attacker_do_not_replace_each_others_files(tmp_path, capsys):
    att, pol = tmp_path / "a.npz", tmp_path / "p.npz"
    assert _cli(capsys, *_attacker(att))[0] == 0
    assert _cli(capsys, *_attacker(att))[0] == 0                                 # its own file: replaced
    assert _cli(capsys, *_train(pol))[0] == 0
    for args, victim in ((_train(att), att), (_attacker(pol), pol)):
        before = victim.read_bytes()
        code, err = _cli(capsys, *args)
        assert code == 2 and "was not written by this command" in err and victim.read_bytes() == before


def test_train_attacker_never_overwrites_the_defence_it_deploys(tmp_path, capsys):
    pol = tmp_path / "p.npz"
    assert _cli(capsys, *_train(pol))[0] == 0
    before = pol.read_bytes()
    args = ["train-attacker", "--against", "dslc", "--policy", str(pol), "--no-learn", "--beta", "0.5",
            "--episodes", "1", "--duration", "0.4", "--quiet", "--out", str(pol), "--force"]
    code, err = _cli(capsys, *args)
    assert code == 2 and "is also the --policy input" in err and pol.read_bytes() == before


@pytest.mark.parametrize("args, field", [
    (("--episodes", str(10**12)), "--episodes"),
    (("--against", "nosuch_pkg:Thing"), "--against"),
])
def test_train_attacker_bounds_and_plug_in_names(tmp_path, capsys, args, field):
    base = ["train-attacker", "--against", "lqr", "--beta", "0.5", "--episodes", "1", "--duration", "0.4",
            "--quiet", "--out", str(tmp_path / "a.npz")]
    i = base.index(args[0])
    base[i + 1] = args[1]
    code, err = _cli(capsys, *base)
    assert code == 2 and err.startswith(f"error: {field}:") and err.count("\n") == 0
    assert not (tmp_path / "a.npz").exists()


def test_sweep_checks_unused_controller_tables_and_names_train_duration(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controller.dslcc]\niterations = 5\n")
    out = tmp_path / "sw"
    code, err = _cli(capsys, "sweep", "--controllers", "lqr", "--config", str(cfg), "--duration", "0.2", "--iae-start", "0",
                     "--out", str(out), "--workers", "1")
    assert code == 2 and err.startswith("error: controller.dslcc") and not out.exists()
    code, err = _cli(capsys, "sweep", "--controllers", "dslc", "--attack", "learned", "--train-duration", "-1",
                     "--duration", "0.2", "--iae-start", "0", "--out", str(out), "--workers", "1")
    assert code == 2 and err.startswith("error: --train-duration:") and not out.exists()


def test_a_cell_record_with_a_nan_literal_is_not_read_back(tmp_path):
    from studies.sweep.store import read_json

    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text('{"IAE": {"$float": "nan"}, "n": 1}')
    bad.write_text('{"IAE": NaN, "n": 1}')
    assert np.isnan(read_json(good)["IAE"]) and read_json(bad) is None
