"""Hostile input at the sweep, the bench and the problem's dataclasses: each is refused in one
line naming the field (exit 2), before anything is written, and ``sweep --force`` never removes
a file the earlier sweep did not write."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from studies import sweep as S
from studies.cli import main
from workbench.errors import ConfigError


def cli(argv, capsys):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


def one_line(code, err, field):
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and field in lines[0] and "Traceback" not in err, (code, err)


BASE = ["sweep", "--controllers", "lqr", "--robots", "2", "--workers", "1", "--quiet"]
SWEEP = [*BASE, "--duration", "0.3", "--iae-start", "0"]


# ---------------------------------------------------------------------------- sweep --force
def test_force_in_a_folder_without_a_sweep_removes_nothing(tmp_path, capsys):
    out = tmp_path / "uf"
    for name in ("cells/my_experiment.dat", "policies/mine.npz", "figures/f.png", "curves/c.npz", "runs.txt"):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(f"user {name}")
    code, err = cli([*SWEEP, "--force", "--out", out], capsys)
    assert code == 0 and "discarding" not in err, err
    for name in ("cells/my_experiment.dat", "policies/mine.npz", "figures/f.png", "curves/c.npz", "runs.txt"):
        assert (out / name).read_text() == f"user {name}"
    assert len(list((out / "cells").glob("*.json"))) == 1 and (out / "runs.csv").is_file()


def test_force_removes_only_what_the_earlier_sweep_wrote(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli([*SWEEP, "--robots", "3", "--seeds", "2", "--trajectories", "--out", out], capsys)[0] == 0
    assert cli(["plot", out], capsys)[0] == 0
    earlier = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert any(p.parts[0] == "figures" for p in earlier) and any(p.parts[0] == "trajectories" for p in earlier)
    foreign = ["cells/notes.json", "trajectories/mine.csv", "figures/mine.png", "policies/mine.npz", "notes.txt"]
    for name in foreign:
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_text("mine")
    code, err = cli([*SWEEP, "--force", "--out", out], capsys)
    assert code == 0 and "--force: discarding the earlier sweep" in err, err
    for name in foreign:
        assert (out / name).read_text() == "mine", name
    left = {p.relative_to(out) for p in out.rglob("*") if p.is_file()} - {Path(f) for f in foreign}
    # what is left is the new sweep's: one cell of M = 2; the earlier M = 3 cells, trajectories, figures are gone
    assert {p.parts[0] for p in left} == {"cells", "sweep.json", "runs.csv", "table_performance.csv",
                                           "table_performance.md", "table_performance.tex", "compute_time.csv",
                                           "manifest.json"}, left
    assert [p.name for p in (out / "cells").glob("*.json") if p.name != "notes.json"] == ["none_M2_b0_s0_lqr.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"cells", "figures", "trajectories", "runs.csv", "sweep.json"} <= set(manifest["discarded"])
    fresh = tmp_path / "fresh"
    assert cli([*SWEEP, "--out", fresh], capsys)[0] == 0
    keep = [c for c in pd.read_csv(out / "runs.csv").columns if c not in S.TIMING_COLUMNS]
    pd.testing.assert_frame_equal(pd.read_csv(out / "runs.csv")[keep], pd.read_csv(fresh / "runs.csv")[keep])


def test_force_refuses_a_sweep_record_it_cannot_rebuild(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"fingerprint": "abc", "spec": {"no_such_field": 1}}))
    (out / "cells").mkdir()
    (out / "cells" / "x.json").write_text("{}")
    one_line(*cli([*SWEEP, "--force", "--out", out], capsys), "--out")
    assert sorted(p.name for p in out.rglob("*")) == ["cells", "sweep.json", "x.json"]


# ---------------------------------------------------------------------------- the IAE window (item 4)
@pytest.mark.parametrize("flags", [("--duration", "0.5", "--iae-start", "1"), ("--iae-start", "1e300"),
                                   ("--duration", "2", "--iae-start", "2")])
def test_sweep_refuses_an_empty_iae_window(tmp_path, capsys, flags):
    out = tmp_path / "o"
    one_line(*cli([*BASE, *flags, "--out", out], capsys), "metrics.iae_start")
    assert not out.exists()


def test_sweepspec_refuses_an_empty_iae_window_whatever_the_source():
    with pytest.raises(ConfigError, match=r"metrics.iae_start: must be <= 0.45 s, the start of the last control"):
        S.SweepSpec(config={"timing": {"duration": 0.5}, "metrics": {"iae_start": 1.0}})
    S.SweepSpec(config={"timing": {"duration": 0.5}})        # the default window from 0 is never empty
    # the limit is the start of the last control interval (the run's grid), as for run
    with pytest.raises(ConfigError, match=r"metrics.iae_start"):
        S.SweepSpec(config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.96}})
    S.SweepSpec(config={"timing": {"duration": 1.0}, "metrics": {"iae_start": 0.95}})
    with pytest.raises(ConfigError, match=r"metrics.iae_start"):
        S.SweepSpec(config={"timing": {"duration": 5.0}, "metrics": {"iae_start": 5.0}})
    with pytest.raises(ConfigError, match=r"best-response training runs"):       # its candidates are scored by IAE
        S.SweepSpec(attacks=("best-response",), betas=(0.5,), config={"metrics": {"iae_start": 0.5}},
                    response_overrides={"timing": {"duration": 0.5}})
    S.SweepSpec(config={"timing": {"duration": 0.5}, "metrics": {"iae_start": 0.0}})   # a window of 0.5 s


def test_study_iae_start_beyond_the_run_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "st"
    one_line(*cli(["study", "table-performance", "--quick", "--iae-start", "1e300", "--out", out], capsys),
             "metrics.iae_start")
    assert not out.exists()


# ---------------------------------------------------------------------------- counts (items 7, 11)
@pytest.mark.parametrize("flags, field", [
    (("--response-episodes", "99999999999", "--attack", "best-response", "--beta", "0.5"), "--response-episodes"),
    (("--seeds", "10001"), "--seeds"),
    (("--seed", str(2**63)), "--seed"),
    (("--beta", "[" + ",".join(["0.5"] * 100_001) + "]"), "--beta"),
])
def test_sweep_counts_are_bounded(tmp_path, capsys, flags, field):
    out = tmp_path / "o"
    argv = [a for a in SWEEP if a not in ("--robots", "2")] if field == "--beta" else SWEEP
    one_line(*cli([*argv, *flags, "--out", out], capsys), field)
    assert not out.exists()


def test_sweepspec_caps_seeds_response_episodes_and_beta_vectors():
    from studies.flags import MAX_SEEDS
    from studies.sweep.spec import MAX_RESPONSE_EPISODES

    ok = dict(config={"timing": {"duration": 1.5}})
    S.SweepSpec(seeds=MAX_SEEDS, **ok)
    S.SweepSpec(base_seed=2**63 - 1, response_episodes=MAX_RESPONSE_EPISODES, **ok)
    for kw, field in ((dict(seeds=MAX_SEEDS + 1), "--seeds"), (dict(base_seed=2**63), "--seed"),
                      (dict(response_episodes=MAX_RESPONSE_EPISODES + 1), "--response-episodes"),
                      (dict(response_validation=MAX_RESPONSE_EPISODES + 1), "response_validation"),
                      (dict(seeds=2.0), "--seeds"),
                      (dict(robots=(None,), betas=((0.5,) * 100_001,)), "--beta")):
        with pytest.raises(ConfigError, match=f"^{field}:"):
            S.SweepSpec(**{**ok, **kw})


def test_bench_refuses_a_seed_beyond_int64(tmp_path, capsys):
    out = tmp_path / "b"
    one_line(*cli(["bench", "--robots", "2", "--repeats", "1", "--backends", "simulator", "--seed", str(2**63),
                   "--out", out], capsys), "--seed")
    from studies.bench import check_inputs

    with pytest.raises(ConfigError, match="^--seed:"):
        check_inputs((2,), 1, ("simulator",), 6, 0, 0.5, 1, seed=-1)
    with pytest.raises(ConfigError, match="^--robots:"):
        check_inputs((10**6,), 1, ("simulator",), 6, 0, 0.5, 1)
    assert not out.exists()


def test_per_robot_beta_vector_is_capped_at_the_team_limit():
    from workbench.attacks import AttackSpec
    from workbench.problem import MAX_ROBOTS

    with pytest.raises(ConfigError, match=f"attack.probability: .*at most {MAX_ROBOTS}"):
        AttackSpec(probability=[0.5] * (MAX_ROBOTS + 1))
    with pytest.raises(ConfigError, match=r"attack.probability: every beta_i must be in \[0, 1\], got beta_1 = 2$"):
        AttackSpec(probability=[0.5, 2.0])


@pytest.mark.parametrize("key, value", [("rounds", 1001), ("scenarios", 100_000_000), ("max_iter", 10_001),
                                        ("refinements", 1001), ("ascent_starts", 10**6)])
def test_drmpc_loop_settings_have_upper_bounds(key, value):
    from solvers.drmpc.controller import MAX_LOOP, MAX_SOLVER_ITER, DRMPCSettings

    with pytest.raises(ConfigError, match=f"^{key}: must be an integer in"):
        DRMPCSettings(**{key: value})
    DRMPCSettings(**{key: MAX_SOLVER_ITER if key == "max_iter" else MAX_LOOP})


# ---------------------------------------------------------------------------- numeric arrays (item 8)
@pytest.mark.parametrize("value", [[True, True], ["1.5", " 2 "], [1.0, "2"], [[1.0, 0.0], [0.0, True]]])
def test_numeric_arrays_refuse_booleans_and_text(value):
    from workbench import validation as V

    with pytest.raises(ConfigError, match=r"^f: must be numbers; entry \[\d\]"):
        V.matrix("f", value)
    assert V.matrix("f", [1, 2.5]).tolist() == [1.0, 2.5]


@pytest.mark.parametrize("toml, field", [
    ('[limits]\nattack_bound = [true, true]\n', "limits.attack_bound"),
    ('[limits]\nattack_bound = ["1.5", " 2 "]\n', "limits.attack_bound"),
    ('robots = 2\n[attack]\nmodel = "linear"\nprobability = ["0.5", "1"]\n', "attack.probability"),
    ('[initial]\nspread = [true, 0.5, 0.5, 0.5]\n', "initial.spread"),
])
def test_config_arrays_of_booleans_or_text_are_refused(tmp_path, capsys, toml, field):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    out = tmp_path / "r"
    one_line(*cli(["run", "--controller", "lqr", "--duration", "1.5", "--config", cfg, "--quiet", "--no-plot",
                   "--out", out], capsys), field)
    assert not out.exists()


# ---------------------------------------------------------------------------- problem data (item 5)
@pytest.mark.parametrize("toml, field", [
    ('[reference]\nspeed = 1e50\n', "reference.speed"),
    ('[reference]\nspeed = 1e300\n', "reference.speed"),
    ('[reference]\nkind = "circle"\nradius = 1e-6\n', "reference.radius"),
    ('[reference]\nkind = "segments"\nsegments = [[1.0, 1e300, 0.0]]\n', "reference.segments[0]"),
    ('[reference]\nkind = "segments"\nsegments = [[1.0, 0.0, 0.0], [1.0, 100.0, 0.0]]\n', "reference.segments[1]"),
    ('[reference]\nkind = "segments"\nsegments = [[0.5, 0.0, 1e300], [1.0, 0.0, 0.0]]\n', "reference.segments[0]"),
    ('[reference]\nkind = "segments"\nsegments = [[1.0, 0.0, 1e4]]\n', "reference.segments[0]"),
    ('[costs]\nstate_weight = [[1e300, 0, 0, 0], [0, 1e300, 0, 0], [0, 0, 1e300, 0], [0, 0, 0, 1e300]]\n',
     "costs.state_weight"),
    ('[costs]\ndefence_weight = [[1e-300, 0], [0, 1e-300]]\n', "costs.defence_weight"),
    ('[costs]\nstate_weight = 1e7\nattack_weight = 0.01\n', "costs.state_weight"),
])
def test_extreme_problem_data_is_refused_at_the_dataclass(tmp_path, capsys, toml, field):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    for argv in (["run", "--controller", "lqr", "--duration", "1.5", "--quiet", "--no-plot", "--out", tmp_path / "r"],
                 ["lmi", "--beta", "0.1", "--out", tmp_path / "l.json"]):
        code, err = cli([*argv, "--config", cfg], capsys)
        one_line(code, err, field)
    assert not (tmp_path / "r").exists() and not (tmp_path / "l.json").exists()


def test_reference_bounds_follow_the_step_and_admit_what_a_robot_can_do():
    from workbench.problem import Problem, Timing
    from workbench.reference import MAX_SPEED, Reference

    w = 60.0                                           # rad/s: 3 rad per step of 0.05 s (< pi)
    turn = Reference(kind="segments", segments=((1.0, w, 0.0), (float("inf"), 0.0, 0.0)))
    Problem(robots=2, reference=turn)
    with pytest.raises(ConfigError, match=r"^reference.segments\[0\]: .*at most pi"):
        Problem(robots=2, reference=turn, timing=Timing(step=0.1, control_interval=0.1, horizon=1.0))
    # accelerating for ever: refused once the run is long enough to pass MAX_SPEED
    ramp = Reference(kind="segments", segments=((float("inf"), 0.0, 10.0),), speed=0.0)
    Problem(robots=2, reference=ramp, timing=Timing(duration=MAX_SPEED / 10.0))
    with pytest.raises(ConfigError, match=r"^reference.segments\[0\]: accelerates"):
        Problem(robots=2, reference=ramp, timing=Timing(duration=MAX_SPEED / 10.0 + 1.0))
    Problem(robots=2, reference=Reference(kind="circle", radius=0.01))   # 2.5 rad per step
    for kind in ("line", "circle", "arc-line", "line-arc-line"):
        Problem(robots=2, reference=Reference(kind=kind))


def test_cost_conditioning_bound_admits_the_presets_and_refuses_the_spread():
    from workbench.problem import COST_PRESETS, MAX_WEIGHT_SPREAD, Costs

    for preset in COST_PRESETS:
        Costs(preset=preset)
    Costs(state_weight=1.0, defence_weight=1.0 / MAX_WEIGHT_SPREAD, attack_weight=1.0)   # at the bound
    Costs(state_weight=1e7, defence_weight=1e7, attack_weight=1e7)                       # scale is free
    with pytest.raises(ConfigError, match="^costs.defence_weight: the weights' eigenvalues span"):
        Costs(state_weight=10.0, defence_weight=1.0 / MAX_WEIGHT_SPREAD, attack_weight=1.0)
    with pytest.raises(ConfigError, match=r"^costs.attack_weight: eigenvalues must be in"):
        Costs(attack_weight=1e9)


def test_every_example_config_and_the_default_problem_pass():
    from workbench import config as wb_config
    from workbench.problem import Problem

    Problem()
    examples = sorted((Path(__file__).parent.parent / "examples").glob("*.toml"))
    assert examples
    for path in examples:
        wb_config.load(path)
